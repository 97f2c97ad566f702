"""The project home: the folder that a config's relative paths (``data.root``,
``data.cache_dir``, ``runs_dir``, ``results_dir``, ``model.pretrained_checkpoint``) resolve
against, whatever the current folder is.

The config keeps the paths as written, so its hash, the cache keys and the saved
``config.yaml`` do not depend on where the home is; they are resolved where they are used.
"""

from __future__ import annotations

import os
from pathlib import Path

HOME_ENV = "SCENECL_HOME"
# the folder that holds the package: a checkout's root (package_dir scenecl = .) or site-packages
_PACKAGE = Path(__file__).resolve().parents[1]


def project_home() -> Path:
    """Where relative paths of a config resolve: ``$SCENECL_HOME`` when set; else the
    checkout's root when scenecl runs from a checkout (an editable install: the folder with
    ``setup.cfg``, where ``make run`` has always put ``data/``, ``runs/`` and ``results/``);
    else the user's cache folder, ``$XDG_CACHE_HOME/scenecl`` (``~/.cache/scenecl``)."""
    if os.environ.get(HOME_ENV):
        return Path(os.environ[HOME_ENV]).expanduser().resolve()
    if (_PACKAGE / "setup.cfg").is_file():
        return _PACKAGE
    cache = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(cache).expanduser().resolve() / "scenecl"


def project_path(path: str | Path) -> Path:
    """A config's path as the file system sees it: absolute paths as they are, relative ones
    under :func:`project_home`."""
    path = Path(path).expanduser()
    return path if path.is_absolute() else project_home() / path


def key_path(path: str | Path) -> str:
    """How a cache key names a file: relative to the project home when it is inside it, as the
    config writes it (so that keys made when paths resolved against the current folder, run
    from the checkout, stay valid), else absolute."""
    path = Path(path)
    try:
        return str(path.relative_to(project_home()))
    except ValueError:
        return str(path)
