"""Adaptation strategies, selectable by name in ``adapt.strategies``.

- ``finetune``: naive fine-tuning on the pseudo-labels (2-FT);
- ``replay``: experience replay with a fixed pre-training memory (2-Pred, the paper's method);
- ``urma``: source-free UDA by uncertainty reduction with auxiliary decoders (URMA);
- ``avalanche:<Name>``: any Avalanche plugin or strategy on the same recipe (e.g.
  ``avalanche:LwF``, ``avalanche:EWC``), with keyword arguments from ``adapt.plugin_args``;
- ``package.module:factory``: your own (a :class:`StrategySpec` or a factory function).

A factory takes ``(model, ctx: StrategyContext)`` and returns an Avalanche template; what the
benchmark needs to know about it is its :class:`StrategySpec` (:mod:`scenecl.strategies.spec`).
Importing this package does not import Avalanche.
"""

from scenecl.strategies.registry import BUILTIN, resolve, resolve_all
from scenecl.strategies.spec import AVALANCHE_PREFIX, LAST, ORACLE_BEST_EPOCH, StrategySpec

__all__ = ["AVALANCHE_PREFIX", "BUILTIN", "LAST", "ORACLE_BEST_EPOCH", "StrategySpec", "resolve",
           "resolve_all"]
