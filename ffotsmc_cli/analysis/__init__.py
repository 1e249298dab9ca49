"""What a run's numbers mean: MAE tables (eq. (37)), timing statistics, figures, ``info``."""
