"""The privileged scripted expert: it knows the centreline, the target and the wall.

It steers with the same rule as the labeller and the servo (steering.steer), but feeds it the
true image offset of the phase's task-relevant point (the orifice, the centreline ahead, the
instructed target), visible or not. It stands in for the paper's human teleoperation.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from .env import EndoscopeEnv
from .optics import HALF_FOV_DEG
from .scope import BEND_STEP_DEG, ROLL_STEP_DEG
from .steering import steer

# A stall: STALL_STEPS steps that meant to advance without taking the tip STALL_MM past its furthest
# point on the path or STALL_MM nearer the target than ever (a tortuous lumen can pin the tip where
# every safe command is a no-op, or make it retract from the wall and come back to the same spot;
# the final approach to a target on the wall moves across the path, not along it). An expert with
# `detours` then backs off and takes a DETOUR_STEPS detour: a short look-ahead, and the centreline
# up to the target's side (or to 1.5 reach distances of it) before it turns to the target.
STALL_STEPS = 20
STALL_MM = 1.0
DETOUR_STEPS = 40


def angular_offset(c: np.ndarray, tan_half_fov: float, limit: float = 2.5) -> tuple[float, float]:
    """Normalised image offset of a camera-frame direction, defined also off-screen/behind."""
    lateral = math.hypot(c[0], c[1])
    theta = math.atan2(lateral, c[2])  # angle off the optical axis, 0..pi
    mag = min(math.tan(min(theta, math.radians(89.0))) / tan_half_fov, limit)
    if theta >= math.radians(89.0):
        mag = limit
    if lateral < 1e-9:
        return 0.0, 0.0
    return mag * c[0] / lateral, mag * c[1] / lateral


class Expert:
    """detours: recover from stalls (see STALL_STEPS). The reference runs (`run_episode`,
    `endowam-expert`, the benchmark's expert rows) use them: without them the geometry shift pins
    the expert in many ureteroscopy lumens. EndoMotion's recordings do not: under the recording's
    action noise a stall is often a slow approach that ends well, and detours would change the
    recordings, so every build, its fingerprint and every checkpoint trained on it would change."""

    def __init__(self, env: EndoscopeEnv, detours: bool = False):
        self.env = env.unwrapped if hasattr(env, "unwrapped") else env
        self.detours = detours
        self._tan = math.tan(math.radians(HALF_FOV_DEG))
        self.look_min = 5.0
        self.wall_guard_mm = 0.3
        self._target_mode = False
        self._unseen = 0
        self._blocked = 0  # consecutive steps the safety filter refused to advance
        self._backoff = 0
        self._furthest = -math.inf  # the furthest path position reached
        self._nearest = math.inf  # the nearest the tip came to the target's surface
        self._since_progress = 0  # steps that meant to advance since either improved by STALL_MM
        self._detour = 0  # steps left of the detour after a stall

    def act(self) -> np.ndarray:
        env = self.env
        region = env.task_region()
        advance, rad = True, 0.0
        # Aim at the target once it is in sight (and, for a target in a calyx, once inside the
        # calyx's mouth); keep aiming through brief occlusions, so the aim does not flip-flop.
        tube = env.lumen.tubes[env.lumen.target.tube]
        s_tip = env.path_position()
        inside = tube.parent_s is None or s_tip > tube.parent_s + 2.0
        if self._detour > 0:  # after a stall, turn to the target only once beside it or within reach
            self._detour -= 1
            beside = s_tip > env.lumen.target_path_s - env.lumen.path.radius_at(s_tip)
            inside = inside and (beside or self._target_gap() < 1.5 * env.rules.reach_distance)
        if region["phase"] == "localization" and inside:
            self._unseen = 0 if region["visible"] else self._unseen + 1
            self._target_mode = (self._target_mode or region["visible"]) and self._unseen < 6
        else:
            self._target_mode = False
        if self._target_mode:
            point = region["point"]
            advance = self._target_gap() > 0.6 * env.rules.reach_distance
            rad = region["radius"]
        else:
            # Pure pursuit of the centreline: converges onto the axis before the orifice.
            r = env.lumen.path.radius_at(s_tip)
            s_look = s_tip + (
                float(np.clip(r, 3.0, 10.0))
                if self._detour > 0
                else float(np.clip(2.0 * r, self.look_min, 20.0))
            )
            point = (
                env.lumen.path.point_at(s_look) + env.deform.offset(np.array([s_look]), env.scene.wall_t)[0]
            )
        c = env.to_camera(point)
        dx, dy = angular_offset(c, self._tan)
        cmd = steer(
            dx,
            dy,
            rad,
            half_fov_deg=HALF_FOV_DEG,
            roll_step_deg=ROLL_STEP_DEG,
            bend_step_deg=BEND_STEP_DEG,
            advance=advance,
            bend_rad=env.scope.bend,
        )
        if self._backoff == 0 and advance and self.detours and self._stalled(s_tip):
            self._backoff, self._detour = 5, DETOUR_STEPS  # this step and 4 more
        if self._backoff > 0:  # recovering from a blocked approach or a stall: back off straight
            self._backoff -= 1
            cmd = np.array([-0.6, cmd[1], cmd[2]], dtype=np.float32)
        safe = self._safe(cmd)
        self._blocked = self._blocked + 1 if (cmd[0] > 0.2 and safe[0] <= 0.0) else 0
        if self._blocked >= 6:
            self._blocked, self._backoff = 0, 4
        return safe

    def _target_gap(self) -> float:
        """Distance (mm) from the tip to the target's surface (its centre minus its size)."""
        return float(np.linalg.norm(self.env.target_position() - self.env.tip_pos)) - float(
            self.env.lumen.target.size.max()
        )

    def _stalled(self, s_tip: float) -> bool:
        """One step meant to advance: True once STALL_STEPS of them took the tip neither STALL_MM
        further along the path nor STALL_MM nearer the target than ever (the count then restarts)."""
        gap = self._target_gap()
        if s_tip > self._furthest + STALL_MM or gap < self._nearest - STALL_MM:
            self._furthest, self._nearest = max(s_tip, self._furthest), min(gap, self._nearest)
            self._since_progress = 0
            return False
        self._since_progress += 1
        if self._since_progress < STALL_STEPS:
            return False
        self._since_progress = 0
        return True

    def _safe(self, cmd: np.ndarray) -> np.ndarray:
        """Privileged wall sense: try the command on a copy of the scope, fall back if unsafe."""
        env = self.env
        fallbacks = [
            cmd,
            np.array([cmd[0], cmd[1], 0.0]),
            np.array([0.0, cmd[1], cmd[2]]),
            np.array([-0.6, cmd[1], cmd[2]]),
            np.array([-0.6, cmd[1], 0.0]),
            np.array([-1.0, 0.0, 0.0]),
        ]
        for cand in fallbacks:
            trial = copy.copy(env.scope)
            trial._path = list(env.scope._path)
            trial.apply(cand)
            tip = trial.tip_pose()[0] + env.carry
            if float(env.clearance(tip)[0]) - env.spec_.scope_radius > self.wall_guard_mm:
                return cand.astype(np.float32)
        return fallbacks[-1].astype(np.float32)


def run_episode(env: EndoscopeEnv, seed: int, frames: list | None = None) -> dict:
    obs, info = env.reset(seed=seed)
    expert = Expert(env, detours=True)
    steps = 0
    while True:
        if frames is not None:
            frames.append(env.render().copy())
        obs, _, term, trunc, info = env.step(expert.act())
        steps += 1
        if term or trunc:
            break
    return {"seed": seed, "outcome": info["outcome"], "steps": steps, "is_success": bool(info["is_success"])}
