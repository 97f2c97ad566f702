"""``scenecl bench mapping``: speed and memory of semantic fusion and pseudo-label rendering.

On a synthetic sequence with 320x640 depth (generated once into ``<data.cache_dir>/bench``):

- integration: ours (:meth:`SemanticVolume.integrate`, TSDF + class counts) against Open3D's
  built-in TSDF-only ``VoxelBlockGrid.integrate`` with the same grid settings on the same
  frames, interleaved frame by frame in the same run (alternating which goes first);
- rendering: pseudo-labels (:meth:`PseudoLabelRenderer.render`) against a bare ray cast of the
  same mesh (Open3D's ``create_rays_pinhole`` + ``cast_rays``), interleaved pose by pose;
- map memory and GT-Pse (ground truth fused and rendered back at colour resolution).

Warm-up frames are run first and excluded; figures are medians.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import open3d.core as o3c

from scenecl.benchmark.config import load_config
from scenecl.benchmark.data.generated import read_stats
from scenecl.benchmark.data.scannet import ScanNetScene
from scenecl.benchmark.data.synthetic.generate import generate_scene
from scenecl.benchmark.home import project_path
from scenecl.benchmark.runtime.progress import Progress
from scenecl.mapping import PseudoLabelRenderer, SemanticVolume
from scenecl.mapping.camera import world_to_camera
from scenecl.mapping.volume import BLOCK_RESOLUTION

DEPTH_SIZE = (320, 640)
FRAMES = 40
WARMUP = 3
SCENE = "scene0000_00"


def bench_scene(cfg) -> ScanNetScene:
    """The benchmark sequence: room 0 of the config's synthetic seed, 320x640 depth."""

    root = project_path(cfg.data.cache_dir) / "bench" / f"mapping-{DEPTH_SIZE[0]}x{DEPTH_SIZE[1]}"
    generate_scene(root, SCENE, cfg.synthetic, kind="adaptation", depth_size=DEPTH_SIZE,
                   frames=FRAMES, progress=True)
    return ScanNetScene(root / "scans" / SCENE)


def _tsdf_only(volume: SemanticVolume) -> o3d.t.geometry.VoxelBlockGrid:
    """An Open3D grid with the same settings as the volume's, for the baseline."""
    return o3d.t.geometry.VoxelBlockGrid(
        ("tsdf", "weight"), (o3c.float32, o3c.float32), ((1,), (1,)), volume.voxel_size,  # type: ignore[arg-type]
        BLOCK_RESOLUTION, volume.grid.hashmap().capacity(), volume.device,
    )


def _interleaved(items, ours, base, desc: str) -> tuple[list[float], list[float]]:
    """Milliseconds of ``ours(item)`` and ``base(item)`` per item, alternating which runs
    first so that neither profits from the other's cache or allocator state."""
    times: tuple[list[float], list[float]] = ([], [])
    for i, item in enumerate(Progress(items, desc=desc, leave=False)):
        for k in ((0, 1) if i % 2 == 0 else (1, 0)):
            t0 = time.perf_counter()
            (ours, base)[k](item)
            times[k].append((time.perf_counter() - t0) * 1e3)
    return times


def run(args) -> int:
    cfg = load_config(getattr(args, "config", None), getattr(args, "overrides", None))
    load_before = os.getloadavg()[0]
    mapping = cfg.mapping
    scene = bench_scene(cfg)
    names = scene.valid_frames()
    K_d, K_c = scene.intrinsic_depth, scene.intrinsic_color
    frames = [(scene.depth(n), scene.pose(n), scene.label(n)) for n in names]

    # Warm-up (allocator, thread pools, caches), then the measured run.
    warm = SemanticVolume.from_config(mapping)
    warm_grid = _tsdf_only(warm)
    for depth, pose, labels in frames[:WARMUP]:
        warm.integrate(depth, K_d, pose, labels, K_c)
        _open3d_integrate(warm_grid, warm, depth, K_d, pose)
    rss0 = _rss()
    volume = SemanticVolume.from_config(mapping)
    grid = _tsdf_only(volume)
    ours, base = _interleaved(
        frames,
        lambda f: volume.integrate(f[0], K_d, f[1], f[2], K_c),
        lambda f: _open3d_integrate(grid, volume, f[0], K_d, f[1]),
        "integrate",
    )

    rss1 = _rss()
    t0 = time.perf_counter()
    renderer = PseudoLabelRenderer(volume, min_confidence=mapping.min_confidence)
    mesh_s = time.perf_counter() - t0
    h, w = DEPTH_SIZE
    scene_rc = renderer.raycasting_scene
    K_t = o3c.Tensor(K_d, o3c.float64)

    def bare(pose):
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            K_t, o3c.Tensor(world_to_camera(pose), o3c.float64), w, h
        )
        return scene_rc.cast_rays(rays)

    for _, pose, _ in frames[:WARMUP]:
        renderer.render(pose, K_d, DEPTH_SIZE)
        bare(pose)
    render_ms, cast_ms = _interleaved(
        frames, lambda f: renderer.render(f[1], K_d, DEPTH_SIZE), lambda f: bare(f[1]), "render"
    )

    # GT-Pse at colour resolution: accuracy on defined pixels, defined share of labelled ones.
    labelled = defined = correct = 0
    for _, pose, gt in frames:
        out, _ = renderer.render(pose, K_c, scene.color_size)
        lab = gt > 0
        hit = lab & (out > 0)
        labelled += int(lab.sum())
        defined += int(hit.sum())
        correct += int((hit & (out == gt)).sum())

    integrate_ms = float(np.median(ours))
    tsdf_ms = float(np.median(base))
    render_med = float(np.median(render_ms))
    cast_med = float(np.median(cast_ms))
    stats = read_stats(scene.dir) or {}
    result = {
        "integrate_ms_median": round(integrate_ms, 3),
        "open3d_tsdf_ms_median": round(tsdf_ms, 3),
        "integrate_ratio": round(integrate_ms / tsdf_ms, 3),
        "render_ms_median": round(render_med, 3),
        "raycast_ms_median": round(cast_med, 3),
        "render_fps": round(1e3 / render_med, 2),
        "raycast_fps": round(1e3 / cast_med, 2),
        "render_ratio": round(render_med / cast_med, 3),
        "map_bytes": volume.memory_bytes(),
        "rss_growth_bytes": rss1 - rss0,  # process RSS during integration, both grids
        "voxels": volume.num_voxels,
        "tsdf_blocks": volume.tsdf_block_count,
        "mesh_triangles": len(renderer.mesh),
        "mesh_seconds": round(mesh_s, 3),
        "gt_pse_accuracy": round(correct / max(defined, 1), 4),
        "gt_pse_defined": round(defined / max(labelled, 1), 4),
        "frames": len(frames),
        "warmup_frames": WARMUP,
        "depth_resolution": list(DEPTH_SIZE),
        "label_resolution": list(scene.color_size),
        "voxel_size": volume.voxel_size,
        "label_stride": volume.stride_for(K_d),
        "room_size": stats.get("room_size"),
        "noise": cfg.synthetic.noise,
        "threads": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        # Other processes on the machine slow both sides alike; the ratios are the robust part.
        "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "cpu": platform.processor() or platform.machine(),
        "open3d": o3d.__version__,
        "device": str(volume.device),
    }
    _print_table(result)
    if getattr(args, "json", None):
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


def _rss() -> int:
    import psutil

    return int(psutil.Process().memory_info().rss)


def _open3d_integrate(grid, volume: SemanticVolume, depth, K, pose) -> None:
    """Open3D's own TSDF integration of one depth frame (the baseline)."""
    image = o3d.t.geometry.Image(o3c.Tensor.from_numpy(depth)).to(volume.device)
    intr = o3c.Tensor(K, o3c.float64)
    extr = o3c.Tensor(world_to_camera(pose), o3c.float64)
    args = (1.0, volume.depth_max, volume.truncation_voxels)
    blocks = grid.compute_unique_block_coordinates(image, intr, extr, *args)
    grid.integrate(blocks, image, intr, extr, *args)


def _print_table(r: dict) -> None:
    rows = [
        ("semantic integrate (ours)", f"{r['integrate_ms_median']:.2f} ms", "<= 25 ms"),
        ("Open3D TSDF-only integrate", f"{r['open3d_tsdf_ms_median']:.2f} ms", ""),
        ("  ratio", f"{r['integrate_ratio']:.2f}x", "<= 1.5x"),
        ("pseudo-label render", f"{r['render_fps']:.1f} fps ({r['render_ms_median']:.2f} ms)",
         ">= 50 fps"),
        ("bare ray cast", f"{r['raycast_fps']:.1f} fps ({r['raycast_ms_median']:.2f} ms)", ""),
        ("  ratio", f"{r['render_ratio']:.2f}x", "<= 1.1x"),
        ("map memory", f"{r['map_bytes'] / 1e6:.1f} MB ({r['voxels']} labelled voxels)",
         "<= 60 MB"),
        ("GT-Pse accuracy / defined", f"{r['gt_pse_accuracy']:.1%} / {r['gt_pse_defined']:.1%}",
         ">= 90% / 85% (noisy depth)"),
    ]
    width = max(len(k) for k, _, _ in rows)
    vwidth = max(len(v) for _, v, _ in rows)
    print(
        f"mapping benchmark: {r['frames']} frames, depth {r['depth_resolution'][0]}x"
        f"{r['depth_resolution'][1]}, voxel {r['voxel_size']} m, {r['threads']} threads, "
        f"load average {r['load_average_1min'][0]}"
    )
    for k, v, target in rows:
        print(f"  {k:<{width}}  {v:<{vwidth}}  {target}".rstrip())

