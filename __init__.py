"""scenecl: continual adaptation of semantic segmentation from posed RGB-D sequences.

Sub-packages: :mod:`scenecl.benchmark` (data, models, metrics, the Avalanche scenario, the
pipeline, runner, tracking, reports, CLI), :mod:`scenecl.strategies` (strategy specs and
Avalanche strategies) and :mod:`scenecl.mapping` (semantic TSDF volume, ray-traced pseudo-labels).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("scenecl")
except PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"
