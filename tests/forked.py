"""``python -m scenecl.benchmark.cli ARGV`` (or ``python -c CODE``) as a real process of its own
that starts in a fraction of a second, for the tests whose point is the process: killed, sent
SIGTERM, started side by side, holding a store that another process must not share.

A fresh interpreter spends ~10 s importing torch, Avalanche and MLflow. These processes fork
from a template that imported them once per test session: a process of the session's own that
runs nothing else (no threads, no tensors), as :mod:`multiprocessing`'s fork server does. Each
then runs as the interpreter runs ``-m`` or ``-c``: as ``__main__``, in its own working
directory, environment and import path, ending with a normal interpreter exit (atexit hooks,
flushed streams) or dying of a signal. Its stdout and stderr go to files.

:func:`start` returns a :class:`Forked`, which answers as :class:`subprocess.Popen` does."""

from __future__ import annotations

import atexit
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

# The template: it imports what a command imports, then forks one child per request line (a
# JSON object) on stdin and answers with its PID; it writes each child's exit status to the
# child's status file once it has reaped it. The child returns from serve() and runs the request.
TEMPLATE = r"""
import json, os, runpy, select, sys
import mlflow.tracking
import scenecl.benchmark.cli.entry
import scenecl.benchmark.cli.run
import scenecl.benchmark.executors.local
import scenecl.benchmark.runs.runner

def reap(statuses):
    while statuses:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        path = statuses.pop(pid)
        with open(path + ".tmp", "w") as f:
            f.write(str(os.waitstatus_to_exitcode(status)))
        os.replace(path + ".tmp", path)

def serve():
    statuses = {}
    while True:
        ready = select.select([sys.stdin], [], [], 0.05)[0]
        reap(statuses)
        if not ready:
            continue
        line = sys.stdin.readline()
        if not line:  # the test session ended
            sys.exit(0)
        request = json.loads(line)
        pid = os.fork()
        if pid == 0:
            return request
        statuses[pid] = request["status"]
        print(pid, flush=True)

request = serve()
os.chdir(request["cwd"])
os.environ.clear()
os.environ.update(request["env"])
sys.path[1:1] = [p for p in request["env"].get("PYTHONPATH", "").split(os.pathsep) if p]
for fd, path, flags in ((0, os.devnull, os.O_RDONLY),
                        (1, request["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC),
                        (2, request["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC)):
    opened = os.open(path, flags)
    os.dup2(opened, fd)
    os.close(opened)
del request["env"], serve, reap
if "code" in request:
    sys.argv = ["-c"]
    exec(compile(request["code"], "<string>", "exec"), {"__name__": "__main__"})
else:
    sys.argv = ["-m", *request["argv"]]
    runpy.run_module("scenecl.benchmark.cli", run_name="__main__", alter_sys=True)
"""

_template: subprocess.Popen | None = None
_lock = threading.Lock()
_folders: list[Path] = []  # each process's output and status, removed when the session ends


def _template_process() -> subprocess.Popen:
    global _template
    if _template is None or _template.poll() is not None:
        _template = subprocess.Popen([sys.executable, "-c", TEMPLATE], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        atexit.register(_stop, _template)
    return _template


def _stop(template: subprocess.Popen) -> None:
    for folder in _folders:
        shutil.rmtree(folder, ignore_errors=True)
    if template.poll() is None:
        template.stdin.close()  # it exits at the end of its input
        try:
            template.wait(timeout=30)
        except subprocess.TimeoutExpired:
            template.kill()


class Forked:
    """A process started by :func:`start`, with :class:`subprocess.Popen`'s ``pid``,
    ``returncode``, ``poll``, ``wait``, ``communicate``, ``send_signal``, ``terminate``, ``kill``
    and ``stderr`` (a file of what it wrote so far)."""

    def __init__(self, pid: int, folder: Path, what: list[str]):
        self.pid, self.args, self.returncode = pid, what, None
        self._folder = folder
        self.stderr = open(folder / "stderr", errors="replace")

    def poll(self) -> int | None:
        status = self._folder / "status"
        if self.returncode is None and status.is_file():
            self.returncode = int(status.read_text())
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.time() + timeout
        while self.poll() is None:
            if deadline is not None and time.time() > deadline:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(0.05)
        return self.returncode

    def communicate(self, timeout: float | None = None) -> tuple[str, str]:
        self.wait(timeout)
        return tuple((self._folder / name).read_text(errors="replace")
                     for name in ("stdout", "stderr"))

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:  # not reaped: the PID is still its own
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def start(*argv, code: str | None = None, env: dict[str, str | None] | None = None,
          cwd: Path | None = None) -> Forked:
    """``python -m scenecl.benchmark.cli ARGV``, or ``python -c CODE``, started now with this
    process's environment updated by ``env`` (``None``: a variable unset) and the tests' own
    packages (``testlab``) on its import path, in ``cwd`` (this process's by default)."""
    here = str(Path(__file__).resolve().parent)
    environ = {k: v for k, v in {**os.environ, **(env or {})}.items() if v is not None}
    environ["PYTHONPATH"] = os.pathsep.join(filter(None, [here, environ.get("PYTHONPATH")]))
    folder = Path(tempfile.mkdtemp(prefix="forked-"))
    request = {"cwd": str(cwd or Path.cwd()), "env": environ, "status": str(folder / "status"),
               "stdout": str(folder / "stdout"), "stderr": str(folder / "stderr")}
    request.update({"code": code} if code is not None else {"argv": [str(a) for a in argv]})
    (folder / "stderr").touch()
    with _lock:
        template = _template_process()
        template.stdin.write(json.dumps(request) + "\n")
        template.stdin.flush()
        line = template.stdout.readline()
    if not line:
        raise RuntimeError(f"the template process ended (exit {template.wait()}); its stderr "
                           "above says why")
    _folders.append(folder)
    return Forked(int(line), folder, ["-c", code] if code is not None else list(argv))
