"""Viewpoint augmentation: a trajectory seen by the camera rolled by k * 360 / rolls degrees.

Sign (steering.py): a positive roll turns the scene clockwise in the image. So the episode of
roll angle theta shows every frame rotated clockwise by theta about the centre of the field of
view (the image centre: the FOV circle maps onto itself), and every box's centre with it; a
box's counter-clockwise angle decreases by theta. The action labels are then re-derived from
the rotated boxes (labels.py), which is what the rule would command to a camera rolled by theta.

Multiples of 90 degrees are exact pixel permutations; 45-degree steps resample bilinearly.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from . import obb as obb_ops

ROLL_COUNTS = (1, 2, 4, 8)  # rolls evenly spaced over 360 degrees, each a multiple of 45


def roll_angles(rolls: int) -> list[float]:
    """The augmentation angles (degrees): k * 360 / rolls, k = 0..rolls-1."""
    if rolls not in ROLL_COUNTS:
        raise ValueError(
            f"rolls must be one of {ROLL_COUNTS} (angles at multiples of 45 degrees), got {rolls!r}"
        )
    return [k * 360.0 / rolls for k in range(rolls)]


def rotate_view(dx, dy, angle_deg: float):
    """View offsets (x right, y up) after the camera rolls by angle_deg (scene turns clockwise)."""
    t = math.radians(angle_deg)
    c, s = math.cos(t), math.sin(t)
    return dx * c + dy * s, -dx * s + dy * c


def rotate_obbs(obbs: np.ndarray, angle_deg: float) -> np.ndarray:
    """Boxes (..., 5) in schema form, as seen by the camera rolled by angle_deg."""
    obbs = np.asarray(obbs, dtype=np.float64)
    dx, dy = 2.0 * obbs[..., 0] - 1.0, 1.0 - 2.0 * obbs[..., 1]
    rx, ry = rotate_view(dx, dy, angle_deg)
    out = obbs.copy()
    out[..., 0] = 0.5 + rx / 2.0
    out[..., 1] = 0.5 - ry / 2.0
    out[..., 4] = obb_ops.wrap_angle(obbs[..., 4] - math.radians(angle_deg))
    return out


@functools.lru_cache(maxsize=16)
def _bilinear_map(size: int, angle_deg: float):
    """Source pixel indices (into a 1-pixel zero-padded image) and weights for the rotation."""
    half = size / 2.0
    rows, cols = np.mgrid[0:size, 0:size]
    x = (cols + 0.5 - half) / half
    y = -(rows + 0.5 - half) / half
    # Output pixel p' shows the source point p with p' = R_cw(theta) p, i.e. p = R_ccw(theta) p'.
    t = math.radians(angle_deg)
    sx = x * math.cos(t) - y * math.sin(t)
    sy = x * math.sin(t) + y * math.cos(t)
    src_c = sx * half + half - 0.5 + 1.0  # +1: padding
    src_r = -sy * half + half - 0.5 + 1.0
    c0 = np.clip(np.floor(src_c).astype(np.int64), 0, size)
    r0 = np.clip(np.floor(src_r).astype(np.int64), 0, size)
    wc = np.clip(src_c - c0, 0.0, 1.0).astype(np.float32)[..., None]
    wr = np.clip(src_r - r0, 0.0, 1.0).astype(np.float32)[..., None]
    return r0, c0, wr, wc


def rotate_frames(frames: np.ndarray, angle_deg: float, chunk: int = 64) -> np.ndarray:
    """Frames (T, H, W, 3) uint8 as seen by the camera rolled by angle_deg (multiple of 45)."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[1] != frames.shape[2]:
        raise ValueError(f"expected (T, N, N, C) square frames, got {frames.shape}")
    if abs(angle_deg / 45.0 - round(angle_deg / 45.0)) > 1e-9:
        raise ValueError(f"roll angle must be a multiple of 45 degrees, got {angle_deg}")
    quarter, rest = divmod(round(angle_deg / 45.0) % 8, 2)
    out = np.rot90(frames, k=-quarter, axes=(1, 2))  # negative k: clockwise
    if not rest:
        return np.ascontiguousarray(out)
    size = frames.shape[1]
    r0, c0, wr, wc = _bilinear_map(size, 45.0)
    result = np.empty_like(frames)
    for i in range(0, len(out), chunk):
        f = np.pad(out[i : i + chunk], ((0, 0), (1, 1), (1, 1), (0, 0))).astype(np.float32)
        top = f[:, r0, c0] * (1 - wc) + f[:, r0, c0 + 1] * wc
        bottom = f[:, r0 + 1, c0] * (1 - wc) + f[:, r0 + 1, c0 + 1] * wc
        result[i : i + chunk] = np.clip(np.rint(top * (1 - wr) + bottom * wr), 0, 255).astype(frames.dtype)
    return result
