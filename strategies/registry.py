"""Strategy names to their specs: the built-in strategies, ``avalanche:<Name>`` and
``package.module:factory`` (see :mod:`scenecl.strategies`)."""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

from scenecl.benchmark.errors import ConfigError
from scenecl.benchmark.imports import import_attr
from scenecl.strategies.spec import (
    AVALANCHE_PREFIX,
    LAST,
    ORACLE_BEST_EPOCH,
    StrategySpec,
)

if TYPE_CHECKING:
    from scenecl.benchmark.config import Config


def _check_replay(cfg: Config) -> None:
    cfg.adapt.replay.memory_batch_size(cfg.adapt.batch_size)


FINETUNE = "scenecl.strategies.finetune:make_finetune"  # the shared recipe, nothing added


BUILTIN: dict[str, StrategySpec] = {
    s.name: s
    for s in (
        StrategySpec("finetune", FINETUNE, label="FT"),
        StrategySpec("replay", "scenecl.strategies.replay:make_replay", label="Pred",
                     settings="replay", needs_memory=True, primary=True, validate=_check_replay),
        # URMA labels itself (per-frame self-training): map rounds do not apply. The paper
        # reports its best epoch on the test frames (an oracle); its last epoch is reported too.
        StrategySpec("urma", "scenecl.strategies.urma:make_urma", label="URMA", settings="urma",
                     map_rounds=False, selections=(ORACLE_BEST_EPOCH, LAST),
                     protocols=("independent", "sequential")),
        # Supervised upper bounds, one round of the fine-tuning recipe: on ground truth (GT-FT,
        # the scene's headroom) and on pseudo-labels fused from it (GT-Pse-FT, the headroom
        # left by the mapping alone, with perfect per-frame labels).
        StrategySpec("supervised", FINETUNE, label="GT-FT", map_rounds=False,
                     targets="ground_truth", oracle=True),
        StrategySpec("supervised_gt_pse", FINETUNE, label="GT-Pse-FT", map_rounds=False,
                     targets="gt_pseudo", oracle=True),
        # The online protocol's baselines: no adaptation (1-Pred's prequential curve), and
        # test-time adaptation on the arriving frames, without labels or a map.
        StrategySpec("frozen", None, label="Frozen", map_rounds=False, targets="unlabelled",
                     protocols=("online",)),
        StrategySpec("tent", "scenecl.strategies.tent:make_tent", label="TENT", settings="tent",
                     map_rounds=False, targets="unlabelled", protocols=("online",)),
        StrategySpec("cotta", "scenecl.strategies.cotta:make_cotta", label="CoTTA",
                     settings="cotta", map_rounds=False, targets="unlabelled",
                     protocols=("online",)),
    )
}


def resolve(name: str, key: str = "adapt.strategies") -> StrategySpec:
    """The spec of a name in ``adapt.strategies`` (see the module docstring)."""
    if name in BUILTIN:
        return BUILTIN[name]
    if name.startswith(AVALANCHE_PREFIX):  # avalanche.training: seconds to import, on demand
        from scenecl.strategies.avalanche_baselines import avalanche_spec

        return avalanche_spec(name)
    if ":" in name and "." in name.partition(":")[0]:
        target = import_attr(name, f"{key}: {name}")
        if isinstance(target, StrategySpec):
            return replace(target, name=name)  # jobs and adapt.rounds know it by this name
        if callable(target):
            label = getattr(target, "__name__", name).removeprefix("make_")
            return StrategySpec(name, target, label=label)
        raise ConfigError(f"{key}: {name} is neither a StrategySpec nor a factory function")
    raise ConfigError(
        f"{key}: unknown strategy {name!r}; valid: {', '.join(BUILTIN)}, "
        f"{AVALANCHE_PREFIX}<Name> (e.g. avalanche:LwF) or package.module:factory"
    )


def resolve_all(cfg: Config) -> dict[str, StrategySpec]:
    """Every strategy of a run, resolved and validated: call before the first job runs. None
    (``adapt.strategies: []``) is a run of the reference jobs: 1-Pred, 1-Pse, GT-Pse and the
    maps' diagnostics."""
    key, names = cfg.strategies
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise ConfigError(f"{key}: {', '.join(dupes)} listed more than once")
    specs = {n: resolve(n, key) for n in names}
    if isinstance(cfg.adapt.rounds, dict):  # may name strategies this run leaves out
        for n, k in cfg.adapt.rounds.items():
            spec = specs[n] if n in specs else resolve(n, key="adapt.rounds")
            if k > 1 and not spec.map_rounds:  # it would run one round, silently
                raise ConfigError(f"adapt.rounds: {n} has no map-labelling rounds (it runs "
                                  f"one round), so {n}: {k} cannot apply; leave it out")
    stray = [k for k in cfg.adapt.plugin_args
             if k not in names and AVALANCHE_PREFIX + k not in names]
    if stray:
        raise ConfigError(f"adapt.plugin_args: {', '.join(stray)} names no strategy in "
                          f"{key} ({', '.join(names)})")
    for spec in specs.values():
        spec.check(cfg, key)
    return specs
