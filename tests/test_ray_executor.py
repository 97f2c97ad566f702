"""The Ray executor on a real local cluster of two nodes (``ray start`` processes on 127.0.0.1,
stopped by PID), against the local executor on the same smoke grid: the same metrics, a worker
killed mid-job retried, every nested run in a real ``mlflow server``, node-local storage and a
local tracking store refused, Ray missing explained.

This process joins the cluster once, as the executor joins it (:meth:`RayExecutor.connect`),
and the runs of these tests find it joined, as in a notebook that called ``ray.init``: a Ray
worker serves one driver, so each run's own connection would start every worker anew, each
importing torch and Avalanche."""

import contextlib
import csv
import json
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import forked
import pytest
from servers import free_port, killed_on_exit, start_mlflow_server, stop

from scenecl.benchmark.cli import main
from scenecl.benchmark.config import load_config, save_config
from scenecl.benchmark.executors.ray import RayExecutor

ray = pytest.importorskip("ray", reason="the Ray executor's tests need scenecl[ray]")

TIMEOUT = 600
HERE = Path(__file__).resolve().parent
FAILING = "testlab.failing:make_failing"
# what a job measures; its wall time, memory and run name are not compared
SCORES = ["job", "strategy", "scene", "round", "seed", "kind", "selection", "stream",
          "eval_scene", "step", "accuracy", "miou", "grad_steps"]


def ray_cli() -> list[str]:
    return [str(Path(sys.executable).with_name("ray"))]


def start_node(args: list[str], prefix: list[str] = ()) -> subprocess.Popen:
    """``ray start ... --block`` in its own process group (its raylet and workers with it);
    its workers import the tests' own strategies."""
    path = os.pathsep.join(filter(None, [str(HERE), os.environ.get("PYTHONPATH")]))
    return subprocess.Popen(
        [*prefix, *ray_cli(), "start", "--node-ip-address", "127.0.0.1", "--num-cpus", "1",
         "--disable-usage-stats", "--block", *args],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        env={**os.environ, "PYTHONPATH": path},
    )  # fmt: skip


def stop_nodes(*procs: subprocess.Popen) -> None:
    """SIGTERM to every node's ``ray start`` at once, which shuts its processes down in ~2 s
    (SIGTERM to its whole group took ~50 s: each process stopping while the others wait for
    it), then wait for each; SIGKILL to whatever of its group is left."""
    running = [p for p in procs if p.poll() is None]
    for proc in running:
        proc.send_signal(signal.SIGTERM)
    for proc in running:
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pass
        with contextlib.suppress(ProcessLookupError):  # nothing of it left
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)


# in a process of its own, which imports Ray once and asks until the cluster has the nodes or
# the time is up (its last line, the nodes alive): this process joins only a head that is up
PROBE = """
import sys, time
import ray
address, n, deadline = sys.argv[1], int(sys.argv[2]), time.time() + float(sys.argv[3])
while True:
    try:
        ray.init(address=address, logging_level="ERROR")
        alive = sum(x["Alive"] for x in ray.nodes())
    except Exception as e:  # the head not up yet
        alive = repr(e)
    finally:
        ray.shutdown()
    if alive == n or time.time() > deadline:
        print(alive)
        break
    time.sleep(0.5)
"""


def wait_head(address: str, timeout: float = 120) -> None:
    out = subprocess.run([sys.executable, "-c", PROBE, address, "1", str(timeout)],
                         capture_output=True, text=True, timeout=timeout + 60)
    alive = out.stdout.strip().splitlines()[-1:]
    assert alive == ["1"], f"the Ray head did not come up: {alive} {out.stderr}"


def wait_nodes(n: int, timeout: float = 120) -> None:
    """Until this process's cluster has ``n`` live nodes."""
    deadline = time.time() + timeout
    while (alive := sum(x["Alive"] for x in ray.nodes())) != n:
        assert time.time() < deadline, f"the Ray cluster did not reach {n} nodes: {alive}"
        time.sleep(0.5)


@pytest.fixture(scope="module")
def cluster():
    """A head and a second node, one CPU each (one worker per core), with a token of their
    own (Ray 2.61 and later authenticate by token, and ``ray start`` refuses to start without
    one; earlier versions ignore it): the nodes, this process and every driver and probe these
    tests start find it in ``RAY_AUTH_TOKEN``. This process joins it as the executor does."""
    port = free_port()
    address = f"127.0.0.1:{port}"
    with pytest.MonkeyPatch.context() as env:
        env.setenv("RAY_AUTH_TOKEN", secrets.token_hex(32))
        head = start_node(["--head", "--port", str(port), "--include-dashboard=false"])
        nodes = [head]
        driver = None
        try:
            wait_head(address)
            driver = RayExecutor(load_config("smoke", [f"executor.address={address}"]), "smoke", "")
            driver.connect()
            nodes.append(start_node(["--address", address]))
            wait_nodes(2)
            yield address
        finally:
            if driver is not None:
                driver.__exit__()  # leaves the cluster, as connect() joined it
            stop_nodes(*nodes)


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory):
    store, port = tmp_path_factory.mktemp("mlflow"), free_port()
    proc = start_mlflow_server(store, port)
    yield f"http://127.0.0.1:{port}"
    stop(proc)


def smoke_file(smoke_cfg, tmp_path: Path, name: str) -> Path:
    """The smoke grid with its own runs and results folders."""
    cfg = smoke_cfg.model_copy(update={"runs_dir": str(tmp_path / name / "runs"),
                                       "results_dir": str(tmp_path / name / "results")})
    path = tmp_path / f"{name}.yaml"
    save_config(cfg, path)
    return path


def scores(path: Path) -> list[list[str]]:
    with open(path, newline="") as f:
        rows = [[r[k] for k in SCORES] for r in csv.DictReader(f)]
    return sorted(rows)


@pytest.fixture(scope="module")
def local_scores(smoke_grid):
    """The smoke grid with the local executor, one thread per job as the Ray workers."""
    return scores(smoke_grid[1])


def test_two_nodes_give_the_local_metrics_and_log_every_run(cluster, mlflow_server, smoke_cfg,
                                                            tmp_path, smoke_grid, capsys):
    from mlflow.tracking import MlflowClient

    path = smoke_file(smoke_cfg, tmp_path, "ray")
    argv = ["run", "--config", str(path), "--executor", "ray", "--ray-address", cluster,
            "--tracking-uri", mlflow_server]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "Ray cluster: 2 node(s)" in out and ": done on " in out
    # the same measurements as the local executor's, to the byte
    ray_metrics = tmp_path / "ray" / "results" / "smoke" / "metrics.csv"
    assert ray_metrics.read_bytes() == smoke_grid[1].read_bytes()
    prov = json.loads((tmp_path / "ray" / "results" / "smoke" / "provenance.json").read_text())
    assert prov["executor"]["kind"] == "ray"  # the workers' machines, with their threads
    assert [n["torch_threads"] for n in prov["executor"]["nodes"]] == [1, 1]

    client = MlflowClient(mlflow_server)
    exp = client.get_experiment_by_name("scenecl")
    runs = client.search_runs([exp.experiment_id], "tags.`scenecl.kind` = 'job'",
                              max_results=1000)
    records = list((tmp_path / "ray" / "runs" / "smoke" / "jobs").glob("*.json"))
    jobs = {r.data.tags["scenecl.job"] for r in runs if "/" not in r.data.tags["scenecl.job"]}
    assert jobs == {p.stem for p in records}
    assert {r.info.status for r in runs} == {"FINISHED"}
    assert all(r.data.tags.get("scenecl.node") for r in runs
               if "/" not in r.data.tags["scenecl.job"])  # where each job ran
    top = next(r for r in runs if "/" not in r.data.tags["scenecl.job"])  # not a selection's
    parent = client.get_run(top.data.tags["mlflow.parentRunId"])
    assert parent.data.tags["scenecl.kind"] == "parent" and parent.info.status == "FINISHED"

    # a rerun skips every finished job
    assert main(argv) == 0
    assert "all" in capsys.readouterr().out


def test_a_worker_killed_mid_job_is_retried_and_the_metrics_are_the_same(
        cluster, mlflow_server, smoke_cfg, tmp_path, local_scores, capsys):
    """On the grid's fine-tuning jobs (jobs are pure functions: their rows are the full grid's).
    The driver runs in this process; a thread kills the worker."""
    cfg = smoke_cfg.model_copy(update={"adapt": smoke_cfg.adapt.model_copy(
        update={"strategies": ["finetune"]})})
    path = smoke_file(cfg, tmp_path, "killed")
    killed = []
    killer = threading.Thread(target=lambda: killed.append(kill_worker("ray::finetune__")),
                              daemon=True)
    killer.start()
    try:
        code = main(["run", "--config", str(path), "--executor", "ray", "--ray-address",
                     cluster, "--tracking-uri", mlflow_server])
    finally:
        stop_killing.set()
        killer.join(timeout=60)
        stop_killing.clear()
    assert killed == [True], "no worker was killed"
    assert code == 0, capsys.readouterr().err
    expected = [r for r in local_scores if r[0].startswith(("pretrained__", "finetune__"))]
    assert scores(tmp_path / "killed" / "results" / "smoke" / "metrics.csv") == expected


stop_killing = threading.Event()  # the run ended: the killer gives up


def kill_worker(title: str, timeout: float = TIMEOUT) -> bool:
    """SIGKILL to a Ray worker running a task whose process title starts with ``title``, once
    it has run for a second; whether there was one."""
    deadline = time.time() + timeout
    while time.time() < deadline and not stop_killing.is_set():
        for pid in os.listdir("/proc"):
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if cmd.startswith(title):
                time.sleep(1.0)
                os.kill(int(pid), signal.SIGKILL)
                return True
        time.sleep(0.2)
    return False


def failing_grid(smoke_cfg, tmp_path: Path, name: str) -> Path:
    cfg = smoke_cfg.model_copy(update={
        "adapt": smoke_cfg.adapt.model_copy(update={"strategies": [FAILING]}),
        "executor": smoke_cfg.executor.model_copy(update={"on_error": "continue"})})
    return smoke_file(cfg, tmp_path, name)


def test_a_job_that_raises_is_not_retried_and_its_run_says_why(cluster, mlflow_server,
                                                               smoke_cfg, tmp_path, capsys):
    """``on_error: continue``: the reference jobs finish, each failing job is FAILED in MLflow
    once (no retry) with its error and node, its traceback from the worker is in its file, and
    the run ends with one line naming it and that file."""
    from mlflow.tracking import MlflowClient
    from testlab.failing import MESSAGE

    path = failing_grid(smoke_cfg, tmp_path, "failing")
    assert main(["run", "--config", str(path), "--executor", "ray", "--ray-address", cluster,
                 "--tracking-uri", mlflow_server]) == 2
    err = capsys.readouterr().err
    assert "job(s) did not finish" in err and MESSAGE in err and "Traceback" not in err
    jobs = tmp_path / "failing" / "runs" / "smoke" / "jobs"
    assert sorted(p.stem.split("__")[0] for p in jobs.glob("*.json")) == ["pretrained"] * 2
    logs = sorted(jobs.glob("*.log"))
    assert [p.stem for p in logs] == [f"testlab.failing-make_failing__{scene}__r1__s0"
                                      for scene in ("scene0000", "scene0001")]
    assert all("in make_failing" in p.read_text() for p in logs)
    last = err.strip().splitlines()[-1]  # the first to fail: either scene's, on either node
    assert any(f"first {p.stem}: RuntimeError: {MESSAGE} (traceback: {p})" in last for p in logs)

    client = MlflowClient(mlflow_server)
    exp = client.get_experiment_by_name("scenecl")
    runs = client.search_runs([exp.experiment_id], "tags.`scenecl.job` LIKE 'testlab%'")
    assert len(runs) == 2 and {r.info.status for r in runs} == {"FAILED"}  # once each
    assert all(MESSAGE in r.data.tags["scenecl.error"] and r.data.tags["scenecl.node"]
               for r in runs)


def test_the_local_executor_goes_on_after_a_failed_job_too(smoke_cfg, tmp_path, capsys):
    path = failing_grid(smoke_cfg, tmp_path, "failing-local")
    assert main(["run", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "job(s) did not finish" in err and "Traceback" not in err
    jobs = tmp_path / "failing-local" / "runs" / "smoke" / "jobs"
    assert len(list(jobs.glob("pretrained__*.json"))) == 2


def test_several_nodes_refuse_a_local_tracking_store(cluster, smoke_cfg, tmp_path, capsys):
    path = smoke_file(smoke_cfg, tmp_path, "sqlite")
    assert main(["run", "--config", str(path), "--executor", "ray",
                 "--ray-address", cluster]) == 2
    err = capsys.readouterr().err
    assert "2 nodes" in err and "mlflow server" in err and "--tracking-uri http" in err
    assert "Traceback" not in err


def test_a_driver_without_the_clusters_token_is_told_where_it_goes(cluster, smoke_cfg,
                                                                   tmp_path):
    """In a process of its own: Ray keeps the first token a process loads."""
    try:
        from ray._raylet import AuthenticationMode, get_authentication_mode
    except ImportError:
        pytest.skip("this Ray has no token authentication")
    if get_authentication_mode() != AuthenticationMode.TOKEN:
        pytest.skip("token authentication is off")
    path = smoke_file(smoke_cfg, tmp_path, "notoken")
    proc = forked.start(  # HOME: no ~/.ray/auth_token either (its template has no Ray loaded)
        "run", "--config", path, "--executor", "ray", "--ray-address", cluster,
        env={"RAY_AUTH_TOKEN": None, "HOME": str(tmp_path)})
    with killed_on_exit(proc):
        err = proc.communicate(timeout=TIMEOUT)[1]
    assert proc.returncode == 2, err
    last = err.strip().splitlines()[-1]  # after the log's lines: one line, what to do
    assert last.startswith(f"scenecl run: error: the Ray cluster at {cluster} wants its token")
    assert "~/.ray/auth_token" in last and "RAY_AUTH_TOKEN" in last
    assert "Traceback" not in err
    assert not (tmp_path / "notoken" / "runs" / "smoke" / "jobs").exists()


def test_ray_missing_says_how_to_install_it(smoke_cfg, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    path = smoke_file(smoke_cfg, tmp_path, "noray")
    assert main(["run", "--config", str(path), "--executor", "ray"]) == 2
    err = capsys.readouterr().err
    assert "pip install 'scenecl[ray]'" in err and "Traceback" not in err
    assert not (tmp_path / "noray" / "runs").exists()  # refused before any work


def test_a_node_that_cannot_see_the_storage_is_named(cluster, mlflow_server, smoke_cfg,
                                                     tmp_path, capsys):
    """A third node whose view of the runs folder is its own (a tmpfs mounted over it in a
    mount namespace of its own): the driver cannot read its token. Last: it leaves the
    cluster."""
    shared = tmp_path / "shared"
    shared.mkdir()
    private = ["unshare", "--mount", "--propagation", "private", "sh", "-c",
               f'mount -t tmpfs tmpfs "{shared}" && exec "$0" "$@"']
    if subprocess.run([*private, "true"], capture_output=True, timeout=60).returncode != 0:
        pytest.skip("needs a mount namespace (unshare --mount: root or user namespaces)")
    node = start_node(["--address", cluster], prefix=private)
    try:
        wait_nodes(3)
        cfg = smoke_cfg.model_copy(update={"runs_dir": str(shared / "runs")})
        path = tmp_path / "cfg.yaml"
        save_config(cfg, path)
        assert main(["run", "--config", str(path), "--executor", "ray", "--ray-address",
                     cluster, "--tracking-uri", mlflow_server]) == 2
    finally:
        stop_nodes(node)
    err = capsys.readouterr().err
    assert f"storage root {shared / 'runs' / 'smoke'} is not shared" in err
    assert "Traceback" not in err
