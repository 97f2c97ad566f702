"""Names that become file and folder names: runs, MLflow experiments, scenes, strategies.

Each is one path component, checked against a safe pattern before any work starts, so that no
path made from it (``runs/<run>/jobs/<strategy>__<scene>...``) leaves the folder it is made in.
"""

from __future__ import annotations

import re
from typing import Annotated

from pydantic import AfterValidator

from scenecl.benchmark.errors import ConfigError

MAX_LENGTH = 100  # a job's file names join a strategy's and a scene's: well under 255 bytes


def _pattern(chars: str) -> re.Pattern:
    # one component: no separator, and the first character is no dot (not "." nor "..")
    return re.compile(rf"[A-Za-z0-9_][A-Za-z0-9_{chars}]{{0,{MAX_LENGTH - 1}}}")


def _rule(chars: str) -> str:
    shown = " ".join(f"'{c}'" for c in chars)
    return (f"a name becomes a file or folder name: use 1 to {MAX_LENGTH} of letters, digits, "
            f"'_' {shown}, the first a letter, digit or '_' (no '/', no '..', not empty)")


NAME, NAME_RULE = _pattern(".-"), _rule(".-")
# package.module:factory (a job's files have "-" for its ":")
STRATEGY, STRATEGY_RULE = _pattern(".:-"), _rule(".:-")


def check_name(name: str, what: str) -> str:
    """``name`` if it is a safe path component, else a :class:`ConfigError` naming ``what``."""
    if not NAME.fullmatch(name):
        raise ConfigError(f"{what} {name!r}: {NAME_RULE}")
    return name


def _checked(pattern: re.Pattern, rule: str):
    def check(value: str) -> str:
        if not pattern.fullmatch(value):
            raise ValueError(rule)
        return value

    return AfterValidator(check)


# config fields (a config error names the key)
Name = Annotated[str, _checked(NAME, NAME_RULE)]
StrategyName = Annotated[str, _checked(STRATEGY, STRATEGY_RULE)]
