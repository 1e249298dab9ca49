"""Running an experiment: prepare a session, then the loop its plant's clock asks for."""
