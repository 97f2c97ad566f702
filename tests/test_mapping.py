"""mapping: semantic TSDF fusion, mesh, ray-traced pseudo-labels.

Most tests use an analytic scene: the inside of an axis-aligned box whose six faces carry
different NYU40 classes, rendered exactly (depth and labels) for pinhole cameras.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from scenecl.mapping import (
    PseudoLabelRenderer,
    SemanticVolume,
    apply_fallback,
    evidence,
    fuse_frames,
    resize_labels,
    scale_intrinsics,
)
from scenecl.mapping.camera import (
    pixel_correspondence,
    pixel_rays,
    subsample_intrinsics,
    world_to_camera,
)
from scenecl.mapping.volume import TOUCH_DENSE_CELLS

LO = np.array([0.0, 0.0, 0.0])
HI = np.array([4.02, 3.13, 2.51])  # not on the voxel lattice
FACE_CLASS = np.array([1, 8, 11, 16, 2, 22], np.uint8)  # -x, +x, -y, +y, floor, ceiling
VOXEL = 0.05
DEPTH_SIZE = (60, 80)
K_DEPTH = np.array([[70.0, 0, 40.0], [0, 70.0, 30.0], [0, 0, 1]])


def box_hits(K, size, pose):
    """z-depth, face index and world hit point of each pixel centre seen from inside the box."""
    h, w = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = d_cam @ pose[:3, :3].T
    o = pose[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (HI - o) / d, (LO - o) / d)
    t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
    axis = t.argmin(-1)
    z = np.take_along_axis(t, axis[..., None], -1)[..., 0]  # d_cam has z = 1: t is z-depth
    face = axis * 2 + (np.take_along_axis(d, axis[..., None], -1)[..., 0] > 0)
    return z.astype(np.float32), face, o + d * z[..., None]


def stripes(points, face):
    """Face class, alternating with 'chair' (5) in 0.4 m bands of height on the walls."""
    lab = FACE_CLASS[face].copy()
    band = (np.floor(points[..., 2] / 0.4) % 2 == 1) & (face < 4)
    lab[band] = 5
    return lab


def look_at(eye, target):
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, np.cross(z, x), z, eye
    return pose


def orbit_poses(n=24):
    poses = []
    for i in range(n):
        a = 2 * np.pi * i / n
        eye = np.array([2.0 + 0.6 * np.cos(a), 1.55 + 0.5 * np.sin(a), 1.3 + 0.2 * np.sin(3 * a)])
        look = np.array([np.cos(a + 1.2), np.sin(a + 1.2), -0.35 + 0.5 * (i % 3 == 0)])
        poses.append(look_at(eye, eye + look))
    return poses


# Labels from their own camera: 1.5x the depth resolution, other focal length and centre.
LABEL_SIZE = (90, 120)
K_LABEL = np.array([[80.0, 0, 58.0], [0, 80.0, 47.0], [0, 0, 1]])  # wider than depth


@pytest.fixture(scope="module")
def box_frames():
    frames = []
    for pose in orbit_poses():
        depth, _, _ = box_hits(K_DEPTH, DEPTH_SIZE, pose)
        _, face, pts = box_hits(K_LABEL, LABEL_SIZE, pose)
        frames.append((depth, K_DEPTH, pose, stripes(pts, face), K_LABEL))
    return frames


@pytest.fixture(scope="module")
def box_volume(box_frames):
    return fuse_frames(box_frames, voxel_size=VOXEL, device="cpu")


def face_distance(p):
    """Distance to the nearest face of the box, and that face's index."""
    d = np.stack([p[:, 0] - LO[0], HI[0] - p[:, 0], p[:, 1] - LO[1], HI[1] - p[:, 1],
                  p[:, 2] - LO[2], HI[2] - p[:, 2]], 1)
    return np.abs(d).min(1), np.abs(d).argmin(1), np.sort(np.abs(d), 1)[:, 1]


def test_tsdf_zero_crossing_and_sign_match_the_analytic_box(box_volume):
    mesh = box_volume.extract_mesh()
    assert len(mesh) > 1000
    dist, _, _ = face_distance(mesh.vertices)
    # The surface is where the box is; off by a little where a coarse depth pixel (3 cm at
    # 2 m) sees the wall at a grazing angle, as Open3D reads the depth of the nearest pixel.
    assert np.median(dist) < 0.05 * VOXEL and np.percentile(dist, 90) < 0.15 * VOXEL
    assert dist.max() < 0.5 * VOXEL
    # Voxels two steps in front of / behind the -x wall (away from other faces): the TSDF is
    # positive inside the room, negative behind the wall, and about the distance to the wall
    # (a projective distance is never shorter, but Open3D reads the nearest pixel's depth).
    _, face, second = face_distance(mesh.vertices)
    on_wall = mesh.vertices[(face == 0) & (dist < 0.01) & (second > 4 * VOXEL)][::5]
    assert len(on_wall) > 50
    trunc = box_volume.truncation_voxels * VOXEL
    for sign in (1, -1):
        p = on_wall + sign * np.array([2 * VOXEL, 0, 0])
        tsdf, weight = box_volume.tsdf_at(p)
        e = np.rint(p[:, 0] / VOXEL) * VOXEL - LO[0]  # signed distance of the voxel centre
        seen = weight > 0
        assert seen.mean() > 0.8
        assert (sign * tsdf[seen] * trunc >= 0.85 * np.abs(e[seen])).all()
        assert np.median(sign * tsdf[seen] * trunc / np.abs(e[seen])) < 1.3


def test_labels_follow_the_label_camera_not_the_depth_camera(box_frames, box_volume):
    mesh = box_volume.extract_mesh()
    v = mesh.vertices
    dist, face, second = face_distance(v)
    band_edge = np.abs(v[:, 2] / 0.4 - np.round(v[:, 2] / 0.4)) * 0.4
    clear = (second > 2 * VOXEL) & ((band_edge > 1.5 * VOXEL) | (face >= 4))
    truth = stripes(v, face)
    acc = (mesh.labels[clear] == truth[clear]).mean()
    assert acc > 0.98, acc
    assert (mesh.labels > 0).mean() > 0.98
    # Control: treating the labels as if taken by the depth camera misplaces them.
    as_depth = scale_intrinsics(K_DEPTH, DEPTH_SIZE, LABEL_SIZE)
    wrong = fuse_frames(
        [(d, K, p, lab, as_depth) for d, K, p, lab, _ in box_frames], voxel_size=VOXEL, device="cpu"
    ).extract_mesh()
    dist_w, face_w, second_w = face_distance(wrong.vertices)
    band_w = np.abs(wrong.vertices[:, 2] / 0.4 - np.round(wrong.vertices[:, 2] / 0.4)) * 0.4
    clear_w = (second_w > 2 * VOXEL) & ((band_w > 1.5 * VOXEL) | (face_w >= 4))
    acc_w = (wrong.labels[clear_w] == stripes(wrong.vertices, face_w)[clear_w]).mean()
    assert acc_w < acc - 0.05, (acc_w, acc)


def project_centres(src_K, src_size, dst_K):
    """Continuous destination pixel coordinates (u, v) of each source pixel centre."""
    v, u = np.mgrid[0 : src_size[0], 0 : src_size[1]].astype(np.float64) + 0.5
    x = (u - src_K[0, 2]) / src_K[0, 0]
    y = (v - src_K[1, 2]) / src_K[1, 1]
    return dst_K[0, 0] * x + dst_K[0, 2], dst_K[1, 1] * y + dst_K[1, 2]


def test_pixel_correspondence_between_cameras():
    # The label pixel under each depth pixel centre, checked against explicit projection.
    corr = pixel_correspondence(K_DEPTH, DEPTH_SIZE, K_LABEL, LABEL_SIZE).reshape(DEPTH_SIZE)
    i, j = 17, 63
    x = (j + 0.5 - K_DEPTH[0, 2]) / K_DEPTH[0, 0]
    y = (i + 0.5 - K_DEPTH[1, 2]) / K_DEPTH[1, 1]
    u = int(np.floor(K_LABEL[0, 0] * x + K_LABEL[0, 2]))
    v = int(np.floor(K_LABEL[1, 1] * y + K_LABEL[1, 2]))
    assert corr[i, j] == v * LABEL_SIZE[1] + u
    # The label camera sees more than the depth camera: every depth pixel lands inside, in the
    # label pixel containing its projected centre (float64 here, float32 rays there: centres
    # exactly on a pixel border may go either way, hence the tolerance).
    uu, vv = project_centres(K_DEPTH, DEPTH_SIZE, K_LABEL)
    rows, cols = np.divmod(corr, LABEL_SIZE[1])
    assert ((corr >= 0) & (corr < LABEL_SIZE[0] * LABEL_SIZE[1])).all()
    assert ((cols <= uu + 1e-4) & (uu - 1e-4 < cols + 1)).all()
    assert ((rows <= vv + 1e-4) & (vv - 1e-4 < rows + 1)).all()
    # The other way round, many label pixels fall outside the depth image: exactly those are
    # -1, the others are the depth pixel their centre falls into (no centre is near a border).
    back = pixel_correspondence(K_LABEL, LABEL_SIZE, K_DEPTH, DEPTH_SIZE).reshape(LABEL_SIZE)
    uu, vv = project_centres(K_LABEL, LABEL_SIZE, K_DEPTH)
    ui, vi = np.floor(uu).astype(np.int64), np.floor(vv).astype(np.int64)
    outside = (ui < 0) | (ui >= DEPTH_SIZE[1]) | (vi < 0) | (vi >= DEPTH_SIZE[0])
    assert 0.2 < outside.mean() < 0.8
    np.testing.assert_array_equal(back == -1, outside)
    np.testing.assert_array_equal(back[~outside], (vi * DEPTH_SIZE[1] + ui)[~outside])
    # The same camera at twice the resolution: pixel (i, j) covers (2i..2i+1, 2j..2j+1), its
    # centre is their common corner.
    K2 = scale_intrinsics(K_DEPTH, DEPTH_SIZE, (120, 160))
    corr2 = pixel_correspondence(K_DEPTH, DEPTH_SIZE, K2, (120, 160)).reshape(DEPTH_SIZE)
    rows, cols = np.divmod(corr2, 160)
    ii, jj = np.mgrid[0 : DEPTH_SIZE[0], 0 : DEPTH_SIZE[1]]
    assert (rows // 2 == ii).all() and (cols // 2 == jj).all()


def test_label_stride_keeps_the_rays_and_the_labels(box_frames, box_volume):
    K2 = subsample_intrinsics(K_DEPTH, 2)
    np.testing.assert_allclose(pixel_rays(K2, (30, 40)), pixel_rays(K_DEPTH, DEPTH_SIZE)[::2, ::2])
    # auto: 2 for a 640-pixel-wide depth camera (fx ~ 577) at 3 cm, 1 for this small one
    assert SemanticVolume(voxel_size=0.03, device="cpu").stride_for(np.diag([577, 577, 1])) == 2
    assert box_volume.stride_for(K_DEPTH) == 1
    strided = fuse_frames(box_frames, voxel_size=VOXEL, device="cpu", label_stride=2)
    assert 0 < strided.num_voxels < box_volume.num_voxels
    mesh = strided.extract_mesh()
    _, face, second = face_distance(mesh.vertices)
    edge = np.abs(mesh.vertices[:, 2] / 0.4 - np.round(mesh.vertices[:, 2] / 0.4)) * 0.4
    clear = (second > 2 * VOXEL) & ((edge > 1.5 * VOXEL) | (face >= 4))
    assert (mesh.labels[clear] == stripes(mesh.vertices, face)[clear]).mean() > 0.98
    assert (mesh.labels > 0).mean() > 0.98


def test_invalid_poses_and_empty_depth_are_skipped(box_frames):
    vol = SemanticVolume(voxel_size=VOXEL, device="cpu")
    depth, K, pose, lab, K_lab = box_frames[0]
    bad_poses = [np.full((4, 4), -np.inf), np.where(np.eye(4) > 0, np.nan, 0), 2 * pose, None]
    for bad in bad_poses:
        assert vol.integrate(depth, K, bad, lab, K_lab) is False
    assert vol.integrate(np.zeros_like(depth), K, pose, lab, K_lab) is False
    assert vol.integrate(np.full_like(depth, np.nan), K, pose, lab, K_lab) is False
    assert vol.integrate(np.full_like(depth, 50.0), K, pose, lab, K_lab) is False  # > depth_max
    assert vol.frames_integrated == 0 and vol.num_voxels == 0 and vol.tsdf_block_count == 0
    # NaN and 0 pixels inside an otherwise valid frame are just missing.
    holes = depth.copy()
    holes[:, :20] = np.nan
    holes[:10] = 0
    assert vol.integrate(holes, K, pose, lab, K_lab) is True
    assert vol.frames_integrated == 1 and vol.num_voxels > 0
    # Label 0 adds no evidence.
    before = vol.num_voxels
    assert vol.integrate(depth, K, pose, np.zeros_like(lab), K_lab) is True
    assert vol.num_voxels == before
    empty = SemanticVolume(voxel_size=VOXEL, device="cpu")
    renderer = PseudoLabelRenderer(empty)
    labels, conf = renderer.render(pose, K, DEPTH_SIZE)
    assert not labels.any() and not conf.any()


def test_a_frame_with_a_few_valid_depth_pixels_is_skipped(box_frames):
    # the touched blocks are found on a grid of sampled pixels (Open3D's): none is touched here
    depth, K, pose, lab, K_lab = box_frames[0]
    vol = fuse_frames(box_frames[:2], voxel_size=VOXEL, device="cpu")
    before = (vol.num_voxels, vol.tsdf_block_count, vol.frames_integrated)
    sparse = np.zeros_like(depth)
    sparse[31, 41] = depth[31, 41]
    assert vol.integrate(sparse, K, pose, lab, K_lab) is False
    assert (vol.num_voxels, vol.tsdf_block_count, vol.frames_integrated) == before


@pytest.mark.parametrize("dense_cells", [TOUCH_DENSE_CELLS, 0])
def test_the_touched_blocks_are_open3ds(box_frames, dense_cells):
    """Our block search finds the blocks of Open3D's ``compute_unique_block_coordinates``, on
    noisy depth with holes, readings at depth_max (Open3D leaves them out) and blocks on both
    sides of 0, with the bitmap and with the sorting (``dense_cells=0``), sorted by (z, y, x)."""
    vol = SemanticVolume(voxel_size=VOXEL, truncation_voxels=3.0, depth_max=3.0, device="cpu")
    rng = np.random.default_rng(0)
    shift = np.eye(4)
    shift[:3, 3] = [-2.0, -1.5, -1.2]  # the box around the origin: negative block coordinates
    found = []
    for depth, K, pose, _, _ in box_frames[::3]:
        depth = depth * rng.normal(1.0, 0.01, depth.shape).astype(np.float32)
        depth[rng.random(depth.shape) < 0.1] = 0.0
        depth[rng.random(depth.shape) < 0.05] = np.float32(vol.depth_max)
        depth[depth > vol.depth_max] = 0.0  # as the volume masks it
        extrinsic = world_to_camera(shift @ pose)
        ours = vol.touched_blocks(depth, K, extrinsic, dense_cells=dense_cells)
        theirs = vol.grid.compute_unique_block_coordinates(
            o3d.t.geometry.Image(o3d.core.Tensor(depth)), o3d.core.Tensor(K),
            o3d.core.Tensor(extrinsic), 1.0, vol.depth_max, vol.truncation_voxels,
        ).numpy()
        assert ours.dtype == np.int32 and len(ours) == len(np.unique(ours, axis=0))
        assert set(map(tuple, ours.tolist())) == set(map(tuple, theirs.tolist()))
        np.testing.assert_array_equal(np.lexsort(ours.T), np.arange(len(ours)))
        found.append(ours)
    assert min(map(len, found)) > 20
    assert (np.concatenate(found) < 0).any() and (np.concatenate(found) >= 0).any()


def test_counting_is_kimeras_bayesian_update():
    rng = np.random.default_rng(0)
    p = 0.7
    obs = rng.integers(1, 41, size=25)
    logp = np.full(40, np.log(1 / 40))
    for c in obs:  # Kimera: + log p for the measured class, + log(1 - p) for the others
        logp += np.where(np.arange(1, 41) == c, np.log(p), np.log(1 - p))
    bayes = np.exp(logp - logp.max())
    bayes /= bayes.sum()
    counts = np.bincount(obs - 1, minlength=40)[None].astype(np.uint16)
    np.testing.assert_allclose(evidence.posterior(counts, p)[0], bayes, rtol=1e-5)
    assert np.isclose(evidence.confidence(counts, p)[0], bayes.max())
    entropy = -(bayes * np.log(bayes)).sum()
    np.testing.assert_allclose(evidence.entropy(counts, p)[0], entropy, rtol=1e-5)
    # No evidence: uniform.
    assert np.isclose(evidence.confidence(np.zeros((1, 40), np.uint16), p)[0], 1 / 40)


def test_counts_saturate_by_halving_and_keep_the_majority():
    store = evidence.ClassCounts(VOXEL)
    vox = np.array([[3], [-2], [7]], np.int32)
    store.add(vox, np.array([4]), np.array([60000.0]))
    store.add(vox, np.array([9]), np.array([1000.0]))
    store.add(vox, np.array([4]), np.array([30000.0]))
    c = store.lookup(vox)[0]
    assert c.argmax() == 3 and c.max() <= 65535 and c[8] > 0
    assert store.voxel_count == 1
    coords, counts = store.voxels()
    np.testing.assert_array_equal(coords, [[3, -2, 7]])


def test_counts_equal_a_per_voxel_histogram_with_halving():
    """The vectorised add against the rule it implements, voxel by voxel: a frame adds its
    histogram of votes to each voxel it touches (halving the row while a count would pass
    65535) and counts one observing frame per voxel, however many votes it sent."""
    rng = np.random.default_rng(1)
    store = evidence.ClassCounts(VOXEL, block_capacity=16, slot_capacity=16)  # both must grow
    ref_counts: dict[tuple, np.ndarray] = {}
    ref_frames: dict[tuple, int] = {}
    for frame in range(12):
        n = int(rng.integers(1, 400))
        vox = rng.integers(-20, 20, size=(3, n)).astype(np.int32)  # repeats within a frame
        vox[:, : n // 2] = rng.integers(-2, 2, size=(3, n // 2))  # and across frames
        labels = rng.integers(1, 41, size=n)
        weights = rng.integers(1, 4, size=n)
        if frame in (5, 9):  # 3 x 40000 votes for one class of one voxel: halving
            vox[:, :3], labels[:3], weights[:3] = 0, 7, 40000
        store.add(vox, labels, weights)
        frame_hist: dict[tuple, np.ndarray] = {}
        for v, c, w in zip(map(tuple, vox.T), labels, weights, strict=True):
            frame_hist.setdefault(v, np.zeros(40, np.int64))[c - 1] += w
        for v, hist in frame_hist.items():
            row = ref_counts.get(v, np.zeros(40, np.int64)) + hist
            while row.max() > 65535:
                row = (row + 1) // 2
            ref_counts[v] = row
            ref_frames[v] = ref_frames.get(v, 0) + 1
    coords, counts, frames = store.voxels(with_frames=True)
    assert len(coords) == len(ref_counts) == store.voxel_count
    got = {tuple(c): (k, f) for c, k, f in zip(coords.tolist(), counts, frames, strict=True)}
    assert 32768 <= got[(0, 0, 0)][0][6] <= 65535  # halved (twice: 120000 votes a frame)
    for v, row in ref_counts.items():
        np.testing.assert_array_equal(got[v][0], row, err_msg=str(v))
        assert got[v][1] == ref_frames[v]
    np.testing.assert_array_equal(store.lookup(np.array(list(ref_counts)).T.astype(np.int32)),
                                  np.array(list(ref_counts.values())))


def test_missing_depth_casts_no_vote_with_depth_min_zero(box_frames):
    depth, K, pose, lab, K_lab = box_frames[0]
    holes = depth.copy()
    holes[:, : holes.shape[1] // 2] = 0.0  # the left half missing
    vol = SemanticVolume(voxel_size=VOXEL, depth_min=0.0, device="cpu")
    vol.integrate(holes, K, pose, lab, K_lab)
    camera = evidence.voxel_indices(pose[:3, 3][None], VOXEL)
    assert not vol.counts.lookup(camera).any()  # z = 0 would vote at the camera centre
    _, counts = vol.labelled_voxels()
    assert 0 < counts.sum() <= (holes > 0).sum()


@pytest.mark.parametrize("stride, table", [(1, None), (2, None), (1, 2)])
def test_the_fused_votes_are_those_of_single_pixels(box_frames, monkeypatch, stride, table):
    """The compiled pass (runs, merged repeats) against its definition, pixel by pixel: each
    vote pixel with depth in range and a label 1..40 counts one vote in the voxel
    round(M (z ray, 1)) of its surface point (the same float32 operations), one observing
    frame per voxel. Holes, NaN, far readings, unknown ids; a 2-entry merge table collides."""
    from scenecl.mapping import volume as volume_module

    if table:
        monkeypatch.setattr(volume_module, "VOTE_TABLE", table)
    rng = np.random.default_rng(3)
    vol = SemanticVolume(voxel_size=VOXEL, label_stride=stride, depth_max=4.0, device="cpu")
    ref_counts: dict[tuple, np.ndarray] = {}
    ref_frames: dict[tuple, int] = {}
    for depth, K, pose, labels, K_lab in box_frames[:8]:
        depth, labels = depth.copy(), labels.copy()
        depth[rng.random(depth.shape) < 0.05] = np.nan
        depth[rng.random(depth.shape) < 0.05] = 0
        labels[rng.random(labels.shape) < 0.05] = 0
        labels[rng.random(labels.shape) < 0.02] = 77
        assert vol.integrate(depth, K, pose, labels, K_lab)
        z = depth[::stride, ::stride]
        z = np.where((z >= 0.1) & (z <= 4.0), z, np.float32(0))
        K_s = subsample_intrinsics(K, stride) if stride > 1 else K
        rays = pixel_rays(K_s, z.shape)
        at = pixel_correspondence(K_s, z.shape, K_lab, labels.shape)
        lab = np.where(at >= 0, labels.ravel()[at], 0)
        lab[(z.ravel() == 0) | (lab > 40)] = 0
        x, y = z * rays[..., 0], z * rays[..., 1]
        M = (pose[:3] / VOXEL).astype(np.float32)
        vox = np.stack([np.rint(x * M[c, 0] + y * M[c, 1] + z * M[c, 2] + M[c, 3]).ravel()
                        for c in range(3)], 1).astype(np.int32)
        seen = set()
        for v, c in zip(map(tuple, vox[lab > 0].tolist()), lab[lab > 0], strict=True):
            ref_counts.setdefault(v, np.zeros(40, np.int64))[c - 1] += 1
            seen.add(v)
        for v in seen:
            ref_frames[v] = ref_frames.get(v, 0) + 1
    coords, counts, frames = vol.counts.voxels(with_frames=True)
    assert len(coords) == len(ref_counts) > 1000
    for v, k, f in zip(map(tuple, coords.tolist()), counts, frames, strict=True):
        np.testing.assert_array_equal(k, ref_counts[v], err_msg=str(v))
        assert f == ref_frames[v]


def test_render_reproduces_the_box_labels(box_frames, box_volume):
    renderer = PseudoLabelRenderer(box_volume)
    K_r = scale_intrinsics(K_DEPTH, DEPTH_SIZE, LABEL_SIZE)  # the depth camera's view
    accs, clear_accs, defined = [], [], []
    for _, _, pose, _, _ in box_frames[::4]:
        out, conf = renderer.render(pose, K_r, LABEL_SIZE)
        assert out.shape == LABEL_SIZE and out.dtype == np.uint8 and conf.dtype == np.float32
        _, face, pts = box_hits(K_r, LABEL_SIZE, pose)
        truth = stripes(pts, face)
        ok = out > 0
        defined.append(ok.mean())
        accs.append((out[ok] == truth[ok]).mean())
        # Away from stripe and face edges (a voxel and a half) the labels are exact.
        _, _, second = face_distance(pts.reshape(-1, 3))
        edge = np.abs(pts[..., 2] / 0.4 - np.round(pts[..., 2] / 0.4)) * 0.4
        away = second.reshape(LABEL_SIZE) > 1.5 * VOXEL
        clear = ok & away & ((edge > 1.5 * VOXEL) | (face >= 4))
        clear_accs.append((out[clear] == truth[clear]).mean())
        assert ((conf > 1 / 40) == ok).all() and (conf <= 1).all()
    assert np.mean(defined) > 0.97 and np.mean(accs) > 0.93, (accs, defined)
    assert np.mean(clear_accs) > 0.995, clear_accs
    # Smaller training resolution with scaled intrinsics.
    pose = box_frames[1][2]
    K_small = scale_intrinsics(K_r, LABEL_SIZE, (45, 60))
    small = renderer.render(pose, K_small, (45, 60))[0]
    _, face, pts = box_hits(K_small, (45, 60), pose)
    assert small.shape == (45, 60) and (small > 0).mean() > 0.97
    assert (small == stripes(pts, face)).mean() > 0.9
    # Soft labels: a distribution where defined, argmax = the hard label.
    soft = renderer.render_soft(pose, K_LABEL, LABEL_SIZE)
    hard = renderer.render(pose, K_LABEL, LABEL_SIZE)[0]
    assert soft.shape == (*LABEL_SIZE, 40) and soft.dtype == np.float16
    ok = hard > 0
    np.testing.assert_allclose(soft[ok].astype(np.float32).sum(-1), 1.0, atol=1e-2)
    assert (soft[ok].argmax(-1) + 1 == hard[ok]).all() and not soft[~ok].any()


def test_min_confidence_makes_uncertain_pixels_undefined(box_frames):
    # Every frame twice; the second time the wall stripes say 40 instead of 5: a tie there.
    relabelled = []
    for d, K, p, lab, K_lab in box_frames:
        relabelled.append((d, K, p, np.where(lab == 5, 40, lab).astype(np.uint8), K_lab))
    vol = fuse_frames(box_frames + relabelled, voxel_size=VOXEL, device="cpu")
    pose = box_frames[2][2]
    loose, loose_conf = PseudoLabelRenderer(vol).render(pose, K_DEPTH, DEPTH_SIZE)
    strict, strict_conf = PseudoLabelRenderer(vol, min_confidence=0.5).render(
        pose, K_DEPTH, DEPTH_SIZE
    )
    _, face, pts = box_hits(K_DEPTH, DEPTH_SIZE, pose)
    stripe = stripes(pts, face) == 5
    assert (loose > 0).mean() > 0.97 and 0.2 < stripe.mean() < 0.8
    tied = stripe & np.isin(loose, (5, 40))
    assert tied.mean() > 0.8 * stripe.mean() and (loose_conf[tied] < 0.5).all()
    assert (strict[tied] == 0).all() and (strict[~stripe] > 0).mean() > 0.8
    assert (strict_conf[strict > 0] >= 0.5).all() and (strict_conf[strict == 0] == 0).all()


def test_fallback():
    pseudo = np.array([[0, 3], [5, 0]], np.uint8)
    pred = np.array([[7, 7], [8, 8]], np.uint8)
    np.testing.assert_array_equal(apply_fallback(pseudo, pred, "ignore"), pseudo)
    np.testing.assert_array_equal(apply_fallback(pseudo, pred, "prediction"), [[7, 3], [5, 8]])
    # A prediction at another resolution is resampled by nearest neighbour.
    big = np.kron(pred, np.ones((3, 2), np.uint8))
    np.testing.assert_array_equal(apply_fallback(pseudo, big, "prediction"), [[7, 3], [5, 8]])
    with pytest.raises(ValueError):
        apply_fallback(pseudo, None, "prediction")
    with pytest.raises(ValueError):
        apply_fallback(pseudo, pred, "nearest")


def test_resize_labels_is_pillows_nearest():
    # The frame cache and every reference number were made with Pillow's NEAREST resize,
    # including its float64 rounding where a pixel centre falls exactly on a source edge.
    from PIL import Image

    rng = np.random.default_rng(0)
    shapes = [(1, 160, 1, 36), (18, 27, 27, 18), (480, 640, 128, 160), (968, 1296, 240, 320)]
    shapes += [tuple(s) for s in rng.integers(1, 700, (300, 4))]
    for H, W, h, w in shapes:
        labels = rng.integers(0, 41, (H, W), dtype=np.uint8)
        expected = np.asarray(Image.fromarray(labels).resize((w, h), Image.NEAREST))
        np.testing.assert_array_equal(resize_labels(labels, (h, w)), expected)


def test_ply_exports_are_readable(box_volume, tmp_path):
    mesh = box_volume.extract_mesh()
    for colors in ("labels", "confidence"):
        path = mesh.save(tmp_path / f"{colors}.ply", colors=colors)
        back = o3d.io.read_triangle_mesh(str(path))
        assert back.has_vertex_colors() and len(back.vertices) == len(mesh.vertices)
        assert len(back.triangles) == len(mesh)
        rgb = np.asarray(back.vertex_colors)
        assert rgb.min() >= 0 and rgb.max() <= 1 and len(np.unique(rgb.round(3), axis=0)) > 1


def test_from_config_and_memory(box_frames):
    from scenecl.benchmark.config import MappingConfig

    cfg = MappingConfig(voxel_size=0.04, measurement_prob=0.8, device="cpu", block_count=500)
    vol = SemanticVolume.from_config(cfg)
    assert vol.voxel_size == 0.04 and vol.measurement_prob == 0.8
    base = vol.memory_bytes()
    for f in box_frames[:6]:
        vol.integrate(*f[:3], labels=f[3], label_intrinsic=f[4])
    assert vol.memory_bytes() >= base and vol.num_voxels > 0
    assert 1 / 40 < vol.mean_confidence() <= 1
    with pytest.raises(ValueError):
        SemanticVolume(measurement_prob=0.4)
    with pytest.raises(ValueError):
        SemanticVolume(device="tpu")


# -- the synthetic generator's scenes, through the `scenecl pseudo-label` command ------------
SMOKE_FRAMES = 30  # smoke's 15 frames leave too much of the room unseen for a fair GT-Pse


@pytest.fixture(scope="module")
def smoke_scenes(tmp_path_factory):
    """One smoke-config room rendered with a clean and with the default (noisy) sensor."""
    from scenecl.benchmark.config import load_config
    from scenecl.benchmark.data.synthetic.generate import generate_scene

    cfg = load_config("configs/smoke.yaml").synthetic
    scenes = {}
    for noise in (0.0, cfg.noise):
        root = tmp_path_factory.mktemp(f"smoke-noise{noise}")
        generate_scene(root, "scene0000_00", cfg, noise=noise, frames=SMOKE_FRAMES)
        scenes[noise] = root / "scans" / "scene0000_00"
    return scenes


def _pseudo_label(scene_dir, out, *extra):
    import json

    from scenecl.benchmark.cli import main

    rc = main(["pseudo-label", "--scene", str(scene_dir), "--out", str(out),
               "--config", "configs/smoke.yaml", *extra])
    assert rc == 0
    return json.loads((out / "summary.json").read_text())


@pytest.mark.parametrize("noise,min_acc", [(0.0, 0.95), (1.0, 0.90)])
def test_gt_pse_reproduces_ground_truth(smoke_scenes, tmp_path, noise, min_acc, capsys):
    from PIL import Image

    from scenecl.benchmark.data.scannet import ScanNetScene

    scene_dir = smoke_scenes[noise]
    s = _pseudo_label(scene_dir, tmp_path, "--labels", "gt")
    assert s["gt_accuracy_defined"] >= min_acc and s["gt_defined_fraction"] >= 0.85, s
    assert "of those correct" in capsys.readouterr().out
    scene = ScanNetScene(scene_dir)
    valid = [n for n in scene.frames if scene.pose(n) is not None]
    invalid = sorted(set(scene.frames) - set(valid), key=int)
    assert invalid and s["frames_skipped"] == invalid  # the generator marks some poses invalid
    assert s["frames_integrated"] == len(valid) and s["frames_rendered"] == len(valid)
    for key in ("integrate_ms_median", "render_ms_median", "map_bytes", "voxels"):
        assert s[key] > 0
    png = np.asarray(Image.open(tmp_path / "labels" / f"{valid[0]}.png"))
    assert png.dtype == np.uint8 and png.shape == scene.color_size
    assert not (tmp_path / "labels" / f"{invalid[0]}.png").exists()
    for ply in ("mesh.ply", "confidence.ply"):
        assert o3d.io.read_triangle_mesh(str(tmp_path / ply)).has_vertex_colors()


def test_pseudo_label_from_predictions_with_fallback(smoke_scenes, tmp_path):
    from PIL import Image

    from scenecl.benchmark.data.scannet import ScanNetScene

    scene = ScanNetScene(smoke_scenes[0.0])
    valid = [n for n in scene.frames if scene.pose(n) is not None]
    pred_dir = tmp_path / "pred"
    pred_dir.mkdir()
    h, w = scene.color_size
    for n in valid:  # "predictions" at half resolution: ground truth, left quarter always 40
        p = resize_labels(scene.label(n), (h // 2, w // 2)).copy()
        p[:, : w // 8] = 40
        Image.fromarray(p).save(pred_dir / f"{n}.png")
    ignore = _pseudo_label(scene.dir, tmp_path / "ignore", "--labels", f"pred:{pred_dir}",
                           "--fallback", "ignore")
    fill = _pseudo_label(scene.dir, tmp_path / "fill", "--labels", f"pred:{pred_dir}",
                         "--fallback", "prediction", "--min-confidence", "0.3")
    assert ignore["fallback"] == "ignore" and fill["mapping"]["min_confidence"] == 0.3
    a = np.asarray(Image.open(tmp_path / "ignore" / "labels" / f"{valid[3]}.png"))
    b = np.asarray(Image.open(tmp_path / "fill" / "labels" / f"{valid[3]}.png"))
    assert a.shape == b.shape == scene.color_size
    assert (b > 0).mean() > (a > 0).mean() and (b > 0).mean() > 0.99
    # Where the pseudo-label was undefined, the fallback is the prediction (upsampled).
    pred = resize_labels(np.asarray(Image.open(pred_dir / f"{valid[3]}.png")), scene.color_size)
    np.testing.assert_array_equal(b[a == 0], pred[a == 0])


def test_bad_frames_error_or_skip(smoke_scenes, tmp_path):
    import shutil

    from scenecl.benchmark.cli import main

    scene_dir = tmp_path / "scans" / "scene0000_00"
    shutil.copytree(smoke_scenes[0.0], scene_dir)
    shutil.copy(smoke_scenes[0.0].parent.parent / "scannetv2-labels.combined.tsv", tmp_path)
    (scene_dir / "depth" / "3.png").write_bytes(b"not a png")
    args = ["pseudo-label", "--scene", str(scene_dir), "--labels", "gt",
            "--config", "configs/smoke.yaml"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 2  # BadFrameError, clear message
    s = _pseudo_label(scene_dir, tmp_path / "b", "--labels", "gt", "data.on_bad_frame=skip")
    assert "3" in s["frames_skipped"] and "corrupt" in s["skip_reasons"]["3"]
    assert (tmp_path / "b" / "labels" / "3.png").exists()  # its pose is fine: it is still rendered
    assert main([*args, "--out", str(tmp_path / "c"), "--voxel-size", "-1"]) == 2
    assert main(["pseudo-label", "--scene", str(scene_dir), "--labels", "pred:/nonexistent",
                 "--out", str(tmp_path / "d")]) == 2
