"""3-DoF flexible endoscope kinematics: insertion, shaft roll, tip bending.

The bending section (length BEND_LENGTH_MM) bends with constant curvature in the plane of the
camera's vertical axis; roll turns the whole shaft (and so the camera and the bending plane)
about its axis. The shaft follows the leader: inserting moves the base of the bending section
forward along the arc the bent tip currently describes, so a bent tip steers the shaft like a
vine growing along its tip's path; retracting pulls it back along the recorded path.

Frames are 3x3 rotation matrices with columns (right, up, forward). The camera looks along
`forward`; its image x is `right`, its image y is `up`.
"""

from __future__ import annotations

import math

import numpy as np

INSERTION_STEP_MM = 2.5  # default per-step limit; procedures may set their own (ProcedureSpec)
ROLL_STEP_DEG = 10.0
BEND_STEP_DEG = 6.0
BEND_MAX_DEG = 120.0
BEND_LENGTH_MM = 8.0


def _rot_about(axis_col: int, angle: float) -> np.ndarray:
    """Rotation in the local frame: roll about forward (2) or bend forward toward up (1)."""
    c, s = math.cos(angle), math.sin(angle)
    if axis_col == 2:  # roll: right -> up
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    # bend: forward tilts toward up by `angle`, up tilts toward -forward
    return np.array([[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]])


def _arc(length: float, bend: float) -> tuple[np.ndarray, np.ndarray]:
    """Local displacement and rotation after following a constant-curvature arc.

    The arc has total turning angle `bend` over `length`, in the local up/forward plane.
    """
    if abs(bend) < 1e-9:
        return np.array([0.0, 0.0, length]), np.eye(3)
    rho = length / bend
    disp = np.array([0.0, rho * (1.0 - math.cos(bend)), rho * math.sin(bend)])
    return disp, _rot_about(1, bend)


class Scope:
    """State (insertion, roll, bending) and the resulting tip pose."""

    def __init__(
        self,
        position: np.ndarray,
        frame: np.ndarray,
        roll: float = 0.0,
        insertion_step_mm: float = INSERTION_STEP_MM,
    ):
        self.insertion_step_mm = insertion_step_mm
        self.insertion = 0.0  # mm since the episode start (the robot's encoder zero)
        self.roll = 0.0  # rad, relative to the episode start
        self.bend = 0.0  # rad, signed
        # The path frame carries no roll, so retracting restores the same path whatever the roll.
        self._roll_total = roll
        self._path = [(0.0, position.astype(float).copy(), frame.astype(float).copy())]

    # ------------------------------------------------------------------ state
    @property
    def base_position(self) -> np.ndarray:
        return self._path[-1][1]

    @property
    def base_frame(self) -> np.ndarray:
        return self._path[-1][2] @ _rot_about(2, self._roll_total)

    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Tip position and frame (columns right, up, forward)."""
        rb = self.base_frame
        disp, rot = _arc(BEND_LENGTH_MM, self.bend)
        return self.base_position + rb @ disp, rb @ rot

    def state(self) -> np.ndarray:
        """agent_pos: insertion (mm), roll (rad, wrapped to [-pi, pi)), bending (rad)."""
        roll = (self.roll + math.pi) % (2 * math.pi) - math.pi
        return np.array([self.insertion, roll, self.bend], dtype=np.float32)

    # ------------------------------------------------------------------ motion
    def apply(self, action: np.ndarray) -> None:
        """Execute one command in [-1, 1]^3 (already validated by the env)."""
        d_ins = float(action[0]) * self.insertion_step_mm
        d_roll = math.radians(float(action[1]) * ROLL_STEP_DEG)
        d_bend = math.radians(float(action[2]) * BEND_STEP_DEG)
        self.roll += d_roll
        self._roll_total += d_roll
        lim = math.radians(BEND_MAX_DEG)
        self.bend = float(np.clip(self.bend + d_bend, -lim, lim))
        if d_ins > 0:
            self._advance(d_ins)
        elif d_ins < 0:
            self._retract(-d_ins)

    def _advance(self, dist: float) -> None:
        # The bending-section base moves along the arc the tip describes (follow the leader).
        kappa = self.bend / BEND_LENGTH_MM
        disp, rot = _arc(dist, kappa * dist)
        rb = self.base_frame
        pos = self.base_position + rb @ disp
        frame_rolled = rb @ rot
        frame = frame_rolled @ _rot_about(2, -self._roll_total)
        self.insertion += dist
        self._path.append((self.insertion, pos, frame))

    def _retract(self, dist: float) -> None:
        # Never retract past the episode start (the robot's home): documented clip.
        target = max(0.0, self.insertion - dist)
        while len(self._path) > 1 and self._path[-2][0] >= target:
            self._path.pop()
        if len(self._path) > 1 and self._path[-1][0] > target:
            d0, p0, f0 = self._path[-2]
            d1, p1, f1 = self._path[-1]
            w = (target - d0) / max(d1 - d0, 1e-9)
            self._path[-1] = (target, p0 + w * (p1 - p0), f1 if w > 0.5 else f0)
        self.insertion = target
