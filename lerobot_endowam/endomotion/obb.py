"""Oriented bounding boxes in the schema's convention, and their link to the steering rule's view.

An OBB is a float array (cx, cy, w, h, angle) (schema.py): cx, cy, w, h as fractions of the
(square) image side, origin at the top-left pixel corner, y down; angle counter-clockwise in the
image, in [-pi/2, pi/2). A box and the same box turned by pi are identical, and (w, h, a) equals
(h, w, a + pi/2): `wrap_angle` and `align` pick one representative.

The steering rule (lerobot_env_endoscope.steering) works in the view's normalised coordinates:
origin at the centre of the circular field of view, x right, y up, FOV radius 1. The FOV circle
spans the image, so one image side is 2 view units.
"""

from __future__ import annotations

import math

import numpy as np

from lerobot_env_endoscope.optics import HALF_FOV_DEG

HALF_PI = math.pi / 2


def wrap_angle(a):
    """Box angle (radians) to [-pi/2, pi/2): a box is symmetric under a turn by pi."""
    return (np.asarray(a) + HALF_PI) % math.pi - HALF_PI


def from_pixels(rows: np.ndarray, cols: np.ndarray, size: int) -> np.ndarray:
    """OBB of a set of pixels (their second moments), as an ellipse of the same moments.

    An ellipse with semi-axis s has variance s^2 / 4 along that axis, so a side is 4 sigma; the
    1/12 is one pixel's own extent so a one-pixel-wide region still has a non-zero side.
    """
    if len(rows) == 0:
        raise ValueError("no pixels")
    x = cols + 0.5
    y = rows + 0.5
    cx, cy = float(x.mean()), float(y.mean())
    cov = np.cov(np.stack([x, y])) if len(rows) > 1 else np.zeros((2, 2))
    evals, evecs = np.linalg.eigh(cov)
    major = evecs[:, 1]
    angle = math.atan2(-major[1], major[0])  # image y points down; the angle turns counter-clockwise
    w = 4.0 * math.sqrt(max(evals[1], 0.0) + 1.0 / 12.0)
    h = 4.0 * math.sqrt(max(evals[0], 0.0) + 1.0 / 12.0)
    return np.array([cx / size, cy / size, w / size, h / size, float(wrap_angle(angle))], dtype=np.float64)


def view_offset(obb: np.ndarray) -> tuple[float, float]:
    """Centre of the box in the steering rule's view coordinates (x right, y up, FOV radius 1)."""
    return 2.0 * float(obb[0]) - 1.0, 1.0 - 2.0 * float(obb[1])


def view_radius(obb: np.ndarray) -> float:
    """Apparent radius of the region in view units: half its longer side (one image side = 2)."""
    return float(max(obb[2], obb[3]))


def apparent_distance_mm(obb: np.ndarray, size_mm: float) -> float:
    """How far (mm, to its surface) a target of radius `size_mm` is whose box looks this big.

    What the frame shows of a target's distance: its apparent size. A sphere of radius s at depth
    z spans s / (z tan(half FOV)) view units, so z = s / (radius tan(half FOV)), minus s to its
    surface. A box of no size is infinitely far.
    """
    radius = view_radius(obb)
    if radius <= 0:
        return math.inf
    return size_mm / (radius * math.tan(math.radians(HALF_FOV_DEG))) - size_mm


def align(obb: np.ndarray, reference_angle: float) -> np.ndarray:
    """The same box written with the angle closest to `reference_angle` (sides swapped per pi/2)."""
    best, best_d = None, math.inf
    for k in range(-2, 3):
        a = float(obb[4]) + k * HALF_PI
        d = abs(float(wrap_angle(a - reference_angle)))
        if d < best_d - 1e-12:
            w, h = (obb[3], obb[2]) if k % 2 else (obb[2], obb[3])
            best, best_d = (
                np.array([obb[0], obb[1], w, h, reference_angle + float(wrap_angle(a - reference_angle))]),
                d,
            )
    return best


def canonical(obb: np.ndarray) -> np.ndarray:
    """The box with its angle wrapped to [-pi/2, pi/2) (the stored form)."""
    out = np.array(obb, dtype=np.float64, copy=True)
    out[..., 4] = wrap_angle(out[..., 4])
    return out
