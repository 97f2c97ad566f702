"""Camera intrinsics and smooth handheld-like trajectories through a room's free space.

Conventions (as ScanNet and DESIGN.md): camera frame x right, y down, z forward; poses are 4×4
camera-to-world; pixel (u, v) is centred at image coordinates (u, v), so a point projects to
``u = fx·x/z + cx``.

A trajectory is a centripetal Catmull-Rom spline through random waypoints that keep clear of
furniture and walls, walked at a few centimetres per frame, at 1.2–1.7 m height. The view
direction turns towards the room's interior with slow yaw sweeps (a few degrees per frame at
most), looks slightly down, and carries small handheld jitter.

The ``viewpoint`` shift factor (:mod:`.shift`) lets the path pass closer to furniture, widens
the yaw sweeps and the range of heights and pitches. With ``revisit`` r, the last r of the
frames walk back along the path (a little faster, looking about the same way), as real scans
return through the room: the held-out end of a sequence sees surfaces that its start mapped.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import distance_transform_edt, gaussian_filter1d
from scipy.spatial.transform import Rotation

from scenecl.benchmark.data.synthetic.rooms import Room

FOCAL_PER_WIDTH = 0.9  # fx / width: ScanNet's depth camera has 577.6 px at 640 px (58° fov)
GRID = 0.05  # free-space map resolution, metres
HEIGHT = (1.2, 1.7)
MAX_TURN_PER_FRAME = np.deg2rad(3.0)
# at viewpoint = 1: heights, pitch range (degrees), path clearance (m), yaw sweep (rad)
VIEWPOINT_SHIFT = {"height": (0.6, 1.95), "pitch": (-40.0, 10.0), "clearance": 0.2,
                   "sweep": 1.5}
RETURN_SPEED = 1.5  # walking back covers 1.5 frames of the outward path per frame
# a start that no step has left after this many rounds of 40 tries is a pocket of free space:
# the walk starts elsewhere (the rooms made so far needed at most 17 rounds to leave a start)
POCKET_ROUNDS = 50
MAX_STARTS = 20


def intrinsics(depth_size: tuple[int, int], color_scale: int) -> tuple[np.ndarray, np.ndarray]:
    """3×3 (depth, colour) intrinsics. Colour is the depth camera at ``color_scale`` × the
    resolution (same field of view), with a principal point off centre as in real sensors."""
    h, w = depth_size
    f = FOCAL_PER_WIDTH * w
    cx, cy = (w - 1) / 2 + 0.012 * w, (h - 1) / 2 - 0.009 * h
    k_depth = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    s = color_scale
    # colour pixel U covers depth coordinates [U/s - 1/2, (U+1)/s - 1/2): centre (U - (s-1)/2)/s
    k_color = np.array([[s * f, 0.0, s * cx + (s - 1) / 2], [0.0, s * f, s * cy + (s - 1) / 2],
                        [0.0, 0.0, 1.0]])
    return k_depth, k_color


def look_rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world rotation of a camera looking along (yaw, pitch) in a z-up world."""
    forward = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return np.stack([right, down, forward], 1)


def clearance_map(room: Room) -> np.ndarray:
    """Distance (m) from each ``GRID`` cell centre to the nearest wall or furniture footprint."""
    W, D, _ = room.size
    nx, ny = int(np.ceil(W / GRID)), int(np.ceil(D / GRID))
    free = np.ones((nx + 2, ny + 2), bool)
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False  # walls
    xs = (np.arange(nx) + 0.5) * GRID
    ys = (np.arange(ny) + 0.5) * GRID
    for x0, y0, x1, y1 in room.obstacles:
        ix = (xs >= x0) & (xs <= x1)
        iy = (ys >= y0) & (ys <= y1)
        free[1:-1, 1:-1][np.ix_(ix, iy)] = False
    return (distance_transform_edt(free) * GRID)[1:-1, 1:-1]


def _clearance_at(dist: np.ndarray, pts: np.ndarray) -> np.ndarray:
    ij = np.clip((pts[:, :2] / GRID).astype(int), 0, np.array(dist.shape) - 1)
    return dist[ij[:, 0], ij[:, 1]]


def _waypoints(dist: np.ndarray, rng, length: float, clearance: float) -> np.ndarray:
    """A random walk of waypoints 0.7–1.3 m apart whose segments stay ``clearance`` clear."""
    cells = np.argwhere(dist >= clearance)
    if len(cells) == 0:
        raise RuntimeError("room has no free space for the camera")

    def draw_start() -> np.ndarray:
        return (cells[rng.integers(len(cells))] + 0.5) * GRID

    pts, heading, total = [draw_start()], rng.uniform(-np.pi, np.pi), 0.0
    boxed, starts = 0, 1
    while total < length:
        for attempt in range(40):
            spread = 0.6 + attempt * 0.08
            h = heading + rng.normal(0, spread)
            step = rng.uniform(0.7, 1.3)
            nxt = pts[-1] + step * np.array([np.cos(h), np.sin(h)])
            seg = pts[-1] + np.linspace(0, 1, 20)[:, None] * (nxt - pts[-1])
            if _clearance_at(dist, seg).min() >= clearance:
                pts.append(nxt)
                heading, total = h, total + step
                break
        else:  # boxed in: turn around
            heading += np.pi
            if len(pts) > 1:
                pts.append(pts[-2])
                total += np.linalg.norm(pts[-1] - pts[-2])
            elif (boxed := boxed + 1) == POCKET_ROUNDS:
                if starts == MAX_STARTS:
                    raise RuntimeError(f"no camera path leaves {MAX_STARTS} starts in the room")
                pts, boxed, starts = [draw_start()], 0, starts + 1
    return np.array(pts)


def catmull_rom(points: np.ndarray, samples_per_segment: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Centripetal Catmull-Rom curve through ``points`` (N, d); returns (curve, knot index)."""
    p = np.concatenate([2 * points[:1] - points[1:2], points, 2 * points[-1:] - points[-2:-1]])
    out, idx = [], []
    t = np.linspace(0, 1, samples_per_segment, endpoint=False)[:, None]
    for i in range(1, len(p) - 2):
        p0, p1, p2, p3 = p[i - 1], p[i], p[i + 1], p[i + 2]
        t0 = 0.0
        t1 = t0 + max(float(np.linalg.norm(p1 - p0)), 1e-6) ** 0.5
        t2 = t1 + max(float(np.linalg.norm(p2 - p1)), 1e-6) ** 0.5
        t3 = t2 + max(float(np.linalg.norm(p3 - p2)), 1e-6) ** 0.5
        tt = t1 + (t2 - t1) * t
        a1 = (t1 - tt) / (t1 - t0) * p0 + (tt - t0) / (t1 - t0) * p1
        a2 = (t2 - tt) / (t2 - t1) * p1 + (tt - t1) / (t2 - t1) * p2
        a3 = (t3 - tt) / (t3 - t2) * p2 + (tt - t2) / (t3 - t2) * p3
        b1 = (t2 - tt) / (t2 - t0) * a1 + (tt - t0) / (t2 - t0) * a2
        b2 = (t3 - tt) / (t3 - t1) * a2 + (tt - t1) / (t3 - t1) * a3
        out.append((t2 - tt) / (t2 - t1) * b1 + (tt - t1) / (t2 - t1) * b2)
        idx.append(np.full(samples_per_segment, i - 1) + t[:, 0])
    out.append(points[-1:])
    idx.append(np.array([len(points) - 1.0]))
    return np.concatenate(out), np.concatenate(idx)


def _towards(base, shifted, strength: float):
    return np.asarray(base, float) + strength * (np.asarray(shifted, float) - base)


def trajectory(room: Room, n_frames: int, rng: np.random.Generator, viewpoint: float = 0.0,
               revisit: float = 0.0) -> np.ndarray:
    """``n_frames`` camera-to-world poses (n, 4, 4) of one handheld sequence through ``room``."""
    n_back = int(round(revisit * n_frames)) if n_frames >= 4 else 0
    n_out = n_frames - n_back  # frames of the outward walk
    v = VIEWPOINT_SHIFT
    heights_range = _towards(HEIGHT, v["height"], viewpoint)
    pitch_range = _towards((-20.0, 0.0), v["pitch"], viewpoint)
    sweep = float(_towards(0.9, v["sweep"], viewpoint))
    dist = clearance_map(room)
    step = rng.uniform(0.03, 0.05)  # metres per frame
    need = step * (n_out - 1) + 0.5
    W, D, _ = room.size
    centre = np.array([W / 2, D / 2])
    for attempt in range(12):
        clearance = max(0.2, float(_towards(0.45, v["clearance"], viewpoint)) - 0.03 * attempt)
        way = _waypoints(dist, rng, need, clearance)
        n_way = len(way)
        heights = rng.uniform(heights_range[0], heights_range[1], n_way)
        # per waypoint: look towards the room's interior, swept up to ±50° around it
        target = centre + rng.uniform(-0.3, 0.3, (n_way, 2)) * [W, D]
        to_target = target - way
        yaw = np.arctan2(to_target[:, 1], to_target[:, 0]) + rng.uniform(-sweep, sweep, n_way)
        yaw = np.unwrap(yaw)
        pitch = np.deg2rad(rng.uniform(pitch_range[0], pitch_range[1], n_way))
        curve, knot = catmull_rom(np.column_stack([way, heights]))
        seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        # limit turning: yaw may change at most MAX_TURN_PER_FRAME per `step` of path
        knot_arc = np.interp(np.arange(n_way), knot, arc)
        for i in range(1, n_way):
            limit = MAX_TURN_PER_FRAME * max(knot_arc[i] - knot_arc[i - 1], step) / step
            yaw[i] = yaw[i - 1] + np.clip(yaw[i] - yaw[i - 1], -limit, limit)
        speed = 1 + 0.3 * np.sin(np.linspace(0, rng.uniform(1, 3) * np.pi, n_out - 1)
                                 + rng.uniform(0, 2 * np.pi))
        s = np.concatenate([[0.0], np.cumsum(speed * step)])
        s = np.minimum(s, arc[-1])
        pos = np.column_stack([np.interp(s, arc, curve[:, k]) for k in range(3)])
        if _clearance_at(dist, pos).min() >= 0.15:
            break
    # orientation along the path (smooth in arc length) plus handheld jitter
    k = np.interp(s, arc, knot)
    yaw_f = np.interp(k, np.arange(n_way), yaw)
    pitch_f = np.interp(k, np.arange(n_way), pitch)
    sigma = max(2.0, 0.25 / step)  # smooth the piecewise-linear angles over ~25 cm of path
    yaw_f = gaussian_filter1d(yaw_f, sigma, mode="nearest")
    pitch_f = gaussian_filter1d(pitch_f, sigma, mode="nearest")
    if n_back:
        pos, yaw_f, pitch_f = _walk_back(pos, yaw_f, pitch_f, n_back, sigma, rng)
    roll_f = gaussian_filter1d(rng.normal(0, np.deg2rad(4.0), n_frames), sigma, mode="nearest")
    jitter = gaussian_filter1d(rng.normal(0, 0.004, (n_frames, 3)), 1.5, axis=0)
    ang_jitter = gaussian_filter1d(rng.normal(0, np.deg2rad(0.4), (n_frames, 3)), 1.5, axis=0)
    poses = np.tile(np.eye(4), (n_frames, 1, 1))
    for i in range(n_frames):
        poses[i, :3, :3] = look_rotation(yaw_f[i] + ang_jitter[i, 0], pitch_f[i] + ang_jitter[i, 1],
                                         roll_f[i] + ang_jitter[i, 2])
        poses[i, :3, 3] = pos[i] + jitter[i]
    return poses


def _walk_back(pos, yaw, pitch, n_back: int, sigma: float, rng):
    """Append ``n_back`` frames that return along the outward path at :data:`RETURN_SPEED`,
    with their own slow look-around (10° yaw, 4° pitch RMS) and a smooth turn at the end."""
    n_out = len(pos)
    t_out = np.arange(n_out, dtype=float)
    t = np.maximum(n_out - 1 - RETURN_SPEED * np.arange(1, n_back + 1), 0.0)
    back_pos = np.column_stack([np.interp(t, t_out, pos[:, k]) for k in range(3)])
    look = gaussian_filter1d(rng.normal(0, 1, (n_back, 2)), sigma, axis=0, mode="nearest")
    # to an RMS of 10° / 4° (RMS, not std: over a short return the smoothed draw is mostly an
    # offset)
    look *= np.deg2rad([10.0, 4.0]) / np.maximum(np.sqrt((look**2).mean(0)), 1e-6)
    back_yaw = np.interp(t, t_out, yaw) + look[:, 0]
    back_pitch = np.interp(t, t_out, pitch) + look[:, 1]
    # the turn from the last outward view to the first return view is spread over a few frames
    ramp = np.clip(np.arange(n_back) / 4.0, 0, 1)
    back_yaw = yaw[-1] + ramp * (back_yaw - yaw[-1])
    return (np.concatenate([pos, back_pos]), np.concatenate([yaw, back_yaw]),
            np.concatenate([pitch, back_pitch]))


def interpolate_pose(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    """Pose ``t`` of the way from ``a`` to ``b`` (linear position, geodesic rotation)."""
    rel = Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).as_rotvec()
    out = np.eye(4)
    out[:3, :3] = a[:3, :3] @ Rotation.from_rotvec(t * rel).as_matrix()
    out[:3, 3] = (1 - t) * a[:3, 3] + t * b[:3, 3]
    return out
