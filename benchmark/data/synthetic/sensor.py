"""Sensor effects: what an RGB-D camera makes of the rendered light and geometry.

Colour (:class:`ColorCamera`, stateful over a sequence): motion blur along the per-pixel image
motion during the exposure, vignetting, auto exposure that lags behind
the scene brightness and drifts, partial auto white balance with drift, shot and read noise,
a film-like tone curve and sRGB encoding. Depth (:func:`depth_measurement`): Kinect-like
noise growing quadratically with distance, disparity quantisation, and missing readings on
glass and screens, on dark surfaces, at grazing angles, in the projector's shadow beside
foreground edges, and beyond the working range.

``noise`` scales every random effect; ``noise = 0`` gives a clean camera: no blur, drift or
noise, and depth equal to the true z-depth wherever it is within range. The ``sensor`` shift
factor (:mod:`.shift`) makes the adaptation scenes' colour camera worse by up to
:data:`SENSOR_SHIFT`: longer exposures (blur), more noise, slower and drifting auto exposure,
drifting white balance that corrects less of the light's colour.
"""

from __future__ import annotations

import numpy as np

from scenecl.benchmark.data.synthetic.camera import interpolate_pose
from scenecl.benchmark.data.synthetic.textures import linear_to_srgb

DEPTH_MIN = 0.3  # metres; closer surfaces read as missing
KINECT_FOCAL_BASELINE = 580.0 * 0.075  # px·m of a 640-wide structured-light sensor
_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)
# at sensor = 1: factors on blur, noise, exposure and white-balance drift; the exposure lag and
# the share of the colour cast that white balance corrects (pre-training: 0.5, 0.7)
SENSOR_SHIFT = {"blur": 3.0, "noise": 2.0, "exposure_drift": 3.0, "wb_drift": 3.0,
                "exposure_step": 0.25, "wb_correction": 0.45}


def image_motion(points: np.ndarray, pose: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Pixel coordinates (2, N) of world points (3, N) in a camera at ``pose``."""
    w2c = np.linalg.inv(pose).astype(np.float32)
    cam = w2c[:3, :3] @ points + w2c[:3, 3:4]
    z = np.maximum(cam[2], np.float32(1e-3))
    k = k.astype(np.float32)
    return np.stack([k[0, 0] * cam[0] / z + k[0, 2], k[1, 1] * cam[1] / z + k[1, 2]])


def resize_bilinear(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """Bilinear resize of an (h0, w0, ...) array to (h, w, ...), pixel centres aligned."""
    h0, w0 = img.shape[:2]

    def axis(n_out, n_in):
        x = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0, n_in - 1)
        i = np.minimum(x.astype(int), max(n_in - 2, 0))
        return i, np.minimum(i + 1, n_in - 1), (x - i).astype(np.float32)

    y0, y1, fy = axis(h, h0)
    x0, x1, fx = axis(w, w0)
    fx = fx.reshape((1, -1) + (1,) * (img.ndim - 2))
    fy = fy.reshape((-1, 1) + (1,) * (img.ndim - 2))
    a = img[:, x0] * (1 - fx) + img[:, x1] * fx
    return a[y0] * (1 - fy) + a[y1] * fy


def _tone_table(size: int = 4096, top: float = 16.0) -> np.ndarray:
    """sRGB output of the tone curve, indexed by sqrt(linear exposure) over [0, sqrt(top)]."""
    x = (np.linspace(0.0, np.sqrt(top), size)) ** 2
    return linear_to_srgb(1.15 * x / (1 + 0.15 * x)).astype(np.float32)


class ColorCamera:
    """Per-sequence colour sensor: exposure and white balance evolve from frame to frame.

    Exposure, white balance and the tone curve are pointwise and act on the rendered samples
    before they are composed to full resolution; blur and noise act on the full image.
    """

    TONE = _tone_table()
    TONE_SCALE = (len(TONE) - 1) / np.sqrt(16.0)

    def __init__(self, rng: np.random.Generator, noise: float, size: tuple[int, int],
                 shift: float = 0.0):
        self.rng = rng
        self.noise = noise
        k = SENSOR_SHIFT

        def towards(name: str, base: float) -> float:
            return base + shift * (k[name] - base)

        self.blur_gain = towards("blur", 1.0)
        self.noise_gain = towards("noise", 1.0)
        self.exposure_drift_gain = towards("exposure_drift", 1.0)
        self.wb_drift_gain = towards("wb_drift", 1.0)
        self.exposure_step = towards("exposure_step", 0.5)
        self.wb_correction = towards("wb_correction", 0.7)
        self.log_exposure: float | None = None
        self.exposure_drift = 0.0
        self.wb_drift = np.zeros(3)
        h, w = size
        self.size = size
        yy, xx = np.meshgrid(np.linspace(-1, 1, h), np.linspace(-1, 1, w), indexing="ij")
        r2 = (xx**2 + yy**2 * (h / w) ** 2) / (1 + (h / w) ** 2)
        # applied to sRGB values: the linear falloff raised to 1/2.2
        self.vignette = ((1 - 0.35 * min(noise, 1.5) * r2) ** (1 / 2.2)).astype(np.float32)
        # a pool of sensor noise, cropped at a random offset each frame (drawing a fresh
        # full-resolution Gaussian image per frame costs more than the rest of the camera)
        self.pad = 32
        self.noise_pool = rng.standard_normal((h + self.pad, w + self.pad, 3), dtype=np.float32)

    def blur_amount(self) -> float:
        """Fraction of the inter-frame motion covered by the exposure (handheld: heavy tail)."""
        if self.noise <= 0:
            return 0.0
        return float(min(0.5, self.noise * self.blur_gain * 0.05 * self.rng.lognormal(0.0, 0.8)))

    def capture(self, view, flow: np.ndarray | None) -> np.ndarray:
        """Rendered view (+ image motion (H, W, 2) or None) → (H, W, 3) uint8 sRGB."""
        lin = view.samples
        hw = view.depth.size
        mean_rgb = lin[:, :hw:5].mean(1).astype(np.float64) + 1e-6
        # auto exposure: aim at a mean luminance of 0.18 with lag and a slow random drift
        target = np.log(0.18 / float(_LUMA @ mean_rgb))
        if self.log_exposure is None:
            self.log_exposure = target
        self.log_exposure += self.exposure_step * (target - self.log_exposure)
        self.exposure_drift = 0.85 * self.exposure_drift + self.rng.normal(
            0, 0.06 * self.noise * self.exposure_drift_gain)
        gain = np.exp(self.log_exposure + self.exposure_drift)
        # white balance: correct part (70 %) of the grey-world colour cast, plus drift
        self.wb_drift = 0.9 * self.wb_drift + self.rng.normal(
            0, 0.015 * self.noise * self.wb_drift_gain, 3)
        wb = (mean_rgb[1] / mean_rgb) ** self.wb_correction * np.exp(self.wb_drift)
        x = lin.T * (gain * wb).astype(np.float32)
        idx = (np.sqrt(np.clip(x, 0, 16.0)) * np.float32(self.TONE_SCALE)).astype(np.int32)
        img = view.compose(self.TONE[idx])
        if flow is not None:
            img = motion_blur(img, flow)
        if self.noise > 0:
            img = self._optics_and_noise(img)
        return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)

    def _optics_and_noise(self, img: np.ndarray) -> np.ndarray:
        """Vignetting, then shot + read noise in the sRGB domain (sigma grows with √signal)."""
        img = img * self.vignette[:, :, None]
        h, w = self.size
        dy, dx = self.rng.integers(0, self.pad, 2)
        n = self.noise_pool[dy: dy + h, dx: dx + w]
        if self.rng.random() < 0.5:
            n = n[::-1]
        sigma = np.float32(self.noise * self.noise_gain) * (
            np.float32(0.006) + np.float32(0.012) * np.sqrt(img))
        return img + sigma * n


def blur_flow(depth_points, pose, neighbour_pose, amount, k_color, grid) -> np.ndarray | None:
    """Image motion (H, W, 2) of the colour pixels during the exposure; None if small.

    The camera moves ``amount`` of the way towards the neighbouring frame's pose while the
    shutter is open. Motion is smooth, so it is computed on every 8th depth pixel and
    interpolated.
    """
    if amount <= 0:
        return None
    h, w = grid.depth_size
    step = 8
    pts = depth_points.reshape(3, h, w)[:, ::step, ::step]
    hc, wc = pts.shape[1:]
    pts = pts.reshape(3, -1)
    moved = interpolate_pose(pose, neighbour_pose, amount)
    flow = image_motion(pts, moved, k_color) - image_motion(pts, pose, k_color)
    if np.abs(flow).max() < 1.5:  # below that, blur hides in the JPEG
        return None
    return resize_bilinear(flow.T.reshape(hc, wc, 2), *grid.color_size)


def motion_blur(img: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Mean of ``img`` (H, W, c) sampled along ±flow/2 at each pixel (nearest samples)."""
    h, w, c = img.shape
    steps = int(np.clip(np.ceil(np.abs(flow).max() / 1.5) + 1, 3, 6))
    yy, xx = np.divmod(np.arange(h * w, dtype=np.int32), np.int32(w))
    fx, fy = flow[..., 0].ravel(), flow[..., 1].ravel()
    flat = img.reshape(-1, c)
    out = np.zeros_like(flat)
    for t in np.linspace(-0.5, 0.5, steps, dtype=np.float32):
        if t == 0:
            out += flat
            continue
        u = np.clip(xx + np.rint(t * fx).astype(np.int32), 0, w - 1)
        v = np.clip(yy + np.rint(t * fy).astype(np.int32), 0, h - 1)
        out += np.take(flat, v * np.int32(w) + u, axis=0)
    return (out / np.float32(steps)).reshape(h, w, c)


def depth_measurement(view, rng: np.random.Generator, noise: float, max_range: float,
                      width_ref: float) -> np.ndarray:
    """Measured depth (h, w) uint16 millimetres (0 = missing) from a rendered view.

    ``width_ref`` is the depth image width; effects measured in pixels (edge shadows,
    disparity quantisation) are scaled from a 640-pixel-wide sensor.
    """
    z = view.depth.astype(np.float64)
    valid = (z >= DEPTH_MIN) & (z <= max_range)
    if noise > 0:
        h, w = z.shape
        sigma = noise * (0.0012 + 0.0019 * (z - 0.4) ** 2)
        z = z + sigma * rng.standard_normal(z.shape)
        fb = KINECT_FOCAL_BASELINE * width_ref / 640.0  # disparity (px) = fb / z
        step = noise / 8.0 * width_ref / 640.0  # sub-pixel disparity resolution
        disparity = np.round(fb / np.maximum(z, 1e-3) / step) * step
        z = fb / np.maximum(disparity, 1e-6)
        # probability of a missing reading
        dark = np.clip((0.03 - view.depth_albedo) / 0.03, 0, 1)
        grazing = np.clip((0.25 - view.depth_cos) / 0.25, 0, 1)
        p = view.depth_dropout + 0.5 * dark + 0.8 * grazing
        # projector shadow: background pixels right of a foreground edge see no pattern
        band = max(1, int(round(2 * noise * width_ref / 640.0 * 2)))
        jump = np.zeros_like(valid)
        jump[:, 1:] = (view.depth[:, 1:] - view.depth[:, :-1]) > 0.08 * view.depth[:, 1:]
        shadow = jump.copy()
        for k in range(1, band):
            shadow[:, k:] |= jump[:, :-k]
        p = p + 0.9 * shadow
        # holes come in blobs: threshold a smooth random field mixed with white noise
        blobs = resize_bilinear(rng.random((max(2, h // 8), max(2, w // 8))), h, w)
        u = 0.6 * blobs + 0.4 * rng.random((h, w))
        valid &= u >= np.clip(noise * p, 0, 1)
    mm = np.where(valid, np.round(z * 1000.0), 0)
    return np.clip(mm, 0, 65535).astype(np.uint16)
