"""The steering rule: image-space offset of the task-relevant region -> 3-DoF command.

One rule serves three users, so their behaviour stays comparable:
- the privileged expert feeds it offsets it computes from the true geometry;
- the EndoMotion labeller feeds it offsets of the annotated (Kalman-filtered) boxes and
  discretises the result into per-axis bins (the action labels);
- the `lumen_servo` baseline feeds it offsets it finds in the pixels.

Image convention: normalised coordinates with the origin at the centre of the circular field of
view, x to the right, y up, the FOV radius = 1. The bending plane is the image's vertical axis
(positive bending tilts the view up). A positive roll step turns the scene clockwise in the
image, i.e. it adds to the offset's clockwise angle from "up".

Action axes (each in [-1, 1], scaled by the env's per-step limits):
  0: insertion (+ advance, - retract), 1: roll, 2: bending rate.
"""

from __future__ import annotations

import math

import numpy as np

AXES = ("insertion", "roll", "bending")


def check_gains(roll_gain: float, bend_gain: float) -> None:
    """steer's gains are shares of the error one step corrects: each in (0, 1]."""
    if not (0 < roll_gain <= 1 and 0 < bend_gain <= 1):
        raise ValueError(f"roll_gain and bend_gain must be in (0, 1], got {roll_gain!r}, {bend_gain!r}")


def steer(
    dx: float,
    dy: float,
    region_radius: float,
    *,
    half_fov_deg: float,
    roll_step_deg: float,
    bend_step_deg: float,
    advance: bool = True,
    close_radius: float = 0.55,
    centred: float = 0.20,
    bend_rad: float = 0.0,
    roll_gain: float = 1.0,
    bend_gain: float = 1.0,
) -> np.ndarray:
    """Continuous command in [-1, 1]^3 that centres (dx, dy) and advances when centred.

    region_radius: apparent radius of the region (normalised); a region larger than
    `close_radius` means the tip is too close, so the rule retracts.
    advance: False once the target is reached (hold position while keeping it centred).
    bend_rad: the current bending (agent_pos[2]); a bent tip keeps deflecting the way it is bent
    unless the offset lies far on the other side, which stops roll dithering at +/-90 degrees.
    roll_gain, bend_gain: the share of the angular error one step corrects (1: all of it, up to the
    step limit). Below 1 the command grows more slowly with the offset, so its bins are wider
    regions of the image.
    """
    check_gains(roll_gain, bend_gain)
    r = math.hypot(dx, dy)
    # Roll: bring the offset onto the bending axis (either direction of it, +/-90 degrees).
    # Roll first, then deflect (a single-plane scope): roll brings the offset onto the bending
    # axis (either direction of it, +/-90 degrees); bending acts once the offset is within
    # ALIGNED_DEG of that axis. Near the centre the offset's angle is noise, so roll fades in.
    align = 1.0
    if r > 0.12:
        alpha = math.degrees(math.atan2(dx, dy))  # clockwise from up
        keep = 90.0 if abs(bend_rad) < 0.15 else 120.0  # how far to keep the current side
        if bend_rad <= -0.15:  # bent down: measure from "down"
            alpha = alpha - 180.0 if alpha > 0 else alpha + 180.0
        if alpha > keep:
            alpha -= 180.0
        elif alpha < -keep:
            alpha += 180.0
        roll = -alpha / roll_step_deg * roll_gain * min(1.0, r / 0.4)
        align = float(np.clip((60.0 - abs(alpha)) / 40.0, 0.0, 1.0))
    else:
        roll = 0.0
    # Bending: angular offset along the bending axis, one step covers bend_step_deg.
    ang_y = math.degrees(math.atan(dy * math.tan(math.radians(half_fov_deg))))
    bend = align * ang_y / bend_step_deg * bend_gain
    # Insertion: advance only when the region is near the centre, back off when too close.
    if region_radius > close_radius:
        ins = -1.0
    elif not advance:
        ins = 0.0
    else:
        ins = max(0.0, 1.0 - r / centred)
    return np.clip(np.array([ins, roll, bend], dtype=np.float32), -1.0, 1.0)


def bin_edges(n_bins: int) -> np.ndarray:
    """Interior edges of `n_bins` equal bins over [-1, 1] (n=3: -1/3, +1/3)."""
    if n_bins < 2:
        raise ValueError(f"n_bins must be >= 2, got {n_bins}")
    return np.linspace(-1.0, 1.0, n_bins + 1)[1:-1]


def bin_centres(n_bins: int) -> np.ndarray:
    """The continuous command each bin stands for (n=3: -1, 0, +1: retract/hold/advance...)."""
    if n_bins < 2:
        raise ValueError(f"n_bins must be >= 2, got {n_bins}")
    return np.linspace(-1.0, 1.0, n_bins)


def to_bins(command: np.ndarray, n_bins: int = 3) -> np.ndarray:
    """Discretise a command in [-1, 1] per axis into bin indices 0..n_bins-1."""
    command = np.asarray(command)
    return np.digitize(command, bin_edges(n_bins)).astype(np.int64)


def from_bins(bins: np.ndarray, n_bins: int = 3) -> np.ndarray:
    """Bin indices back to the continuous command the env executes."""
    bins = np.asarray(bins)
    if bins.size and (bins.min() < 0 or bins.max() >= n_bins):
        raise ValueError(f"bin index out of range 0..{n_bins - 1}: {bins}")
    return bin_centres(n_bins)[bins].astype(np.float32)
