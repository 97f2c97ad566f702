"""What a config names ``package.module:attr`` (``model.name``, ``adapt.strategies`` entries,
``data.source``): imported here, so that a module that does not import is one line naming it."""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any

from scenecl.benchmark.errors import ConfigError


def import_module(module: str, what: str) -> ModuleType:
    """``module``, imported; ``what`` (the config key and value) opens the error's line."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ConfigError(f"{what}: cannot import module {module!r} ({e}); install it or put "
                          "its folder on PYTHONPATH") from None


def import_attr(target: str, what: str) -> Any:
    """The attribute ``attr`` of ``target`` = ``"package.module:attr"``, its module imported."""
    module, _, attr = target.partition(":")
    found = import_module(module, what)
    try:
        return getattr(found, attr)
    except AttributeError:
        raise ConfigError(f"{what}: module {module!r} has no attribute {attr!r}") from None
