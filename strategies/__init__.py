"""Adaptation strategies, selectable by name in ``adapt.strategies``.

- ``finetune``: naive fine-tuning on the pseudo-labels (2-FT);
- ``replay``: experience replay with a fixed pre-training memory (2-Pred, the paper's method);
- ``urma``: source-free UDA by uncertainty reduction with auxiliary decoders (URMA);
- ``avalanche:<Name>``: any Avalanche plugin or strategy on the same recipe (e.g.
  ``avalanche:LwF``, ``avalanche:EWC``), with keyword arguments from ``adapt.plugin_args``.

A factory takes ``(model, ctx: StrategyContext)`` and returns an Avalanche template.
"""

from __future__ import annotations

import importlib

from benchmark.errors import ConfigError

STRATEGIES = {
    "finetune": "strategies.finetune:make_finetune",
    "replay": "strategies.replay:make_replay",
    "urma": "strategies.urma:make_urma",
}
AVALANCHE_PREFIX = "avalanche:"
# URMA labels itself (per-frame self-training): map-based rounds do not apply to it.
SINGLE_ROUND = {"urma"}


def check_names(names, key: str = "adapt.strategies") -> None:
    for n in names:
        if n not in STRATEGIES and not n.startswith(AVALANCHE_PREFIX):
            raise ConfigError(
                f"{key}: unknown strategy {n!r}; valid: {', '.join(STRATEGIES)} "
                f"or {AVALANCHE_PREFIX}<Name> (e.g. avalanche:LwF)"
            )


def build_strategy(name: str, model, ctx):
    check_names([name])
    if name.startswith(AVALANCHE_PREFIX):
        from strategies.avalanche_baselines import make_avalanche

        return make_avalanche(name, model, ctx)
    module, func = STRATEGIES[name].split(":")
    return getattr(importlib.import_module(module), func)(model, ctx)
