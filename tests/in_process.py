"""The ``scenecl`` command (or a ``python -c`` script) run in the test's own process, as a
process of its own runs it: for tests where the process boundary is not the point. A subprocess
spends its first ~9 s importing torch and Avalanche; this process has them already.

What a fresh process would not keep is put back after the call: the working directory, the
environment, the import path and the modules imported from it, torch's thread count. (The CLI
puts back its own logging and signal handlers.)"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pytest

from scenecl.benchmark.cli import main


@dataclass
class Completed:
    """What a call returns, named as :class:`subprocess.CompletedProcess` names it."""

    returncode: int
    stdout: str
    stderr: str


def scenecl(capture, *argv, **process) -> Completed:
    """``scenecl ARGV`` in this process: its exit code and what it wrote to stdout and stderr,
    read from ``capture``: the test's ``capfd`` or ``capsys`` (what it held before is dropped),
    or ``None`` for files of its own (a fixture wider than a test). ``process``: ``cwd``,
    ``env`` and ``import_from``, as :func:`_as_a_process` takes them."""
    return _completed(capture, lambda: main([str(a) for a in argv]), process)


def python(capture, code: str, **process) -> Completed:
    """``python -c CODE`` in this process (an exception fails the test where it is raised)."""
    def run():
        exec(compile(code, "<string>", "exec"), {"__name__": "__main__"})
        return 0
    return _completed(capture, run, process)


@contextlib.contextmanager
def _as_a_process(cwd: Path | None = None, env: dict[str, str | None] | None = None,
                 import_from: tuple[Path, ...] = ()):
    """For the block only: ``cwd``; ``env``, variables to set (``None``: to unset);
    ``import_from``, folders first on the import path (as ``PYTHONPATH`` puts them), the modules
    imported from them forgotten after it."""
    torch = sys.modules.get("torch")
    threads = torch.get_num_threads() if torch else None
    with pytest.MonkeyPatch.context() as mp:
        if cwd is not None:
            mp.chdir(cwd)
        for key, value in (env or {}).items():
            if value is None:
                mp.delenv(key, raising=False)
            else:
                mp.setenv(key, value)
        for folder in import_from:
            mp.syspath_prepend(str(folder))
        try:
            yield
        finally:
            _forget_modules_under(import_from)
            if torch is not None:
                torch.set_num_threads(threads)


def _completed(capture, call, process: dict) -> Completed:
    if capture is None:  # a fixture wider than a test, without capfd: files of our own
        with _captured() as written:
            code = _exit_code_of(call, process)
        return Completed(code, *written)
    capture.readouterr()
    code = _exit_code_of(call, process)
    return Completed(code, *capture.readouterr())


@contextlib.contextmanager
def _captured():
    """stdout and stderr of the block into files, as ``capfd`` takes them: Python's streams and
    file descriptors 1 and 2 (the worker processes it starts inherit them); yields the list that
    holds their text after the block."""
    written: list[str] = []
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        sys.stdout.flush()
        sys.stderr.flush()
        saved = [os.dup(1), os.dup(2)]
        streams = [open(f.fileno(), "w", buffering=1, closefd=False) for f in (out, err)]
        try:
            os.dup2(out.fileno(), 1)
            os.dup2(err.fileno(), 2)
            with contextlib.redirect_stdout(streams[0]), contextlib.redirect_stderr(streams[1]):
                yield written
        finally:
            for stream in streams:
                stream.close()
            for fd, copy in ((1, saved[0]), (2, saved[1])):
                os.dup2(copy, fd)
                os.close(copy)
            for f in (out, err):
                f.seek(0)
                written.append(f.read().decode(errors="replace"))


def _exit_code_of(call, process: dict) -> int:
    with _as_a_process(**process):
        try:
            return call()
        except SystemExit as e:  # argparse's --help, --version and usage errors; sys.exit()
            return _exit_code(e)


def _exit_code(e: SystemExit) -> int:
    if e.code is None or isinstance(e.code, int):
        return e.code or 0
    print(e.code, file=sys.stderr)  # as the interpreter does with sys.exit("message")
    return 1


def _forget_modules_under(folders: tuple[Path, ...]) -> None:
    """A next test's package of the same name (``mylab``) must be imported afresh."""
    if not folders:
        return
    roots = [Path(f).resolve() for f in folders]
    for name, module in list(sys.modules.items()):
        file = getattr(module, "__file__", None)
        if file and any(Path(file).resolve().is_relative_to(r) for r in roots):
            del sys.modules[name]
