"""The documentation's code runs and its references hold. The examples are read from their pages
(a strategy, a model and a mapping backend of one's own, the Avalanche script on the stream) and
executed, so the documentation cannot rot; the README's and the pages' links name files that
exist, every page is in the site's navigation, and every ``make`` target they name is in the
Makefile."""

import json
import re
from pathlib import Path

import numpy as np
import torch
import yaml
from in_process import python, scenecl

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"
PAGES = [REPO / "README.md", *sorted(DOCS.rglob("*.md"))]


def docs_block(page: str, marker: str) -> str:
    """The first ```python block after ``<!-- marker`` in ``docs/<page>``."""
    text = (DOCS / page).read_text()
    m = re.search(rf"<!-- {marker}[^>]*-->\s*```python\n(.*?)```", text, re.S)
    assert m, f"docs/{page} has no python block after <!-- {marker}"
    return m.group(1)


def package(root: Path, module: str, code: str) -> None:
    """``root/mylab/<module>.py`` holding ``code``, as the pages' examples are laid out."""
    pkg = root / "mylab"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / f"{module}.py").write_text(code)


def test_the_avalanche_script_runs_on_the_stream(smoke_root, smoke_cache, tmp_path, capfd):
    # the preset's relative data and cache folders under the project home, pointing at the
    # session's smoke data; the script runs in another folder
    home, elsewhere = tmp_path / "home", tmp_path / "elsewhere"
    (home / ".cache").mkdir(parents=True)
    (home / ".cache" / "smoke-data").symlink_to(smoke_root)
    (home / ".cache" / "scenecl").symlink_to(smoke_cache)
    elsewhere.mkdir()
    out = python(capfd, docs_block("extending/baseline.md", "docs-stream"), cwd=elsewhere,
                 env={"SCENECL_HOME": str(home)})
    assert out.returncode == 0, out.stderr[-3000:]
    # the data was found under the home, and nothing was made beside the script: no ./.cache,
    # ./runs, mlflow.db; nor a tracking store in the home
    assert list(elsewhere.iterdir()) == []
    assert [p.name for p in home.iterdir()] == [".cache"]
    lines = [line for line in out.stdout.splitlines() if line.startswith("scene")]
    assert [line.split()[0] for line in lines] == ["scene0000", "scene0001"]
    # dense stream accuracy from the default evaluator, a fraction
    for line in lines:
        values = [float(v) for v in re.findall(r": ([0-9.]+)", line)]
        assert values and all(0.0 < v <= 1.0 for v in values), line


def test_a_strategy_of_ones_own_named_in_the_config(smoke_cfg, tmp_path, capfd):
    from scenecl.benchmark.config import save_config
    from scenecl.benchmark.models.checkpoint import load_checkpoint
    from scenecl.benchmark.pipeline.pretraining import ensure_pretrained

    package(tmp_path, "strategies", docs_block("extending/baseline.md", "docs-strategy"))
    cfg_path = tmp_path / "cfg.yaml"
    save_config(smoke_cfg, cfg_path)
    out = scenecl(capfd, "run", "--config", cfg_path,
                  "adapt.strategies=['mylab.strategies:make_frozen_stem']",
                  "data.scenes=[scene0000]", cwd=tmp_path, import_from=(tmp_path,))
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


def test_a_model_of_ones_own_built_by_name(tmp_path, capfd):
    package(tmp_path, "models", docs_block("extending/model.md", "docs-model"))
    # as the page runs it: named in the config, with its option
    code = """
import torch
from scenecl.benchmark.config import load_config
from scenecl.benchmark.models.registry import build_model

cfg = load_config("smoke", ["model.name=mylab.models:fast_scnn_dropout", "model.options={p: 0.2}"])
net = build_model(cfg.model).eval()
x = torch.rand(2, 3, 64, 96)
with torch.no_grad():
    logits = net(x)
    assert logits.shape == (2, 40, 64, 96), logits.shape
    assert torch.equal(logits, net.decode(net.encode(x), x.shape[-2:]))
    main, aux = net.forward_with_aux(x)
    assert torch.equal(main, logits) and aux == []
print("dropout", net.classifier[0].p)
"""
    out = python(capfd, code, cwd=tmp_path, import_from=(tmp_path,))
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.split() == ["dropout", "0.2"]


def test_a_mapping_backend_of_ones_own_named_in_the_config(smoke_root, tmp_path, capfd):
    """The page's nearest-frame backend, named as the page does, maps a smoke scene: every
    frame renders its own ground truth, unlike the TSDF's, and there is no mesh to write."""
    from PIL import Image

    from scenecl.benchmark.cli.entry import main
    from scenecl.benchmark.data.scannet import ScanNetScene

    package(tmp_path, "mapping", docs_block("extending/mapping.md", "docs-mapper"))
    scene = ScanNetScene(smoke_root / "scans" / "scene0000_00")
    args = ["pseudo-label", "--config", "smoke", "--scene", str(scene.dir), "--labels", "gt"]
    out = scenecl(capfd, *args, "--out", tmp_path / "nearest",
                  "mapping.backend=mylab.mapping:NearestFrame", cwd=tmp_path,
                  import_from=(tmp_path,))
    assert out.returncode == 0, out.stderr[-3000:]
    assert "; preview.png and summary.json to" in out.stdout
    assert main([*args, "--out", str(tmp_path / "tsdf")]) == 0
    summary = json.loads((tmp_path / "nearest" / "summary.json").read_text())
    assert summary["mapping"]["backend"] == "mylab.mapping:NearestFrame"
    assert summary["voxels"] == 0 and summary["mesh_vertices"] is None
    assert not (tmp_path / "nearest" / "mesh.ply").exists()
    assert summary["frames_rendered"] > 1
    differ = 0
    for png in sorted((tmp_path / "nearest" / "labels").glob("*.png")):
        nearest = np.asarray(Image.open(png))
        np.testing.assert_array_equal(nearest, scene.label(png.stem))
        differ += not np.array_equal(nearest, np.asarray(Image.open(tmp_path / "tsdf" /
                                                                   "labels" / png.name)))
    assert differ == summary["frames_rendered"]


LINK = re.compile(r"\]\(([^)\s]+)\)|<img src=\"([^\"]+)\"")


def test_the_links_of_the_readme_and_the_pages_name_files_that_exist():
    for page in PAGES:
        for m in LINK.finditer(page.read_text()):
            target = (m.group(1) or m.group(2)).split("#")[0]
            if target and "://" not in target:
                assert (page.parent / target).exists(), f"{page.relative_to(REPO)}: {target}"


def _nav_pages(nav) -> list[str]:
    pages = []
    for item in nav:
        value = next(iter(item.values())) if isinstance(item, dict) else item
        pages += _nav_pages(value) if isinstance(value, list) else [value]
    return pages


def test_every_page_is_in_the_sites_navigation():
    listed = _nav_pages(yaml.safe_load((REPO / "mkdocs.yml").read_text())["nav"])
    on_disk = sorted(p.relative_to(DOCS).as_posix() for p in DOCS.rglob("*.md"))
    assert sorted(listed) == on_disk


def test_the_make_targets_the_pages_name_exist():
    targets = set(re.findall(r"^([a-z][\w-]*):", (REPO / "Makefile").read_text(), re.M))
    named = {t for page in PAGES
             for t in re.findall(r"(?:^|`)make ([a-z][\w-]*)", page.read_text(), re.M)}
    assert {"demo", "docs", "run", "test"} <= named
    assert named <= targets, named - targets
