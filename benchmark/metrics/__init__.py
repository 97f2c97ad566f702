"""Scores: the confusion matrix (:mod:`~.confusion`), Avalanche metric plugins (:mod:`~.plugin`)
and continual-learning measures over a stream (:mod:`~.continual`)."""
