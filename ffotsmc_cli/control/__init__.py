"""The mathematics: GL operators (32)-(35), the SPO (16), the controllers (18), (27), (14),
the reference trajectories and the paper's published numbers. Numbers in, numbers out:
nothing here knows a plant, a log or the command line."""
