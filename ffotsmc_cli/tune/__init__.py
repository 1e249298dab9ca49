"""``ffotsmc tune``: each variant's gains tuned by Optuna under the same budget, for a fair comparison.

``space.py`` says what is tuned, ``objective.py`` how a trial is scored,
``study.py`` runs the study (ask/tell, trials as sweep tasks, SQLite or any RDB
storage), ``output.py`` writes the best config, tables and plot, and
``compare.py`` runs several configs side by side (``compare A.toml B.toml``).
"""
