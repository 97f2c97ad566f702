"""Segmentation networks (:mod:`~.fast_scnn`), built by name (:mod:`~.registry`); their
checkpoints, pre-trained cache paths, inference copies and batched prediction."""
