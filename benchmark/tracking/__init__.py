"""What a run records beside its files: its MLflow runs (:mod:`~.tracker`), the saved MLflow view
(:mod:`~.view`) and the provenance of its results (:mod:`~.provenance`)."""
