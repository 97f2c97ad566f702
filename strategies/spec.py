"""What a strategy is to the benchmark: a :class:`StrategySpec` registry entry.

The runner, the pipeline and the report read a strategy's behaviour from its spec, never from its
name: the factory that builds the Avalanche template, its config section, whether map-labelling
rounds apply, whether it needs the replay memory, which checkpoint selections are evaluated, and
the stem of its column in the paper's table, and what it trains on (``targets``).

Three kinds of names are valid in ``adapt.strategies``:

- a built-in: ``finetune``, ``replay``, ``urma``, and the oracles ``supervised`` and
  ``supervised_gt_pse`` (:data:`BUILTIN`);
- ``avalanche:<Name>``: any Avalanche plugin or strategy on the shared recipe;
- ``package.module:attribute``: a user's own strategy, where the attribute is a
  :class:`StrategySpec`, or a factory ``(model, ctx) -> SupervisedTemplate``.

This module imports no Avalanche: specs are resolved and validated before any job runs, and the
factory is imported only when a job builds its strategy.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, get_args

from scenecl.benchmark.errors import ConfigError
from scenecl.benchmark.imports import import_attr

if TYPE_CHECKING:  # this module stays light: no torch, no Avalanche
    from avalanche.training.templates import SupervisedTemplate
    from torch import nn

    from scenecl.benchmark.config import Config
    from scenecl.strategies.base import StrategyContext

AVALANCHE_PREFIX = "avalanche:"
LAST = "last"
ORACLE_BEST_EPOCH = "oracle-best-epoch"  # best epoch on the scene's test frames (the paper's URMA)
SELECTIONS = (LAST, ORACLE_BEST_EPOCH)
# what a job trains on: pseudo-labels fused from the network it starts from, the adaptation
# frames' ground truth, pseudo-labels fused from ground truth (GT-Pse), or no labels at all
# (test-time adaptation: the arriving frames themselves)
Targets = Literal["pseudo", "ground_truth", "gt_pseudo", "unlabelled"]
PROTOCOLS = ("independent", "sequential", "online")


@dataclass(frozen=True)
class StrategySpec:
    """A registered adaptation strategy.

    ``factory``: ``"package.module:function"`` or a callable ``(model, ctx) -> template``.
    ``label``: the stem of its column: ``"Pred"`` gives 2-Pred, 3-Pred; ``"FT"`` gives 2-FT.
    ``settings``: the name of its own section in ``adapt`` (e.g. ``"replay"``), if any.
    ``map_rounds``: ``adapt.rounds`` applies (False: the strategy labels itself, one round).
    ``needs_memory``: the context carries the replay memory (pre-training frames + ground truth).
    ``selections``: checkpoint selections evaluated after training; the first is the network
    that is saved and that later rounds start from.
    ``primary``: the paper's method: its pseudo-labels are the plain ``k-Pse`` columns.
    ``targets``: the training labels (:data:`Targets`); any but ``pseudo`` are fixed by ground
    truth, so map rounds do not apply and the strategy is an ``oracle``.
    ``oracle``: sees ground truth of the scene: an upper bound, marked in the report and kept
    out of its comparisons of methods.
    ``validate``: checks the config before any job runs (raises :class:`ConfigError`).
    ``protocols``: the protocols it runs in (test-time adaptation: online only).
    ``factory=None``: no adaptation at all (``frozen``).
    """

    name: str
    factory: str | Callable | None
    label: str
    settings: str | None = None
    map_rounds: bool = True
    needs_memory: bool = False
    selections: tuple[str, ...] = (LAST,)
    primary: bool = False
    targets: Targets = "pseudo"
    oracle: bool = False
    validate: Callable[[Any], None] | None = field(default=None, compare=False)
    protocols: tuple[str, ...] = PROTOCOLS

    def __post_init__(self) -> None:
        bad = [s for s in self.selections if s not in SELECTIONS]
        if bad or not self.selections:
            raise ValueError(f"strategy {self.name}: selections {self.selections}; "
                             f"each must be one of {SELECTIONS}")
        if self.targets not in get_args(Targets):
            raise ValueError(f"strategy {self.name}: targets {self.targets!r}; "
                             f"one of {get_args(Targets)}")
        fixed = self.targets in ("ground_truth", "gt_pseudo")  # labels no network made
        if fixed and (self.map_rounds or not self.oracle or self.primary):
            raise ValueError(f"strategy {self.name}: targets {self.targets!r} come from ground "
                             "truth: it needs map_rounds=False, oracle=True, primary=False")

    def rounds(self, cfg: Config) -> int:
        """Map-labelling rounds of this strategy in a run with config ``cfg`` (online: one, the
        map grows with the stream)."""
        if not self.map_rounds or cfg.protocol == "online":
            return 1
        return cfg.adapt.rounds_of(self.name)

    def build(self, model: nn.Module, ctx: StrategyContext) -> SupervisedTemplate:
        """The Avalanche template that adapts ``model`` (the factory, imported now)."""
        factory = self.factory
        if factory is None:
            raise ValueError(f"strategy {self.name} does not adapt: it has no template")
        if isinstance(factory, str):
            factory = import_attr(factory, f"strategy {self.name}")
        return factory(model, ctx)

    def own_settings(self, cfg: Config) -> dict:
        """Its part of ``cfg.adapt``, nested as there (``{"adapt": {"replay": {...}}}``): its
        ``settings`` section, and its ``plugin_args`` entry (by its name or short name)."""
        own = {}
        if self.settings:
            own[self.settings] = getattr(cfg.adapt, self.settings).model_dump(mode="json")
        names = (self.name, self.name.removeprefix(AVALANCHE_PREFIX))
        args = {k: v for k, v in cfg.adapt.plugin_args.items() if k in names}
        if args:
            own["plugin_args"] = args
        return {"adapt": own} if own else {}

    @property
    def adapts(self) -> bool:
        return self.factory is not None

    def check(self, cfg: Config, key: str = "adapt.strategies") -> None:
        if cfg.protocol not in self.protocols:
            raise ConfigError(f"{key}: {self.name} runs in protocol "
                              f"{' or '.join(self.protocols)}, not {cfg.protocol}")
        if self.validate is not None:
            self.validate(cfg)
