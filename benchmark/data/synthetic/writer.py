"""Writing one sequence in ScanNet's export layout, atomically.

A sequence is written into ``<root>/.partial/<name>/`` and renamed to ``<root>/scans/<name>/``
only when complete, so an interrupted run never leaves a half-written scene where readers
look, and a rerun can skip every scene folder that exists.

Files (see :mod:`scenecl.benchmark.data.scannet`): ``color/<n>.jpg``, ``depth/<n>.png`` (uint16 mm),
``pose/<n>.txt`` (4×4 camera-to-world, all ``-inf`` when invalid), ``label-filt/<n>.png``
(uint16 raw ids), ``intrinsic/{intrinsic,extrinsic}_{color,depth}.txt``, the ScanNet-style
``<name>.txt`` metadata and ``synthetic.json`` (generator settings and statistics).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
from PIL import Image

from scenecl.benchmark.data.generated import STATS_FILE

JPEG_QUALITY = 90


def _matrix_text(m: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.8f}" for v in row) + "\n" for row in m)


def _intrinsic4(k: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = k
    return out


class SequenceWriter:
    """Writes the files of one sequence; :meth:`commit` moves it into ``scans/``."""

    def __init__(self, root: str | Path, name: str):
        self.root = Path(root)
        self.name = name
        self.final = self.root / "scans" / name
        self.tmp = self.root / ".partial" / name
        if self.tmp.exists():  # leftovers of an interrupted run
            shutil.rmtree(self.tmp)
        for sub in ("color", "depth", "pose", "label-filt", "intrinsic"):
            (self.tmp / sub).mkdir(parents=True)

    def write_intrinsics(self, k_color: np.ndarray, k_depth: np.ndarray) -> None:
        d = self.tmp / "intrinsic"
        (d / "intrinsic_color.txt").write_text(_matrix_text(_intrinsic4(k_color)))
        (d / "intrinsic_depth.txt").write_text(_matrix_text(_intrinsic4(k_depth)))
        (d / "extrinsic_color.txt").write_text(_matrix_text(np.eye(4)))
        (d / "extrinsic_depth.txt").write_text(_matrix_text(np.eye(4)))

    def write_frame(self, index: int, color: np.ndarray, depth_mm: np.ndarray,
                    pose: np.ndarray | None, label: np.ndarray) -> None:
        """One frame; ``pose`` None is written as ScanNet's invalid all ``-inf`` matrix."""
        n = str(index)
        Image.fromarray(color).save(self.tmp / "color" / f"{n}.jpg", quality=JPEG_QUALITY)
        Image.fromarray(depth_mm.astype(np.uint16)).save(self.tmp / "depth" / f"{n}.png",
                                                         compress_level=1)
        Image.fromarray(label.astype(np.uint16)).save(self.tmp / "label-filt" / f"{n}.png",
                                                      compress_level=1)
        m = np.full((4, 4), -np.inf) if pose is None else pose
        (self.tmp / "pose" / f"{n}.txt").write_text(_matrix_text(m))

    def write_meta(self, k_color, k_depth, color_size, depth_size, frames: int,
                   scene_type: str) -> None:
        """ScanNet's ``<scene>.txt`` header (sizes, intrinsics, frame counts, scene type)."""
        lines = {
            "axisAlignment": " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0",
                                       "0", "0", "0", "1"]),
            "colorHeight": color_size[0], "colorWidth": color_size[1],
            "depthHeight": depth_size[0], "depthWidth": depth_size[1],
            "fx_color": f"{k_color[0, 0]:.6f}", "fx_depth": f"{k_depth[0, 0]:.6f}",
            "fy_color": f"{k_color[1, 1]:.6f}", "fy_depth": f"{k_depth[1, 1]:.6f}",
            "mx_color": f"{k_color[0, 2]:.6f}", "mx_depth": f"{k_depth[0, 2]:.6f}",
            "my_color": f"{k_color[1, 2]:.6f}", "my_depth": f"{k_depth[1, 2]:.6f}",
            "numColorFrames": frames, "numDepthFrames": frames, "numIMUmeasurements": 0,
            "sceneType": scene_type.title(),
        }
        text = "".join(f"{k} = {v}\n" for k, v in lines.items())
        (self.tmp / f"{self.name}.txt").write_text(text)

    def write_stats(self, stats: dict) -> None:
        (self.tmp / STATS_FILE).write_text(json.dumps(stats, indent=1, sort_keys=True) + "\n")

    def commit(self) -> Path:
        self.final.parent.mkdir(parents=True, exist_ok=True)
        os.replace(self.tmp, self.final)
        try:
            self.tmp.parent.rmdir()
        except OSError:
            pass  # other sequences still in progress
        return self.final
