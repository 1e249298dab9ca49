"""Reports of the paper's evaluation: ``ffotsmc reproduce`` and ``ffotsmc report``.

``context.py`` says where a result came from (commit, machine, library versions,
the hash of a config); ``sections.py`` holds what a report is made of (one section
per table or figure, each with the exact command that made it); ``render.py`` writes
``report.md`` and a self-contained ``report.html`` (figures as ``data:`` images);
``plan.py`` lists the steps of the evaluation (full or ``--quick``); ``runner.py``
runs them as ``ffotsmc`` commands, one process each, and rewrites the report after
every step, so an interrupted reproduction leaves the report of what finished;
``inputs.py`` builds the sections from existing logs and results files, without
rerunning; ``readme.py`` finds the README's tool-made tables and checks them.
Nothing here needs pandas.
"""
