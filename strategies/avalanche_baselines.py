"""Any Avalanche plugin or strategy as a baseline: ``avalanche:<Name>`` in ``adapt.strategies``.

``<Name>`` is resolved in this order:

1. a plugin ``avalanche.training.plugins.<Name>Plugin`` (or ``.<Name>``): Avalanche's ``Naive``
   template with the shared recipe (SGD, cross-entropy, batch size, ``adapt.epochs``, 1cycle,
   augmentation, the run's loggers) plus that plugin — e.g. ``avalanche:LwF``, ``avalanche:EWC``,
   ``avalanche:SynapticIntelligence``, ``avalanche:MAS``;
2. a strategy class ``avalanche.training.<Name>`` (a ``SupervisedTemplate``), built with the same
   recipe — e.g. ``avalanche:Naive``, ``avalanche:Cumulative``.

Keyword arguments of the plugin (or strategy) are ``adapt.plugin_args.<Name>``, in Avalanche's
own units, e.g.::

    adapt:
      strategies: [finetune, replay, "avalanche:LwF", "avalanche:EWC"]
      plugin_args:
        EWC: {ewc_lambda: 1000.0}

The plugin code runs unchanged on the benchmark's stream: adding a baseline is one line of config,
and a plugin of your own is any ``SupervisedPlugin`` you add to ``avalanche.training.plugins``'
namespace, or a factory named ``package.module:factory`` in ``adapt.strategies``.

**Priming.** In the independent protocol every job trains ONE experience from the pre-trained
weights, so a stock regulariser would have nothing to protect: LwF has no previous model, EWC no
importances (both start acting only from the second experience). The pre-trained network is
therefore installed as the previous task:

- LwF: the previous model is a copy of the pre-trained network and every class is a previously
  active unit;
- EWC: importances are computed with the plugin's own ``compute_importances`` on at most
  :data:`PRIME_FRAMES` pre-training frames with ground truth (``ctx.pretrain_data``), the anchor
  is the pre-trained weights, and the strategy's clock counts pre-training as experience 0 (EWC
  only adds its penalty when ``clock.train_exp_counter > 0``).

Other plugins that act only from a second experience are not primed — SynapticIntelligence's
importances are path integrals over the pre-training trajectory, which no longer exists; MAS,
RWalk, LFL likewise; Replay, GEM and A-GEM start with an empty memory (the project's ``replay``
strategy has the pre-filled one) — so in the independent protocol they train like ``Naive``
(a warning says so).

**Dense outputs.** Avalanche's LwF distils with ``kl_div(..., reduction="batchmean")`` on the
B×C×H×W logits: the KL is *summed* over pixels and averaged over images only. Unless
``plugin_args.LwF.alpha`` is given, alpha defaults to 1/(H·W) of ``data.image_size``, i.e. weight 1
on the per-pixel mean KL, the same scale as the pixel-mean cross-entropy. LwF also reads
``exp.dataset.task_set`` after each experience, which only Avalanche's task-aware dataset
classes provide.
"""

from __future__ import annotations

import functools
import inspect
import warnings
from types import ModuleType
from typing import Any

import avalanche.training as av_training
import avalanche.training.plugins as av_plugins
import numpy as np
from avalanche.benchmarks.utils import AvalancheDataset
from avalanche.core import BasePlugin
from avalanche.training.plugins import EWCPlugin, LwFPlugin
from avalanche.training.templates import SupervisedTemplate
from avalanche.training.utils import copy_params_dict
from torch import nn

from scenecl.benchmark.config import Config
from scenecl.benchmark.errors import ConfigError, UserError
from scenecl.strategies.avalanche_compat import (
    count_pretraining_as_experience,
    install_lwf_previous_model,
    plain_criterion,
)
from scenecl.strategies.base import StrategyContext, recipe_kwargs, recipe_plugins
from scenecl.strategies.spec import AVALANCHE_PREFIX, StrategySpec

PREFIX = AVALANCHE_PREFIX
PRIME_FRAMES = 200  # pre-training frames used to compute EWC importances
# plugins that are no baselines: infrastructure of every strategy
_NOT_BASELINES = {"EvaluationPlugin", "SupervisedPlugin", "LRSchedulerPlugin"}
# plugins that only act from a second experience of a stream and are not primed here
_UNPRIMED = {"SynapticIntelligencePlugin", "MASPlugin", "RWalkPlugin", "LFLPlugin",
             "ReplayPlugin", "GEMPlugin", "AGEMPlugin"}


def _classes(module: ModuleType, base: type) -> dict[str, type]:
    """``Name`` (without a ``Plugin`` suffix) → subclass of ``base`` exported by ``module``."""
    found = {}
    for attr in dir(module):
        cls = getattr(module, attr)
        if isinstance(cls, type) and issubclass(cls, base) and attr not in _NOT_BASELINES:
            found[attr.removesuffix("Plugin")] = cls
    return found


def available() -> list[str]:
    """Valid ``<Name>`` values: plugin names (without ``Plugin``) and strategy classes."""
    return sorted(_classes(av_plugins, BasePlugin) | _classes(av_training, SupervisedTemplate))


def resolve(name: str) -> tuple[str, type[Any]]:
    """``"LwF"``, ``"LwFPlugin"`` or ``"avalanche:LwF"`` → ("plugin" | "strategy", class)."""
    name = name.removeprefix(PREFIX).removesuffix("Plugin")
    plugin = _classes(av_plugins, BasePlugin).get(name)
    if plugin is not None:
        return "plugin", plugin
    strategy = _classes(av_training, SupervisedTemplate).get(name)
    if strategy is not None:
        return "strategy", strategy
    raise ConfigError(
        f"adapt.strategies: {PREFIX}{name} is neither a plugin in avalanche.training.plugins "
        f"nor a strategy in avalanche.training; valid names: {', '.join(available())}"
    )


def _construct(cls: type[Any], name: str, kwargs: dict) -> Any:
    try:
        return cls(**kwargs)
    except (TypeError, ValueError, AssertionError) as e:
        raise UserError(
            f"adapt.plugin_args.{name}: cannot build {cls.__name__}({', '.join(kwargs)}): {e}. "
            f"Its arguments: {inspect.signature(cls.__init__)}"
        ) from None


def _given_args(cfg: Config, short: str) -> dict:
    """``adapt.plugin_args.<Name>`` (or ``."avalanche:<Name>"``)."""
    given = cfg.adapt.plugin_args
    return given.get(short, given.get(PREFIX + short, {}))


def _arguments(cls: type, cfg: Config, short: str) -> dict:
    """The given keyword arguments over the defaults that make a classification plugin sensible
    on dense B×C×H×W outputs."""
    defaults = {}
    if cls is LwFPlugin or cls.__name__ == "LwF":
        h, w = cfg.data.image_size
        defaults["alpha"] = 1.0 / (h * w)  # per-pixel mean KL (Avalanche sums over pixels)
    return {**defaults, **_given_args(cfg, short)}


# -- priming ----------------------------------------------------------------------------------
def prime_subset(dataset: AvalancheDataset,
                 max_frames: int = PRIME_FRAMES) -> AvalancheDataset:
    """At most ``max_frames`` evenly spaced frames of ``dataset``."""
    n = len(dataset)
    if n <= max_frames:
        return dataset
    return dataset.subset(np.unique(np.linspace(0, n - 1, max_frames).round().astype(int)))


def prime_ewc(plugin: EWCPlugin, strategy: SupervisedTemplate,
              pretrain_data: AvalancheDataset) -> None:
    """Importances of the pre-trained weights on pre-training frames, stored as experience 0."""
    importances = plugin.compute_importances(
        strategy.model,
        plain_criterion(strategy),
        strategy.optimizer,
        prime_subset(pretrain_data).eval(),
        strategy.device,
        strategy.train_mb_size,
    )
    plugin.update_importances(importances, 0)
    plugin.saved_params[0] = copy_params_dict(strategy.model)
    strategy.optimizer.zero_grad(set_to_none=True)


def prime(strategy: SupervisedTemplate, ctx: StrategyContext) -> list[str]:
    """Install the pre-trained network as the previous task of the strategy's regularisers;
    returns the names of the primed plugins."""
    primed, counts_experience = [], False
    for p in strategy.plugins:
        if isinstance(p, LwFPlugin):
            install_lwf_previous_model(p, strategy.model, ctx.cfg.model.num_classes)
        elif isinstance(p, EWCPlugin):
            if ctx.pretrain_data is None:
                raise ValueError("EWC needs ctx.pretrain_data (pre-training frames with ground "
                                 "truth) to compute the importances of the pre-trained weights")
            prime_ewc(p, strategy, ctx.pretrain_data)
            counts_experience = True
        elif type(p).__name__ in _UNPRIMED:
            warnings.warn(
                f"{type(p).__name__} is not primed with the pre-trained network: it acts only "
                "from the second experience of a stream (in the independent protocol it trains "
                "like Naive)",
                stacklevel=3,
            )
            continue
        else:
            continue
        primed.append(type(p).__name__)
    if counts_experience:
        count_pretraining_as_experience(strategy)
    return primed


# -- factory ----------------------------------------------------------------------------------
def make_avalanche(name: str, model: nn.Module, ctx: StrategyContext) -> SupervisedTemplate:
    """The strategy for ``avalanche:<Name>`` (see the module docstring), primed with the
    pre-trained ``model`` as the previous task."""
    short = name.removeprefix(PREFIX)
    kind, cls = resolve(short)
    args = _arguments(cls, ctx.cfg, short)
    model.to(ctx.device)
    recipe = recipe_kwargs(model, ctx)
    if kind == "plugin":
        plugin = _construct(cls, short, args)
        strategy = av_training.Naive(**recipe, plugins=[plugin, *recipe_plugins(ctx)])
    else:
        strategy = _construct(cls, short, {**recipe, "plugins": recipe_plugins(ctx), **args})
    strategy.primed = prime(strategy, ctx)
    return strategy


def avalanche_spec(name: str) -> StrategySpec:
    """The spec of ``avalanche:<Name>``; resolving it checks that the name exists."""
    kind, cls = resolve(name)
    short = name.removeprefix(PREFIX)

    def validate(cfg: Config) -> None:
        args = _arguments(cls, cfg, short)
        # a strategy class takes **kwargs on to its base: its own named parameters, up the MRO
        named = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
        known = {n for c in cls.__mro__ if "__init__" in vars(c)
                 for n, p in inspect.signature(vars(c)["__init__"]).parameters.items()
                 if p.kind in named} - {"self"}
        unknown = sorted(set(args) - known)
        if unknown:
            raise ConfigError(
                f"adapt.plugin_args.{short}: unknown argument(s) {', '.join(unknown)}. "
                f"Arguments of {cls.__name__}: {inspect.signature(cls.__init__)}"
            )
        if kind == "plugin":  # cheap to build: catches missing and bad values too
            _construct(cls, short, args)

    return StrategySpec(name, functools.partial(make_avalanche, name), label=short,
                        validate=validate)
