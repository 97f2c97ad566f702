"""The README's code runs: the Avalanche script on the stream, and a strategy of one's own named in
a config. Each block is read from README.md, so the documentation cannot rot."""

import os
import re
import subprocess
import sys
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_block(marker: str) -> str:
    """The first ```python block after ``<!-- marker``."""
    text = README.read_text()
    m = re.search(rf"<!-- {marker}[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert m, f"README.md has no python block after <!-- {marker}"
    return m.group(1)


def run_python(code: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True,
                          timeout=600, env={**os.environ, **(env or {})})


def test_the_avalanche_script_runs_on_the_stream(smoke_root, smoke_cache, tmp_path):
    # the preset's relative data and cache folders, pointing at the session's smoke data
    (tmp_path / ".cache").mkdir()
    (tmp_path / ".cache" / "smoke-data").symlink_to(smoke_root)
    (tmp_path / ".cache" / "scenecl").symlink_to(smoke_cache)
    out = run_python(readme_block("readme-example"), tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = [line for line in out.stdout.splitlines() if line.startswith("scene")]
    assert [line.split()[0] for line in lines] == ["scene0000", "scene0001"]
    # dense stream accuracy from the default evaluator, a fraction
    for line in lines:
        values = [float(v) for v in re.findall(r": ([0-9.]+)", line)]
        assert values and all(0.0 < v <= 1.0 for v in values), line


def test_a_strategy_of_ones_own_named_in_the_config(smoke_cfg, tmp_path):
    from scenecl.benchmark.checkpoint import load_checkpoint
    from scenecl.benchmark.config import save_config
    from scenecl.benchmark.pretrain import ensure_pretrained

    pkg = tmp_path / "mylab"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "strategies.py").write_text(readme_block("readme-strategy"))
    cfg_path = tmp_path / "cfg.yaml"
    save_config(smoke_cfg, cfg_path)
    code = ("import sys; from scenecl.benchmark.cli import main; sys.exit(main(sys.argv[1:]))")
    cmd = [sys.executable, "-c", code, "run", "--config", str(cfg_path),
           "adapt.strategies=['mylab.strategies:make_frozen_stem']", "data.scenes=[scene0000]"]
    out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600,
                         env={**os.environ, "PYTHONPATH": str(tmp_path)})
    assert out.returncode == 0, out.stderr[-3000:]
    table = (Path(smoke_cfg.results_dir) / "smoke" / "table.md").read_text()
    assert "2-frozen_stem" in table
    # the strategy ran as written: the frozen stage kept its pre-trained weights, the rest moved
    ckpts = list((Path(smoke_cfg.runs_dir) / "smoke" / "checkpoints").glob("mylab*__r1__*.pt"))
    assert len(ckpts) == 1
    adapted = load_checkpoint(ckpts[0])["state_dict"]
    smoke_cfg.data.scenes = ["scene0000"]  # as run: the pool is the other scenes
    start = load_checkpoint(ensure_pretrained(smoke_cfg))["state_dict"]
    weights = [k for k in start if k.endswith("weight") and "bn" not in k]
    stem = [k for k in weights if k.startswith("downsample.") and start[k].ndim == 4]
    rest = [k for k in weights if k.startswith("classifier.")]
    assert stem and all(torch.equal(adapted[k], start[k]) for k in stem)
    assert any(not torch.equal(adapted[k], start[k]) for k in rest)
