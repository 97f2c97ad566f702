"""Segmentation networks, built by name from the config's ``model`` section.

Every network takes float images in [0, 1] (B×3×H×W; it normalises them itself) and follows one
contract, which the adaptation strategies rely on:

- ``model(x)`` → logits (B, num_classes, H, W), equal to
  ``model.decode(model.encode(x), x.shape[-2:])``;
- ``model.encode(x)`` → a feature map; ``model.decode(features, out_size, head=None)`` → logits
  at ``out_size`` (``None``: at the feature map's resolution), through ``model.classifier`` or
  through ``head`` (e.g. a deep copy of ``model.classifier`` used as an auxiliary decoder);
- ``model.forward_with_aux(x)`` → (logits, [auxiliary logits]) for deep supervision (empty list
  when the network has no auxiliary heads).

Add a network with ``@register_model("name")`` on a factory ``f(num_classes, aux, **options)``;
select it with ``model.name: name`` (``model.options`` are passed as keyword arguments). A network
defined outside this package is named ``"package.module:name"``: the module is imported first so
that its ``@register_model`` runs.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable

from torch import nn

from scenecl.benchmark.errors import ConfigError
from scenecl.benchmark.imports import import_module
from scenecl.benchmark.models import fast_scnn

# the built-in networks; register_model adds to them
_REGISTRY: dict[str, Callable[..., nn.Module]] = {"fast_scnn": fast_scnn.fast_scnn}


def register_model(name: str):
    """Class/function decorator: make a network buildable as ``model.name: <name>``."""

    def add(factory):
        if name in _REGISTRY and _REGISTRY[name] is not factory:
            raise ValueError(f"model name {name!r} is already registered by {_REGISTRY[name]}")
        _REGISTRY[name] = factory
        return factory

    return add


def available_models() -> list[str]:
    """The registered network names, sorted: what ``model.name`` takes besides the
    ``"package.module:name"`` form."""
    return sorted(_REGISTRY)


def _lookup(name: str) -> Callable[..., nn.Module]:
    key = name
    if ":" in name:
        module, key = name.split(":", 1)
        import_module(module, f"model.name {name!r}")
    if key not in _REGISTRY:
        raise ConfigError(
            f"model.name {name!r} is not a registered network; available: "
            f"{', '.join(available_models())} (or 'package.module:name' for your own)"
        )
    return _REGISTRY[key]


def build_model(model_cfg) -> nn.Module:
    """The network described by a :class:`scenecl.benchmark.config.ModelConfig` (random weights)."""
    factory = _lookup(model_cfg.name)
    kwargs = {"num_classes": model_cfg.num_classes, "aux": model_cfg.aux, **model_cfg.options}
    try:
        inspect.signature(factory).bind(**kwargs)
    except TypeError as e:
        raise ConfigError(
            f"model {model_cfg.name!r}: bad model.options {model_cfg.options}: {e}"
        ) from None
    return factory(**kwargs)

