"""Progress of the long loops. On a terminal, a tqdm bar. Elsewhere (a log file, a pipe) no
bar, whose ``\\r`` redraws would fill the file: a stage's loop (a bar that stays, ``leave``) says
one line when it ends, and the loops inside a stage (``leave=False``) say nothing. With
``--quiet`` (logging above INFO) neither; nor in the worker processes (``TQDM_DISABLE``)."""

from __future__ import annotations

import logging
import os
import sys
import time

from tqdm import tqdm

log = logging.getLogger(__name__)


def duration(seconds: float) -> str:
    """``2 min 41 s``, or ``12.3 s`` under a minute."""
    return "{} min {} s".format(*divmod(round(seconds), 60)) if seconds >= 59.5 \
        else f"{seconds:.1f} s"


def _terminal() -> bool:
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced by an object without it, or closed
        return False


class Progress(tqdm):
    """:class:`tqdm.tqdm` with the module's rules; the same arguments."""

    def __init__(self, iterable=None, desc: str | None = None, total=None, leave: bool = True,
                 disable: bool = False, **kwargs):
        off = disable or os.environ.get("TQDM_DISABLE", "").lower() in ("1", "true") \
            or not log.isEnabledFor(logging.INFO)
        bar = not off and _terminal()
        self._line = not off and not bar and leave and desc is not None  # said at the end
        if total is None and hasattr(iterable, "__len__"):
            total = len(iterable)
        # a disabled tqdm keeps none of these
        self._what = (desc, total, kwargs.get("unit", "it"))
        self._count, self._start = kwargs.get("initial", 0), time.perf_counter()
        super().__init__(iterable, desc=desc, total=total, leave=leave, disable=not bar,
                         **kwargs)

    def __iter__(self):
        if not self.disable:
            yield from super().__iter__()
            return
        for item in self.iterable:
            self._count += 1
            yield item

    def update(self, n: float = 1):  # type: ignore[override]  # tqdm's stubs allow None, tqdm not
        if self.disable:
            self._count += n
        return super().update(n)

    def close(self):
        if self._line:
            self._line = False  # once: close() is called again on deletion
            desc, total, unit = self._what
            of = f"/{total:g}" if total is not None else ""
            unit = "" if unit == "it" else f" {unit}(s)"
            log.info("%s: %g%s%s in %s", desc, self._count, of, unit,
                     duration(time.perf_counter() - self._start))
        super().close()
