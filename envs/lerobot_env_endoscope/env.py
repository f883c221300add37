"""`EndoscopeEnv`: robotic flexible endoscopy in a procedural, deforming lumen (gymnasium API).

One episode = one procedure's three phases: entrance cannulation (through the orifice),
lumen traversal, target localization (reach the instructed target, centre it, hold it).
Observation: `pixels` (HxWx3 uint8 tip camera, circular FOV) and `agent_pos` (insertion mm,
roll rad, bending rad). Action: 3 floats in [-1, 1] scaled to the per-step limits in scope.py.

Outcomes (info["outcome"]): running | success | lumen_loss | wall_impaction | timeout.
`info["is_success"]` is true only on the step where the hold condition is met; that step
terminates the episode (lerobot-eval counts success at any step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import optics, protocol
from .anatomy import Lumen, build_lumen
from .deformation import Deformation
from .procedures import (
    ANTERIOR,
    CANONICAL_UP_JITTER_DEG,
    VIEWPOINTS,
    ProcedureSpec,
    apply_shift,
    check_instruction_target,
    check_shift,
    check_task,
)
from .scene import N_BUBBLES, N_DEBRIS, Scene
from .scope import Scope

PHASES = ("entrance", "traversal", "localization")
OUTCOMES = ("running", "success", "lumen_loss", "wall_impaction", "timeout")
LOS_SAMPLES = 8  # points tested on the segment from the camera to a point (line_of_sight)
LOS_MARGIN = 0.3  # mm a tested point may lie outside the wall and still count as in sight
_LOS_K = np.arange(float(LOS_SAMPLES))  # np.linspace's own ramp, reused


@dataclass(frozen=True)
class Rules:
    """Success and failure criteria (docs/env.md)."""

    hold_steps: int = 5  # consecutive steps the target must stay reached and centred
    centred_radius: float = 0.30  # normalised image offset counted as centred
    reach_distance: float = 8.0  # mm from the tip to the target surface (centre minus its size)
    lost_steps: int = 20  # consecutive steps with neither lumen nor target in view -> lumen_loss
    impaction_margin: float = 0.8  # mm the tip may press past the wall before it is an impaction
    approach_distance: float = 25.0  # mm along the path before the target: localization phase


@dataclass(frozen=True)
class HardParts:
    """Strength ranges of the disturbances (per step at 10 Hz)."""

    occlusion_rate: float = 0.025  # chance per step that a bubble or debris crosses the lens
    occlusion_steps: tuple[int, int] = (4, 10)
    smear_rate: float = 0.012  # chance per step of a lens smear
    smear_steps: tuple[int, int] = (3, 8)
    smear_strength: tuple[float, float] = (0.45, 0.85)
    wall_update_every: int = 3  # the drawn wall is re-shaped (peristalsis, breathing) every N steps


class EndoscopeEnv(gym.Env):
    """
    ## Description
    A flexible endoscope (insertion, roll, tip bending) is driven through a procedural lumen that
    deforms with breathing and peristalsis, from the orifice to an instructed target: a kidney
    stone in an upper calyx (ureteroscopy), a lesion on the oesophageal wall (esophagoscopy) or
    the papilla in the duodenum (ERCP). The only sensor is the tip camera. Each reset draws a new
    lumen, target and camera roll from the seed (`protocol.py`: seed n of the evaluation protocol
    gets the roll offset of n mod 32); `shift` applies one zero-shot change of appearance or
    geometry (`procedures.SHIFTS`).

    ## Action Space
    `Box(-1, 1, (3,), float32)`, rates scaled to per-step limits (`scope.py`):

    | Num | Action    | Unit at 1.0                                        |
    |-----|-----------|----------------------------------------------------|
    | 0   | insertion | the procedure's insertion step (default 2.5 mm)    |
    | 1   | roll      | 10 degrees of shaft roll                           |
    | 2   | bending   | 6 degrees of tip bending (limited to +/-120 deg)   |

    ## Observation Space
    `Dict`:

    | Key         | Space                                    | Meaning                                                |
    |-------------|------------------------------------------|--------------------------------------------------------|
    | `pixels`    | `Box(0, 255, (S, S, 3), uint8)`          | tip camera, 110 degree circular field of view          |
    | `agent_pos` | `Box(-inf, inf, (3,), float32)`          | insertion mm, roll rad, bending rad (encoders, relative to the episode start) |

    ## Rewards
    Sparse: 1.0 on the step that ends the episode in success, else 0.0.

    ## Starting State
    The tip at the orifice, straight, looking along the entry axis, at the seed's roll offset.

    ## Episode End
    Terminated (`info["outcome"]`):
    - `success`: the target reached (`Rules.reach_distance` from its surface) and centred
      (`Rules.centred_radius`) in sight for `Rules.hold_steps` consecutive steps;
    - `wall_impaction`: the tip pressed `Rules.impaction_margin` past the wall;
    - `lumen_loss`: neither lumen nor target in view for `Rules.lost_steps` steps.
    Truncated: `timeout` after `max_episode_steps` (the procedure's own: 360 ureteroscopy, 320
    esophagoscopy and ERCP). `info["phase"]` is entrance, traversal or localization.

    ## Arguments
    `gymnasium.make("lerobot_env_endoscope/Endoscope-v0", task="ercp", image_size=128)` or
    `EndoscopeEnv(...)`:

    | Parameter           | Default          | Meaning                                                   |
    |---------------------|------------------|-----------------------------------------------------------|
    | `task`              | `"ureteroscopy"` | `ureteroscopy`, `esophagoscopy` or `ercp`                 |
    | `image_size`        | 128              | side S of the square camera image, 32 to 1024             |
    | `shift`             | None             | a zero-shot shift (`procedures.SHIFTS`)                   |
    | `max_episode_steps` | None             | step limit (None: the procedure's)                        |
    | `roll_offset_deg`   | None             | fixed camera roll (None: the protocol's, from the seed)   |
    | `render_mode`       | `"rgb_array"`    | `render()` returns the current frame                      |
    | `instruction_target`| None             | a counterfactual instruction (below); None: the drawn one  |
    | `rules`, `hard`     | defaults         | success/failure criteria, disturbance strengths           |
    | `viewpoint`         | `"random"`       | `random` (v0) or `canonical` (v1, below)                   |

    `instruction_target` names another of the procedure's targets (`procedures.TARGET_CHOICES`, e.g.
    the "upper" calyx) in the instruction than the one the seed draws, the lumen and the success
    rule unchanged: whether a policy goes where it is told (the outcome log's `tubes`) or where the
    stone is.

    LeRobot: `--env.type=endoscope` (`config.EndoscopeEnvConfig`) builds vector envs of this id.

    `viewpoint="canonical"` (`Endoscope-v1`): the anatomy lies the way a patient lies and the scope
    starts the way a clinician holds it (`procedures.ANTERIOR`, `MEDIAL`): the upper calyx's mouth
    towards the patient's front, the lower towards the back, the middle to the side (each within
    `CALYX_AZIMUTH_JITTER_DEG`), the major papilla on the medial wall (`PAPILLA_AZIMUTH_JITTER_DEG`),
    and the camera's up towards the front at the start (`CANONICAL_UP_JITTER_DEG`). The protocol's
    roll offset then rotates that canonical view. With `viewpoint="random"` (v0) the start's roll
    and those azimuths are uniform, so every start is already at a random roll.

    ## Version History
    - v1: the canonical viewpoint (`viewpoint="canonical"`): the protocol's roll offsets rotate a
      view whose up is the patient's front, and the calyces and the papilla lie around the patient's
      axes. Opt-in while the shipped results are v0's (`--env.version=v1`).
    - v0: initial version (procedures, shifts and the viewpoint protocol of the EndoWAM paper).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        task: str = "ureteroscopy",
        image_size: int = 128,
        shift: str | None = None,
        max_episode_steps: int | None = None,
        roll_offset_deg: float | None = None,
        render_mode: str | None = "rgb_array",
        rules: Rules = Rules(),
        hard: HardParts = HardParts(),
        instruction_target: str | None = None,
        viewpoint: str = "random",
    ):
        if viewpoint not in VIEWPOINTS:
            raise ValueError(
                f"viewpoint must be one of {', '.join(VIEWPOINTS)} (Endoscope-v0, Endoscope-v1), got {viewpoint!r}"
            )
        self.viewpoint = viewpoint
        self.base_spec = check_task(task)
        self.instruction_target = check_instruction_target(task, instruction_target)
        self.shift = check_shift(shift)
        self.spec_ = apply_shift(self.base_spec, self.shift)
        lo, hi = optics.IMAGE_SIZE_RANGE
        if not isinstance(image_size, int) or not lo <= image_size <= hi:
            raise ValueError(f"image_size must be an int in [{lo}, {hi}], got {image_size!r}")
        if roll_offset_deg is not None and not math.isfinite(roll_offset_deg):
            raise ValueError(
                f"roll_offset_deg must be a finite angle in degrees or None (the protocol's), "
                f"got {roll_offset_deg!r}"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be 'rgb_array' or None, got {render_mode!r}")
        self.task = task
        self.image_size = image_size
        if max_episode_steps is not None and (
            not isinstance(max_episode_steps, int) or max_episode_steps < 1
        ):
            raise ValueError(
                f"max_episode_steps must be an int >= 1 (None: the procedure's own "
                f"{self.spec_.max_steps}), got {max_episode_steps!r}"
            )
        self.max_episode_steps = self.spec_.max_steps if max_episode_steps is None else max_episode_steps
        self.fixed_roll_deg = roll_offset_deg
        self.render_mode = render_mode
        self.rules, self.hard = rules, hard
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, (image_size, image_size, 3), np.uint8),
                "agent_pos": spaces.Box(-np.inf, np.inf, (3,), np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (3,), np.float32)
        self._mask = optics.fov_mask(image_size)
        self._mask_u16 = np.round(self._mask * 256).astype(np.uint16)
        self._tan = math.tan(math.radians(optics.HALF_FOV_DEG))
        self.scene: Scene | None = None
        self.task_description = self.spec_.instruction.format(where="instructed")
        self._frame = np.zeros((image_size, image_size, 3), np.uint8)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """`options={"target": name}` puts the target in `name` (one of the procedure's
        TARGET_CHOICES, e.g. the "upper" calyx) instead of the seed's draw, the rest of the lumen
        unchanged: one anatomy, each target in turn (EndoMotion's `--every-target`). Other keys are
        left to the wrappers that set them (LeRobot's `FreezeAfterEpisodeEnd` passes its own)."""
        super().reset(seed=seed)
        rng = self.np_random
        spec: ProcedureSpec = self.spec_
        canonical = self.viewpoint == "canonical"
        self.lumen: Lumen = build_lumen(spec, rng, (options or {}).get("target"), canonical=canonical)
        self.deform = Deformation.sample(spec, rng, self.lumen.entrance_s)
        if self.scene is not None:
            self.scene.close()
        self.scene = Scene(self.lumen, spec.appearance, self.deform, rng, self.image_size)
        if self.fixed_roll_deg is not None:
            self.roll_offset_deg = float(self.fixed_roll_deg)
        elif seed is not None:
            self.roll_offset_deg = protocol.roll_offset_deg(seed)
        else:
            self.roll_offset_deg = float(rng.uniform(0.0, 360.0))
        told = self.lumen.target_choice if self.instruction_target is None else self.instruction_target
        self.task_description = spec.instruction.format(where=told)
        self._target_k = next(i for i, lm in enumerate(self.lumen.landmarks) if lm.is_target)
        # Where each tube's samples end in the wall samples (`Lumen.samples`' order), for `tip_tube`.
        self._tube_names = list(self.lumen.tubes)
        self._tube_ends = np.cumsum([len(t.points) for t in self.lumen.tubes.values()])
        self._target_size = float(self.lumen.target.size.max())
        self._wall_key = None
        self.scope = Scope(
            *self._initial_pose(rng),
            roll=math.radians(self.roll_offset_deg),
            insertion_step_mm=spec.insertion_mm_per_step,
        )
        self._events_rng = np.random.default_rng(rng.integers(2**63))
        self.steps = 0
        self._lost = 0
        self._held = 0
        self._phase_k = 0
        self._occluders: list[dict] = []
        self._smear = (0, 0.0)
        self.outcome = "running"
        self._update_world()
        obs = self._observe()
        return obs, self._info(False)

    def step(self, action):
        if self.scene is None:
            raise RuntimeError("call reset() before step()")
        if self.outcome != "running":
            raise RuntimeError(f"episode already ended ({self.outcome}); call reset()")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (3,):
            raise ValueError(f"action must have shape (3,) (insertion, roll, bending), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a.tolist()}")
        # Out-of-range commands are clipped to [-1, 1] (the per-step limits), never extrapolated
        # (np.minimum/np.maximum: np.clip's values for finite input, less call overhead).
        a = np.minimum(np.maximum(a, -1.0), 1.0)
        self.scope.apply(a)
        self.steps += 1
        self._update_events()
        self._update_world()
        obs = self._observe()
        terminated = self._judge()
        truncated = False
        if not terminated and self.steps >= self.max_episode_steps:
            self.outcome = "timeout"
            truncated = True
        return (
            obs,
            0.0 if not terminated else float(self.outcome == "success"),
            terminated,
            truncated,
            self._info(self.outcome == "success"),
        )

    def render(self):
        return self._frame

    def close(self):
        if self.scene is not None:
            self.scene.close()
            self.scene = None

    # ------------------------------------------------------------------ world
    @property
    def time(self) -> float:
        return self.steps / self.metadata["render_fps"]

    def _initial_pose(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """A random viewpoint in the antechamber, looking roughly at the orifice.

        Tip 8-16 mm before the orifice's funnel, 10-35% of the local radius off the axis, the
        view tilted 5-25 degrees off the orifice in a random direction. Returns the pose of the
        bending-section base (the bending section starts straight).
        """
        from .scope import BEND_LENGTH_MM

        main = self.lumen.main
        funnel_s = self.lumen.entrance_s - 14.0
        s_tip = funnel_s - float(rng.uniform(8.0, 16.0))
        i = int(np.searchsorted(main.s, s_tip))
        lateral = rng.uniform(0.10, 0.35) * float(main.radius[i])
        az = rng.uniform(0, 2 * np.pi)
        tip = main.points[i] + lateral * (np.cos(az) * main.normal[i] + np.sin(az) * main.binormal[i])
        fwd = main.point_at(self.lumen.entrance_s) - tip
        fwd /= np.linalg.norm(fwd)
        tilt = math.radians(rng.uniform(5.0, 25.0))
        perp = np.cross(fwd, rng.normal(size=3))
        perp /= np.linalg.norm(perp)
        fwd = math.cos(tilt) * fwd + math.sin(tilt) * perp
        if self.viewpoint == "canonical":  # held with the view's up towards the patient's front
            up = np.asarray(ANTERIOR) - float(np.dot(ANTERIOR, fwd)) * fwd
            up /= np.linalg.norm(up)
            jitter = math.radians(rng.uniform(-CANONICAL_UP_JITTER_DEG, CANONICAL_UP_JITTER_DEG))
            up = math.cos(jitter) * up + math.sin(jitter) * np.cross(fwd, up)
        else:  # any roll about the view axis
            up = np.cross(fwd, perp)
        up -= np.dot(up, fwd) * fwd
        up /= np.linalg.norm(up)
        right = np.cross(fwd, up)  # (right, up, forward) with right x up = -forward (camera looks down -z)
        return tip - BEND_LENGTH_MM * fwd, np.stack([right, up, fwd], axis=1)

    def _update_events(self) -> None:
        """Transient occlusions: bubbles/debris drifting across the lens, lens smear."""
        rng, hard = self._events_rng, self.hard
        self._occluders = [o for o in self._occluders if o["left"] > 0]
        if len(self._occluders) < N_BUBBLES and rng.random() < hard.occlusion_rate:
            kind = "bubble" if rng.random() < 0.65 else "debris"
            used = {o["name"] for o in self._occluders}
            free = [
                f"{kind}{k}"
                for k in range(N_BUBBLES if kind == "bubble" else N_DEBRIS)
                if f"{kind}{k}" not in used
            ]
            if free:
                n = int(rng.integers(*hard.occlusion_steps, endpoint=True))
                start = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(1.5, 4.0)])
                vel = -start[:2] / n * 2.0
                self._occluders.append(
                    {
                        "name": free[0],
                        "local": start,
                        "vel": vel,
                        "left": n,
                        "size": float(rng.uniform(0.3, 0.9)),
                    }
                )
        for o in self._occluders:
            o["local"][:2] += o["vel"]
            o["left"] -= 1
        left, strength = self._smear
        if left > 0:
            self._smear = (left - 1, strength)
        elif rng.random() < hard.smear_rate:
            self._smear = (
                int(rng.integers(*hard.smear_steps, endpoint=True)),
                float(rng.uniform(*hard.smear_strength)),
            )

    def _update_world(self) -> None:
        every = self.hard.wall_update_every
        wall_t = (self.steps // every) * every / self.metadata["render_fps"]
        self.scene.set_time(wall_t)
        state = self.scene.wall_state()  # the same tuple while wall_t is held
        self.wall_centres, self.wall_radii = state
        if state is not self._wall_key:
            self._wall_key = state
            # line_of_sight: clearance > -m  <=>  |p - c_j| < r_j + m for some j (squared).
            self._los_r2 = (self.wall_radii + LOS_MARGIN) ** 2
        self._cache: dict = {}  # per-step memo of geometry queries
        tip, self.tip_frame = self.scope.tip_pose()
        # The tissue carries the shaft: the tip moves with the breathing displacement around it.
        path = self.lumen.path
        # sqrt(add.reduce(x * x)): np.linalg.norm(x, axis=1) bit for bit, without its overhead.
        dp = path.points - tip
        i = int(np.argmin(np.sqrt(np.add.reduce(dp * dp, axis=1))))
        self.carry = self.deform.offset(np.array([path.s[i]]), wall_t)[0]
        self.tip_pos = tip + self.carry
        # Tip to every wall sample, kept for the step's clearance and line-of-sight queries.
        self._tip_to_centre = dc = self.wall_centres - self.tip_pos
        self._centre_d2 = np.add.reduce(dc * dc, axis=1)
        self._centre_dist = np.sqrt(self._centre_d2)
        self.scene.set_tip(self.tip_pos, self.tip_frame)
        self.scene.hide_occluders()
        for o in self._occluders:
            loc = o["local"]
            world = self.tip_pos + self.tip_frame @ np.array(
                [loc[0] * loc[2] * 0.5, loc[1] * loc[2] * 0.5, loc[2]]
            )
            self.scene.place_occluder(o["name"], world, o["size"])

    def _observe(self) -> dict:
        frame = self.scene.render()
        left, strength = self._smear
        if left > 0:
            frame = np.clip(optics.smear(frame, strength), 0, 255).astype(np.uint8)
        self._frame = optics.apply_mask(frame, self._mask_u16)
        return {"pixels": self._frame.copy(), "agent_pos": self.scope.state()}

    # ------------------------------------------------------------------ geometry queries
    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (mm) from points to the current (deformed) wall; positive inside.

        All centreline samples are searched (a few hundred: cheaper than selecting the near ones).
        """
        return self.lumen.wall_clearance(points, self.wall_centres, self.wall_radii)

    def tip_clearance(self) -> float:
        """`clearance(tip_pos)`, from the tip-to-sample distances `_update_world` keeps."""
        if "tip_clear" not in self._cache:
            self._cache["tip_clear"] = float((self.wall_radii - self._centre_dist).max())
        return self._cache["tip_clear"]

    def tip_tube(self) -> str:
        """The tube the tip is in: "main" while the tip is inside the main lumen's balls (the lumen
        is the union of the balls, see `Lumen.wall_clearance`), else the branch whose ball reaches
        furthest past it. A branch's first balls lie inside the main lumen (it starts 0.55 radii off
        the axis), so the tip counts as in a calyx only once it has passed the main lumen's wall."""
        if "tip_tube" not in self._cache:
            clear = self.wall_radii - self._centre_dist
            n_main = self._tube_ends[0]  # "main" is the first tube (build_lumen)
            if len(self._tube_names) == 1 or clear[:n_main].max() > 0.0:
                self._cache["tip_tube"] = "main"
            else:
                j = n_main + int(np.argmax(clear[n_main:]))
                self._cache["tip_tube"] = self._tube_names[
                    int(np.searchsorted(self._tube_ends, j, side="right"))
                ]
        return self._cache["tip_tube"]

    def to_camera(self, p: np.ndarray) -> np.ndarray:
        return self.tip_frame.T @ (np.asarray(p) - self.tip_pos)

    def line_of_sight(self, p: np.ndarray, stop_short: float = 1.0) -> bool:
        """True when the straight segment from the camera to p stays inside the lumen: each of
        LOS_SAMPLES points on it (from 5 % of the way to stop_short mm before p) has clearance
        above -LOS_MARGIN.

        Vectorised over points and samples: with q = tip + w d and e_j = c_j - tip,
        |q - c_j|^2 = |e_j|^2 - 2 w (e_j . d) + w^2 |d|^2, from the step's |e_j|^2.
        """
        d = np.asarray(p, dtype=np.float64) - self.tip_pos
        dd = float(d.dot(d))
        dist = math.sqrt(dd)  # np.linalg.norm(d)
        if dist <= stop_short:
            return True
        hi = 1.0 - stop_short / dist
        w = _LOS_K * ((hi - 0.05) / (LOS_SAMPLES - 1))  # np.linspace(0.05, hi, LOS_SAMPLES)
        w += 0.05
        w[-1] = hi
        q = np.multiply.outer(-2.0 * w, self._tip_to_centre @ d)
        q += self._centre_d2
        q += (w * w * dd)[:, None]
        return bool((q < self._los_r2).any(axis=1).all())

    def project(self, p: np.ndarray, radius: float) -> tuple[float, float, float, bool]:
        """(dx, dy, apparent radius, visible) of a world point in the normalised image."""
        key = ("project", *np.round(p, 6), radius)
        got = self._cache.get(key)
        if got is None:
            dx, dy, rad, in_fov = self._in_view(p, radius)
            got = self._cache[key] = (dx, dy, rad, in_fov and self.line_of_sight(p))
        return got

    def _in_view(self, p: np.ndarray, radius: float) -> tuple[float, float, float, bool]:
        """`project` without the line of sight: visible is only "in front and inside the FOV"."""
        c = self.to_camera(p)
        if c[2] <= 0.5:
            return 0.0, 0.0, 0.0, False
        dx, dy = c[0] / c[2] / self._tan, c[1] / c[2] / self._tan
        rad = radius / c[2] / self._tan
        return float(dx), float(dy), float(rad), math.hypot(dx, dy) < 1.0

    def path_position(self) -> float:
        """Arc length on the path to the target of the nearest path sample to the tip."""
        if "s_tip" not in self._cache:
            path = self.lumen.path
            dp = path.points + self.carry - self.tip_pos
            i = int(np.argmin(np.sqrt(np.add.reduce(dp * dp, axis=1))))  # np.linalg.norm(dp, axis=1)
            self._cache["s_tip"] = float(path.s[i])
        return self._cache["s_tip"]

    def target_position(self) -> np.ndarray:
        return self.scene.landmark_position(self._target_k)

    def target_geometry(self) -> tuple[float, float, bool]:
        """What the success rule reads of the instructed target (privileged): the distance in mm from
        the tip to its surface (centre minus its size), its normalised image offset from the view's
        centre (`Rules.centred_radius` counts as centred), and whether it lies in the field of view
        (line of sight not tested)."""
        tgt = self.target_position()
        tdx, tdy, _, in_fov = self._in_view(tgt, self._target_size)
        v = tgt - self.tip_pos
        return (
            math.sqrt(float(v.dot(v))) - self._target_size,
            math.hypot(tdx, tdy),
            in_fov,
        )  # np.linalg.norm(v)

    def phase(self) -> str:
        """Current phase from the tip's progress along the path, with 10 mm of hysteresis so
        that it does not flicker at a boundary (it only goes back after a real retraction)."""
        if "phase" in self._cache:
            return self._cache["phase"]
        s = self.path_position()
        bounds = (self.lumen.entrance_s + 2.0, self.lumen.target_path_s - self.rules.approach_distance)
        k = int(s >= bounds[0]) + int(s >= bounds[1])
        if k < self._phase_k and s > bounds[self._phase_k - 1] - 10.0:
            k = self._phase_k
        self._phase_k = k
        self._cache["phase"] = PHASES[k]
        return PHASES[k]

    def lookahead_point(self, s_tip: float | None = None) -> tuple[np.ndarray, float]:
        """Centreline point ahead of the tip on the path to the target, with the radius there."""
        if s_tip is None:
            if "lookahead" not in self._cache:
                self._cache["lookahead"] = self.lookahead_point(self.path_position())
            p, r = self._cache["lookahead"]
            return p.copy(), r
        path = self.lumen.path
        r = path.radius_at(s_tip)
        s_look = min(s_tip + float(np.clip(3.0 * r, 8.0, 24.0)), path.s[-1] - path.radius[-1])
        return path.point_at(s_look) + self.deform.offset(np.array([s_look]), self.scene.wall_t)[
            0
        ], path.radius_at(s_look)

    def task_region(self) -> dict:
        """The phase's task-relevant region: the orifice, the lumen ahead, or the target."""
        if "region" in self._cache:
            return self._cache["region"]
        ph = self.phase()
        if ph == "entrance":
            p = self.lumen.main.point_at(self.lumen.entrance_s)
            radius = self.lumen.main.radius_at(self.lumen.entrance_s)
        elif ph == "traversal":
            p, radius = self.lookahead_point()
        else:
            p = self.target_position()
            radius = self._target_size
        dx, dy, rad, vis = self.project(p, radius)
        self._cache["region"] = {"phase": ph, "point": p, "dx": dx, "dy": dy, "radius": rad, "visible": vis}
        return self._cache["region"]

    # ------------------------------------------------------------------ outcome
    def _judge(self) -> bool:
        rules = self.rules
        clear = self.tip_clearance()
        if self.spec_.scope_radius - clear > rules.impaction_margin:
            self.outcome = "wall_impaction"
            return True
        tgt = self.target_position()
        dist, offset, t_in_fov = self.target_geometry()
        region = self.task_region()
        lumen_vis = region["visible"] or self.project(*self.lookahead_point())[3]
        close = dist < rules.reach_distance and offset < rules.centred_radius
        # The target's line of sight can only change this step's outcome while the lumen is out
        # of view (the lumen-loss count) or the target is close and centred (the hold count).
        t_vis = t_in_fov and (close or not lumen_vis) and self.project(tgt, self._target_size)[3]
        self._lost = 0 if (lumen_vis or t_vis) else self._lost + 1
        if self._lost >= rules.lost_steps:
            self.outcome = "lumen_loss"
            return True
        reached = t_vis and close
        self._held = self._held + 1 if reached else 0
        if self._held >= rules.hold_steps:
            self.outcome = "success"
            return True
        return False

    def _info(self, success: bool) -> dict:
        return {
            "is_success": bool(success),
            "outcome": self.outcome,
            "phase": self.phase(),
            "steps": self.steps,
            "roll_offset_deg": self.roll_offset_deg,
        }
