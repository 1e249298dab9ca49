"""Plants: one base class, one registry by ``plant.type``, one module per plant."""
