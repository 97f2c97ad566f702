"""The benchmark's stages, as plain functions with typed inputs and outputs.

- :func:`~scenecl.benchmark.pipeline.labelling.label_scene`: frames + a network's predictions
  → :class:`~scenecl.benchmark.pipeline.labelling.PseudoLabels` (fused in 3D, rendered back);
- :func:`~scenecl.benchmark.pipeline.adaptation.adapt`: network + experience + strategy spec
  → adapted network, one checkpoint per selection;
- :func:`~scenecl.benchmark.pipeline.evaluation.evaluate`: network + streams
  → :class:`~scenecl.benchmark.pipeline.measurement.Measurement` list;
- :func:`~scenecl.benchmark.pipeline.job.run_job`: one job of the plan, a pure function of
  (config, job, input checkpoints) → (measurements, output checkpoint, artifacts);
  :func:`~scenecl.benchmark.pipeline.job.adapt_scene` reads as the whole flow of one job.
"""
