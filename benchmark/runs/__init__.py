"""A benchmark run (:mod:`~.runner`: the grid, its records, metrics.csv and report) and the
experiments made of several runs (:mod:`~.sweep`, :mod:`~.calibration`)."""
