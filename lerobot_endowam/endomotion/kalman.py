"""Kalman tracking of one oriented box: temporally consistent OBBs from noisy, gappy detections.

State (7): cx, cy, vx, vy (constant-velocity centre, image fractions per frame), log w, log h
(random walk: a size error is relative), angle (random walk). A measurement is a detector box
(cx, cy, log w, log h, angle), first rewritten with the angle closest to the prediction
(obb.align) so a near-round box whose axes swap does not look like a 90-degree turn. The centre's
measurement noise grows with the box (a big lumen box is vaguer than a small target's).

Per frame the filter predicts, then takes the detection (`detected`), rejects it as an outlier
when its centre is implausibly far from the prediction (Mahalanobis gate), or coasts on the
prediction. After `max_coast` frames without a detection the track is dropped; a new detection
then starts a new track, as do `reinit_after` consecutive rejected detections (the track itself
was wrong, e.g. started on an outlier).

Two uses, one model:
- `OBBTracker.step`: the causal filter, for a controller on live frames (closed_loop.py);
- `track(..., smooth=True)`: the filter followed by a Rauch-Tung-Striebel backward pass over each
  track, for annotating recorded trajectories (every frame's box uses the whole track, so it has
  the filter's noise reduction without its lag).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import obb as obb_ops


@dataclass(frozen=True)
class TrackerConfig:
    centre_accel: float = 0.03  # process noise of the centre velocity (fraction / frame^2)
    log_size_step: float = 0.05  # per-frame random walk of log side lengths
    angle_step: float = math.radians(4.0)  # per-frame random walk of the angle
    centre_noise: float = 0.05  # measurement noise of the centre, fraction of the box's mean side
    centre_noise_floor: float = 0.004  # plus this (image fraction): small boxes are still a few pixels
    log_size_noise: float = 0.10
    angle_noise: float = math.radians(8.0)
    gate: float = 16.0  # squared Mahalanobis distance of the centre (chi2, 2 dof: p ~ 3e-4)
    max_coast: int = 5  # frames a track survives without a detection
    reinit_after: int = 3  # consecutive gated-out detections that restart the track


@dataclass
class TrackStep:
    """What the tracker reports for one frame (plus what the smoother needs)."""

    obb: np.ndarray | None  # (5,) box, None when there is no track
    detected: bool  # a detection was taken in this frame
    tracked: bool  # a track exists (detected now or coasting)
    track_id: int = -1
    x: np.ndarray | None = None  # filtered state and covariance
    P: np.ndarray | None = None
    x_pred: np.ndarray | None = None  # predicted state and covariance (before this frame's update)
    P_pred: np.ndarray | None = None
    hits: int = 0  # detections taken by this track so far (a track with few is still tentative)


_H = np.zeros((5, 7))
_H[0, 0] = _H[1, 1] = _H[2, 4] = _H[3, 5] = _H[4, 6] = 1.0


def _box(x: np.ndarray) -> np.ndarray:
    return obb_ops.canonical(np.array([x[0], x[1], math.exp(x[4]), math.exp(x[5]), x[6]]))


class OBBTracker:
    def __init__(self, config: TrackerConfig = TrackerConfig()):
        self.cfg = c = config
        self.F = np.eye(7)
        self.F[0, 2] = self.F[1, 3] = 1.0
        q = np.zeros(7)
        q[0:2] = (0.5 * c.centre_accel) ** 2
        q[2:4] = c.centre_accel**2
        q[4:6] = c.log_size_step**2
        q[6] = c.angle_step**2
        self._Q = np.diag(q)
        self._R_shape = np.diag([0.0, 0.0, c.log_size_noise**2, c.log_size_noise**2, c.angle_noise**2])
        self._next_id = 0
        self.reset()

    def reset(self) -> None:
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self._coast = 0
        self._rejected = 0
        self._hits = 0
        self._id = -1

    @property
    def alive(self) -> bool:
        return self.x is not None

    def _R(self, z: np.ndarray) -> np.ndarray:
        sigma = self.cfg.centre_noise * math.exp(0.5 * (z[2] + z[3])) + self.cfg.centre_noise_floor
        R = self._R_shape.copy()
        R[0, 0] = R[1, 1] = sigma**2
        return R

    def _start(self, z: np.ndarray) -> TrackStep:
        R = np.diag(self._R(z))
        self.x = np.array([z[0], z[1], 0.0, 0.0, z[2], z[3], z[4]])
        self.P = np.diag(np.concatenate([R[:2], [0.02**2] * 2, R[2:]]))
        self._coast = self._rejected = 0
        self._hits = 1
        self._id, self._next_id = self._next_id, self._next_id + 1
        return self._report(True, self.x, self.P)

    def _report(self, detected: bool, x_pred, P_pred) -> TrackStep:
        return TrackStep(
            _box(self.x), detected, True, self._id, self.x.copy(), self.P.copy(), x_pred, P_pred, self._hits
        )

    def step(self, detection: np.ndarray | None) -> TrackStep:
        """Advance one frame with the detector's box (or None for a missed detection)."""
        if self.x is None:
            return (
                TrackStep(None, False, False)
                if detection is None
                else self._start(self._measure(detection, None))
            )
        x_pred = self.F @ self.x
        P_pred = self.F @ self.P @ self.F.T + self._Q
        self.x, self.P = x_pred, P_pred
        if detection is None:
            return self._coast_step(x_pred, P_pred)
        z = self._measure(detection, x_pred[6])
        innov = z - _H @ x_pred
        S = _H @ P_pred @ _H.T + self._R(z)
        c = innov[:2]
        if float(c @ np.linalg.solve(S[:2, :2], c)) > self.cfg.gate:
            self._rejected += 1
            if self._rejected >= self.cfg.reinit_after:
                return self._start(self._measure(detection, None))
            return self._coast_step(x_pred, P_pred)
        K = P_pred @ _H.T @ np.linalg.inv(S)
        self.x = x_pred + K @ innov
        self.P = (np.eye(7) - K @ _H) @ P_pred
        self._coast = self._rejected = 0
        self._hits += 1
        return self._report(True, x_pred, P_pred)

    def _coast_step(self, x_pred, P_pred) -> TrackStep:
        self._coast += 1
        if self._coast > self.cfg.max_coast:
            self.reset()
            return TrackStep(None, False, False)
        return self._report(False, x_pred, P_pred)

    @staticmethod
    def _measure(detection: np.ndarray, reference_angle: float | None) -> np.ndarray:
        box = detection if reference_angle is None else obb_ops.align(detection, reference_angle)
        return np.array([box[0], box[1], math.log(max(box[2], 1e-4)), math.log(max(box[3], 1e-4)), box[4]])


def track(
    detections: list[np.ndarray | None], config: TrackerConfig = TrackerConfig(), smooth: bool = False
) -> list[TrackStep]:
    """Run a fresh tracker over a sequence of detections; `smooth` adds the RTS backward pass."""
    tracker = OBBTracker(config)
    steps = [tracker.step(d) for d in detections]
    if smooth:
        _rts(steps, tracker.F)
    return steps


def _rts(steps: list[TrackStep], F: np.ndarray) -> None:
    """Rauch-Tung-Striebel smoothing of every track segment, in place (angles kept unwrapped)."""
    k = len(steps) - 1
    while k >= 0:
        if not steps[k].tracked:
            k -= 1
            continue
        tid, xs, Ps = steps[k].track_id, steps[k].x, steps[k].P
        j = k - 1
        while j >= 0 and steps[j].tracked and steps[j].track_id == tid:
            nxt = steps[j + 1]
            C = steps[j].P @ F.T @ np.linalg.inv(nxt.P_pred)
            d = xs - nxt.x_pred
            xs = steps[j].x + C @ d
            Ps = steps[j].P + C @ (Ps - nxt.P_pred) @ C.T
            steps[j].x, steps[j].P, steps[j].obb = xs, Ps, _box(xs)
            j -= 1
        k = j
