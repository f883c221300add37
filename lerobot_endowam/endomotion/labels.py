"""Action labels: the annotated box -> the steering rule's command -> per-axis bins.

The documented mapping (one rule for the expert, the labeller and the servo:
lerobot_env_endoscope.steering.steer):

1. The box centre gives the offset (dx, dy) of the task-relevant region in the view (obb.py).
2. `steer(dx, dy, radius, advance, bend_rad)` gives the continuous command in [-1, 1]^3
   (insertion, roll, bending): roll brings the offset onto the bending axis, bending centres it,
   insertion advances when centred (`LabelRule.roll_gain` / `bend_gain`: the share of the angular
   error one step corrects, 1 by default as for the expert). For the target, radius = half the
   box's longer side (a box wider than steer's close_radius retracts) and advance stops once the target is within
   `hold_mm` (its distance as the annotator reads it: by default from the box's apparent size,
   annotate.AnnotatorConfig.target_distance, so the hold is a function of the frame); the lumen
   and the instructed branch's mouth (annotate.py) never count as too close (radius 0).
3. Wall stop (unless `LabelRule.wall_stop` is False), the camera-side counterpart of the privileged expert's safety filter: advancing is
   capped at clip((near - a) / (b - a), 0, 1) where near is the nearest wall in view (depth) and
   (a, b) = `wall_stop_radii` x the instrument's tip radius; a narrow lumen and an oblique approach
   to a wall target otherwise drive the shaft into the wall while the view looks centred.
   Deflecting further (a bending rate that adds to the current bend, or starts one) is scaled
   the same way with `bend_stop_radii`: bending in place sweeps the tip sideways (about 2.7 mm at
   40 degrees), and a box jittering in a 2 mm clearance otherwise bends it into the wall.
   Straightening is never limited (nor is roll, which also swings a bent tip sideways, but no
   further from the shaft).
4. Search (annotate.py: the view opened into a wide space, e.g. the renal pelvis, and no target is
   confirmed yet): creep in at `search_advance` (under the wall stop), roll at `search_roll` and
   bend the tip toward `search_bend_deg` (on the side it is bent to), so the view sweeps a cone
   around the shaft; when the frame carries a tentative target's box, hold still (all zeros) so
   the detector can confirm it. A constant of the state, so roll augmentation leaves it unchanged.
5. No live track (nothing seen for a while): the recovery command `LOST_COMMAND` (back off
   slowly, hold roll and bending), with the labels marked invalid. No tracked command retracts
   at -0.5 (steer retracts at -1 or not at all), so `is_lost(action)` recovers the validity from
   the command alone: a policy can train on `action` and need no label at every chunk index.
6. `steering.to_bins(command, n_bins)`: n_bins equal bins over [-1, 1] per axis, executed as the
   bin centres linspace(-1, 1, n_bins). The default is 5 bins (`LabelRule.n_bins`, which the
   builder and closed_loop read): 0/1 = full/half negative (retract / roll one way / bend down),
   2 = hold, 3/4 = half/full positive. With 3 bins (edges +/-1/3) a wall-capped bend (about 0.3)
   or a slow creep falls into "hold" and the tip stalls near a wall; 5 bins execute it as a half step.

The continuous command is the dataset's `action` (continuous baselines train on it); the bins are
`observation.action_bins`; `observation.action_valid` is 1 on all axes where a track exists.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from lerobot_env_endoscope.optics import HALF_FOV_DEG
from lerobot_env_endoscope.procedures import check_task
from lerobot_env_endoscope.scope import BEND_STEP_DEG, ROLL_STEP_DEG
from lerobot_env_endoscope.steering import check_gains, steer, to_bins

from . import obb as obb_ops

# The recovery command when nothing is tracked. Its insertion (-0.5) is one no tracked command
# has, which makes a lost frame recognisable from its `action` alone (`is_lost`).
LOST_COMMAND = (-0.5, 0.0, 0.0)


def is_lost(action: np.ndarray) -> np.ndarray:
    """(..., 3) commands -> (...,) True where the command is LOST_COMMAND (labels invalid there)."""
    return np.all(np.asarray(action) == np.asarray(LOST_COMMAND, dtype=np.float32), axis=-1)


# LabelRule fields added after builds began recording their rule, with the value that reproduces the
# labels from before them (LabelRule.record).
LATER_FIELDS = {"roll_gain": 1.0, "bend_gain": 1.0, "wall_stop": True}


@dataclass(frozen=True)
class LabelRule:
    n_bins: int = 5  # the one default: BuildConfig.bins, the build CLI and closed_loop read it
    hold_mm: float = 7.0  # stop advancing when the target is this close (FrameAnnotation.depth_mm)
    tip_radius_mm: float = 1.05  # the instrument's (ProcedureSpec.scope_radius; see for_task)
    wall_stop_radii: tuple[float, float] = (0.6, 1.2)  # (a, b) of the wall stop, in tip radii
    search_advance: float = 0.15  # search (a wide space, no target yet): creep in at this rate ...
    search_roll: float = 1.0  # ... rolling at this rate ...
    search_bend_deg: float = 30.0  # ... with the tip bent this far: the view sweeps a cone
    bend_stop_radii: tuple[float, float] = (0.6, 1.6)  # (a, b) of the wall stop on deflecting further
    # steer's gains: the share of the roll / bending error one step's command corrects. With 1 (the
    # expert's) a small offset already asks for a full bend; lower gains widen the bands. Lower
    # gains did not help a learner (docs/experiments.md), so the default stays the expert's.
    roll_gain: float = 1.0
    bend_gain: float = 1.0
    # The wall stop on advancing (point 3) reads the nearest wall from the depth map, which the
    # policy's frame does not show; `--no-wall-stop` labels without it (docs/experiments.md
    # compares the two).
    wall_stop: bool = True

    def __post_init__(self):
        if not isinstance(self.n_bins, int) or self.n_bins < 2:
            raise ValueError(f"n_bins must be an int >= 2, got {self.n_bins!r}")
        check_gains(self.roll_gain, self.bend_gain)

    def record(self) -> dict:
        """The rule as a build's plan records it. Fields added after builds began recording their
        rule appear only where they differ from the behaviour before them (`LATER_FIELDS`), so an
        earlier build of the same labels is still recognised."""
        return {k: v for k, v in asdict(self).items() if not (k in LATER_FIELDS and v == LATER_FIELDS[k])}

    @classmethod
    def for_task(cls, task: str, n_bins: int | None = None, **kw) -> LabelRule:
        """The rule with the instrument of that procedure (its tip radius is a device constant)."""
        return cls(
            n_bins=cls.n_bins if n_bins is None else n_bins, tip_radius_mm=check_task(task).scope_radius, **kw
        )


def command(
    kind: str,
    obb: np.ndarray,
    depth_mm: float,
    near_mm: float,
    tracked: bool,
    bend_rad: float,
    rule: LabelRule = LabelRule(),
) -> np.ndarray:
    """Continuous command (3,) float32 for one frame's annotation."""
    if not tracked or kind == "none":
        return np.asarray(LOST_COMMAND, dtype=np.float32)
    if kind == "search":
        if obb[2] > 0:  # a tentative target in view: hold still until it is confirmed (or lost)
            return np.zeros(3, dtype=np.float32)
        bend = (
            (rule.search_bend_deg - np.degrees(abs(bend_rad)))
            / BEND_STEP_DEG
            * (1.0 if bend_rad >= 0 else -1.0)
        )
        cmd = np.array([rule.search_advance, rule.search_roll, np.clip(bend, -1.0, 1.0)], dtype=np.float32)
        return _wall_stop(cmd, near_mm, rule, bend_rad)
    dx, dy = obb_ops.view_offset(obb)
    if kind == "target":
        radius, advance = obb_ops.view_radius(obb), depth_mm > rule.hold_mm
    else:  # the lumen, or the instructed branch's mouth: never too close
        radius, advance = 0.0, True
    cmd = steer(
        dx,
        dy,
        radius,
        half_fov_deg=HALF_FOV_DEG,
        roll_step_deg=ROLL_STEP_DEG,
        bend_step_deg=BEND_STEP_DEG,
        advance=advance,
        bend_rad=float(bend_rad),
        roll_gain=rule.roll_gain,
        bend_gain=rule.bend_gain,
    )
    return _wall_stop(cmd, near_mm, rule, bend_rad)


def _stop(near_mm: float, radii: tuple[float, float], tip_radius_mm: float) -> float:
    a, b = (r * tip_radius_mm for r in radii)
    return float(np.clip((near_mm - a) / (b - a), 0.0, 1.0))


def _wall_stop(cmd: np.ndarray, near_mm: float, rule: LabelRule, bend_rad: float) -> np.ndarray:
    if cmd[0] > 0 and rule.wall_stop:
        cmd[0] = min(cmd[0], _stop(near_mm, rule.wall_stop_radii, rule.tip_radius_mm))
    if (
        cmd[2] != 0 and cmd[2] * bend_rad >= 0
    ):  # deflecting further (also from straight) sweeps the tip sideways
        cmd[2] *= _stop(near_mm, rule.bend_stop_radii, rule.tip_radius_mm)
    return cmd


@dataclass
class Labels:
    action: np.ndarray  # (T, 3) float32 continuous commands
    bins: np.ndarray  # (T, 3) int64 bin indices
    valid: np.ndarray  # (T, 3) float32 0/1


def label_frames(
    kinds: list[str],
    obbs: np.ndarray,
    depths: np.ndarray,
    nears: np.ndarray,
    tracked: np.ndarray,
    bends: np.ndarray,
    rule: LabelRule = LabelRule(),
) -> Labels:
    """Labels of a whole trajectory (obbs may be rotated: the rule reads them as they are)."""
    action = np.stack(
        [
            command(k, b, d, n, t, be, rule)
            for k, b, d, n, t, be in zip(kinds, obbs, depths, nears, tracked, bends, strict=True)
        ]
    )
    valid = np.repeat(np.asarray(tracked, dtype=np.float32)[:, None], 3, axis=1)
    return Labels(action.astype(np.float32), to_bins(action, rule.n_bins), valid)
