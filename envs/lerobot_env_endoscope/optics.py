"""Endoscope optics applied to the rendered frame: circular field of view and lens smear."""

from __future__ import annotations

import numpy as np

HALF_FOV_DEG = 55.0  # endoscope optics: 110 degree field of view (the tip camera's vertical fovy)
# Side of the square tip-camera image the env renders, in pixels (inclusive range).
IMAGE_SIZE_RANGE = (32, 1024)


def fov_mask(size: int) -> np.ndarray:
    """Circular field of view with a slight vignette (HxWx1 float32, 0 outside the circle)."""
    c = (size - 1) / 2.0
    yy, xx = np.mgrid[0:size, 0:size]
    r = np.hypot(xx - c, yy - c) / (size / 2.0)
    edge = np.clip((1.0 - r) / 0.03, 0.0, 1.0)  # ~1.5% soft rim
    vignette = 1.0 - 0.25 * r**2
    return (edge * vignette).astype(np.float32)[..., None]


_MASK_CACHE: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def apply_mask(frame: np.ndarray, mask_u16: np.ndarray) -> np.ndarray:
    """uint8 frame times the FOV mask in fixed point (mask scaled to 0..256); a new array.

    The mask broadcast to the frame's channels and the uint16 work buffer are kept per mask
    (broadcasting an HxWx1 mask on every frame costs 3-4x the arithmetic)."""
    got = _MASK_CACHE.get(id(mask_u16))
    if got is None or got[0] is not mask_u16 or got[1].shape != frame.shape:
        if len(_MASK_CACHE) > 32:
            _MASK_CACHE.clear()
        full = np.ascontiguousarray(np.broadcast_to(mask_u16, frame.shape), dtype=np.uint16)
        got = _MASK_CACHE[id(mask_u16)] = (mask_u16, full, np.empty(frame.shape, np.uint16))
    _, full, work = got
    np.multiply(frame, full, out=work)
    np.right_shift(work, 8, out=work)
    return work.astype(np.uint8)


def _box_blur(img: np.ndarray, r: int) -> np.ndarray:
    """Separable box blur of radius r (edges clamped), via cumulative sums: O(pixels)."""
    out = img
    for axis in (0, 1):
        pad = [(0, 0)] * img.ndim
        pad[axis] = (r + 1, r)
        c = np.cumsum(np.pad(out, pad, mode="edge"), axis=axis)
        n = out.shape[axis]
        out = (
            np.take(c, np.arange(2 * r + 1, 2 * r + 1 + n), axis=axis)
            - np.take(c, np.arange(0, n), axis=axis)
        ) / (2 * r + 1)
    return out


def smear(frame: np.ndarray, strength: float) -> np.ndarray:
    """Lens smear: a blurred, hazy copy blended in with `strength` in [0, 1] (float32 out)."""
    f = frame.astype(np.float32)
    r = max(2, frame.shape[0] // 24)
    blurred = _box_blur(_box_blur(f, r), r)  # twice: close to a Gaussian
    haze = 0.85 * blurred + 0.15 * 200.0
    return (1.0 - strength) * f + strength * haze
