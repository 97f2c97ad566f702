"""The synthetic benchmark's realism factors (``synthetic.pose_error``, ``synthetic.label_filt``):
each changes what it should and nothing else, and while off the data, its fingerprints and the
config's keys are what they were before the factors existed."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from scenecl.benchmark.config import load_config
from scenecl.benchmark.data.scannet import ScanNetScene
from scenecl.benchmark.data.synthetic.generate import generate_scene, plan
from scenecl.benchmark.data.synthetic.label_filt import LabelFilt, filtered_labels
from scenecl.benchmark.data.synthetic.pose_error import PoseError, recorded_poses
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.models.pretrained import pretrain_key

POSE_ERROR = ["synthetic.pose_error.drift_cm=2", "synthetic.pose_error.drift_deg=0.5",
              "synthetic.pose_error.jitter_mm=2", "synthetic.pose_error.jitter_deg=0.1"]
LABEL_FILT = ["synthetic.label_filt.boundary_px=6", "synthetic.label_filt.unannotated=0.1"]
TINY = ["synthetic.depth_size=[48, 64]", "synthetic.invalid_pose_fraction=0"]


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt((x**2).sum(-1).mean()))


def _straight_walk(n: int) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = 0.04 * np.arange(n)  # 4 cm per frame
    return poses


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle (rad) between the rotations of pose stacks a and b."""
    rel = np.einsum("nji,njk->nik", a[:, :3, :3], b[:, :3, :3])
    return np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))


def test_drift_has_the_stated_size_starts_at_zero_and_grows():
    true = _straight_walk(400)
    rec = recorded_poses(true, PoseError(drift_cm=2, drift_deg=0.5), np.random.default_rng(0))
    err = rec[:, :3, 3] - true[:, :3, 3]
    assert _rms(err) == pytest.approx(0.02, rel=1e-9)
    assert np.degrees(np.sqrt((_angles(true, rec) ** 2).mean())) == pytest.approx(0.5, rel=1e-6)
    assert np.allclose(rec[0], true[0])  # the reconstruction's world starts at the first camera
    # a random walk: neighbours differ by little, the error grows along the path
    assert np.linalg.norm(np.diff(err, axis=0), axis=1).max() < 0.005
    assert _rms(err[-100:]) > _rms(err[:100])
    for r in rec[:, :3, :3]:
        assert np.allclose(r.T @ r, np.eye(3)) and np.linalg.det(r) == pytest.approx(1)


def test_jitter_has_the_stated_size_per_frame():
    true = _straight_walk(4000)
    rec = recorded_poses(true, PoseError(jitter_mm=2, jitter_deg=0.1), np.random.default_rng(1))
    err = rec[:, :3, 3] - true[:, :3, 3]
    assert _rms(err) == pytest.approx(0.002, rel=0.05)
    assert np.degrees(np.sqrt((_angles(true, rec) ** 2).mean())) == pytest.approx(0.1, rel=0.05)
    # independent per frame: no drift
    assert abs(np.corrcoef(err[:-1, 0], err[1:, 0])[0, 1]) < 0.1


def test_boundary_band_and_unannotated_objects_only_unlabel():
    instance = np.zeros((20, 30), np.int32)
    instance[5:15, 5:12] = 1  # an object in front of the wall 0
    instance[5:15, 20:28] = 2  # another
    instance[:, 29] = -1  # no surface (a window)
    label = np.where(instance == 1, 5, np.where(instance == 2, 7, 1)).astype(np.uint16)
    label[instance == -1] = 0
    out = filtered_labels(label, instance, 2, np.array([2]))
    assert ((out == label) | (out == 0)).all()  # pixels only lose their label
    assert (out[instance == 2] == 0).all()  # the unannotated object
    # the band: 2 pixels on either side of the boundary between 0 and 1, none inside
    assert (out[5:15, 3:7] == 0).all() and (out[5:15, 10:14] == 0).all()
    assert (out[7:13, 7:10] == 5).all() and (out[:3, :27] == 1).all()
    assert (out[:, 27:29] == 0).all()  # next to the window
    assert np.array_equal(filtered_labels(label, instance, 0, []), label)
    # boundary_px is at ScanNet's 1296-pixel width: 6 px there is 3 at 640, at least 1
    assert [LabelFilt(boundary_px=6).band_radius(w) for w in (1296, 640, 64)] == [6, 3, 1]
    assert LabelFilt().band_radius(640) == 0


def test_factors_off_leave_config_keys_and_fingerprints_as_they_were():
    cfg = load_config("smoke")
    assert not {"pose_error", "label_filt"} & set(cfg.to_dict()["synthetic"])
    assert all(not {"pose_error", "label_filt"} & set(j.fingerprint()) for j in plan(cfg.synthetic))
    on = load_config("smoke", POSE_ERROR + LABEL_FILT)
    assert on.to_dict()["synthetic"]["pose_error"]["drift_cm"] == 2
    assert on.hash() != cfg.hash()
    jobs = {j.name: j.fingerprint() for j in plan(on.synthetic)}
    assert jobs["scene0000_00"]["pose_error"]["jitter_mm"] == 2
    assert "pose_error" not in jobs["scene0010_00"]  # pre-training poses stay exact
    assert jobs["scene0010_00"]["label_filt"]["unannotated"] == 0.1  # its labels do not
    # the pre-trained network depends on the labels' factor, not on the poses'
    assert pretrain_key(load_config("smoke", POSE_ERROR)) == pretrain_key(cfg)
    assert pretrain_key(load_config("smoke", LABEL_FILT)) != pretrain_key(cfg)


def _sequence(root, overrides, name="scene0000_00"):
    cfg = load_config("smoke", TINY + overrides).synthetic
    generate_scene(root, name, cfg, frames=12)
    return ScanNetScene(root / "scans" / name)


def _files(scene: ScanNetScene, kind: str) -> list[bytes]:
    return [scene.path(kind, f).read_bytes() for f in scene.frames]


def _raw_labels(scene: ScanNetScene) -> np.ndarray:
    """The label-filt images as written: raw ids (``scene.label`` maps them to NYU40)."""
    return np.stack([np.asarray(Image.open(scene.path("label-filt", f))) for f in scene.frames])


@pytest.fixture(scope="module")
def exact(tmp_path_factory):
    return _sequence(tmp_path_factory.mktemp("exact"), [])


def test_pose_error_changes_the_recorded_poses_only(exact, tmp_path):
    scene = _sequence(tmp_path, POSE_ERROR)
    for kind in ("color", "depth", "label-filt"):
        assert _files(scene, kind) == _files(exact, kind), kind
    true = np.stack([exact.pose(f) for f in exact.frames])
    rec = np.stack([scene.pose(f) for f in scene.frames])
    err = rec[:, :3, 3] - true[:, :3, 3]
    assert 0.01 < _rms(err) < 0.03  # 2 cm of drift, 2 mm of jitter
    assert 0.2 < np.degrees(np.sqrt((_angles(true, rec) ** 2).mean())) < 0.8
    stats = json.loads((scene.dir / "synthetic.json").read_text())
    assert stats["generator"]["pose_error"]["drift_cm"] == 2
    # the pre-training rooms keep exact poses
    pool = _sequence(tmp_path, POSE_ERROR, "scene0010_00")
    again = _sequence(tmp_path / "exact_pool", [], "scene0010_00")
    assert _files(pool, "pose") == _files(again, "pose")


def test_label_filt_unlabels_pixels_and_changes_nothing_else(exact, tmp_path):
    scene = _sequence(tmp_path, ["synthetic.label_filt.boundary_px=13"])  # 1 px at 128 wide
    for kind in ("color", "depth", "pose"):
        assert _files(scene, kind) == _files(exact, kind), kind
    before, after = _raw_labels(exact), _raw_labels(scene)
    assert ((after == before) | (after == 0)).all()
    lost = (after == 0) & (before > 0)
    assert 0.02 < lost.mean() < 0.3
    # only along boundaries: a pixel that lost its label has a differently labelled neighbour,
    # but for boundaries between two objects of one label (walls meeting in a corner); random
    # pixels would have one at about 1 in 5
    pad = np.pad(before, ((0, 0), (1, 1), (1, 1)), mode="edge")
    h, w = before.shape[1:]
    neighbour_differs = np.zeros(before.shape, bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            neighbour_differs |= pad[:, 1 + dy:1 + dy + h, 1 + dx:1 + dx + w] != before
    assert neighbour_differs[lost].mean() > 0.85 > 0.2 > neighbour_differs.mean()


def test_unannotated_objects_lose_all_their_pixels(exact, tmp_path):
    scene = _sequence(tmp_path, ["synthetic.label_filt.unannotated=0.5"])
    before, after = _raw_labels(exact), _raw_labels(scene)
    assert ((after == before) | (after == 0)).all() and (after != before).any()
    # whole objects: no class keeps a few stray pixels in one frame and loses the rest
    for f in range(len(before)):
        for c in np.unique(before[f][after[f] != before[f]]):
            assert not (after[f][before[f] == c] == c).all()


def test_factors_on_over_data_made_without_them_is_an_error(exact):
    cfg = load_config("smoke", TINY + LABEL_FILT).synthetic
    with pytest.raises(UserError, match="not generated with these settings"):
        generate_scene(exact.dir.parent.parent, "scene0000_00", cfg, frames=12)
