"""LeRobot `EnvConfig` for the endoscope env: `--env.type=endoscope`.

Registered with draccus under the name "endoscope", so `lerobot-eval` and `lerobot-train` accept
`--env.type=endoscope --env.task=<procedure> [--env.shift=...] [--env.image_size=...]` once the
plugin is imported (LeRobot imports the `lerobot_policy_endowam` distribution at start-up, which
imports this module).

How LeRobot uses it (lerobot 0.6.1):
- `make_env(cfg, n_envs, use_async_envs)` calls `create_envs`, which returns
  `{"endoscope": {i: VectorEnv}}`, one task id per procedure of `--env.task` (a comma-separated
  list, as LeRobot's LIBERO suites take it); `lerobot-eval` rolls each out in turn with the same
  `--seed`, so one call runs the viewpoint protocol on several procedures.
- Observations go through `lerobot.envs.utils.preprocess_observation`, which maps a flat
  `pixels` array to `observation.image` but a dict `pixels={"endoscope": HxWx3 uint8}` to
  `observation.images.endoscope` (B,3,H,W float in [0,1]); `agent_pos` becomes
  `observation.state`. The env returns a flat `pixels` array; `create_envs` nests it with the
  `NestPixels` wrapper. `features`/`features_map` below declare the
  same keys so that `make_policy` (no dataset) builds the policy's input/output features from
  them (`env_to_policy_features`).
- The image feature key is the final LeRobot key itself (no `pixels/...` key with a slash), so
  `--eval.recording=true` finds the frames and the recorded dataset uses the EndoMotion name.

This module must stay cheap to import (it is imported by every LeRobot command): no MuJoCo here.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import math
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
from gymnasium.envs.registration import registry as gym_registry
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from .optics import IMAGE_SIZE_RANGE
from .procedures import PROCEDURES, SHIFTS, SPECS, check_instruction_target
from .wrappers import CAMERA, EnvFactory, NestPixels, OutcomeLog

GYM_ID = "lerobot_env_endoscope/Endoscope-v0"
VERSIONS = ("v0", "v1")  # the env's Version History; v1 is the canonical viewpoint
IMAGE_KEY = f"{OBS_IMAGES}.{CAMERA}"  # "observation.images.endoscope"
ENV_FPS = 10  # the simulator's control rate (metadata["render_fps"])
ACTION_DIM = 3  # insertion, roll, bending
STATE_DIM = 3


@EnvConfig.register_subclass("endoscope")
@dataclass
class EndoscopeEnvConfig(EnvConfig):
    """The MuJoCo flexible-endoscope navigation benchmark.

    task: the procedure, one of `lerobot_env_endoscope.procedures.PROCEDURES`
        ("ureteroscopy", "esophagoscopy", "ercp"), or a comma-separated list of them: task id i
        of the vector-env dict is the i-th procedure. The language instruction a policy receives
        is the env's `task_description`, set per episode at reset.
    fps: control rate; the simulator runs at 10 Hz (any other value is rejected).
    episode_length: step limit per episode; None = the procedure's own default.
    image_size: side of the square tip-camera image.
    shift: None (training distribution) or one of the zero-shot shifts
        (`lerobot_env_endoscope.procedures.SHIFTS`).
    roll_offset_deg: fixed initial roll offset; None = the viewpoint protocol derives it from the
        episode seed (lerobot-eval seeds episode k with `--seed` + k).
    outcome_log: a JSONL file that every finished episode appends one line to (procedure, seed,
        shift, roll offset, outcome, steps, final phase, the drawn target, the instruction's target,
        the tubes the tip was in). lerobot-eval's eval_info.json keeps only success per
        episode; this is where the failure breakdown (lumen loss, wall impaction, timeout) of a
        lerobot-eval run is read from. It must be new or empty: a file holding episodes of an
        earlier run is refused when the envs are made, so two evaluations never mix. None = no log.
    instruction_target: a counterfactual instruction (`EndoscopeEnv`): the instruction names this
        target (e.g. "upper" for the upper calyx) instead of the one each seed draws; lumen and
        success rule unchanged. It must be a target of every procedure in `task`. None = the drawn one.
    version: the env's version (`EndoscopeEnv`'s Version History): "v0", every start at a random
        roll; "v1", the canonical viewpoint that the protocol's roll offsets rotate.
    """

    # Procedure: ureteroscopy | esophagoscopy | ercp, or a comma-separated list of them.
    task: str = "ureteroscopy"
    # Control rate in Hz (the simulator runs at 10).
    fps: int = ENV_FPS
    # Step limit per episode; None = the procedure's default.
    episode_length: int | None = None
    # Side of the square tip-camera image (pixels).
    image_size: int = 128
    # Zero-shot shift: none | reflectance | geometry | texture | target_shape | target_size | target_color.
    shift: str | None = None
    # Initial roll offset in degrees; None = viewpoint protocol from the episode seed.
    roll_offset_deg: float | None = None
    render_mode: str = "rgb_array"
    # JSONL file each finished episode appends its outcome to (None: no log).
    outcome_log: str | None = None
    # Counterfactual instruction: the target it names (None: the episode's own).
    instruction_target: str | None = None
    # Env version: v0 (random start roll) | v1 (canonical viewpoint).
    version: str = "v0"
    features: dict[str, PolicyFeature] = field(
        default_factory=lambda: {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
        }
    )
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            IMAGE_KEY: IMAGE_KEY,
        }
    )

    def __post_init__(self) -> None:
        unknown = [t for t in self.tasks if t not in PROCEDURES]
        if unknown or not self.tasks:
            raise ValueError(
                f"Unknown endoscope task {self.task!r}; valid choices for --env.task: {', '.join(PROCEDURES)} "
                "(or a comma-separated list of them)."
            )
        if len(set(self.tasks)) != len(self.tasks):
            raise ValueError(f"--env.task lists a procedure twice: {self.task!r}.")
        if self.shift is not None and str(self.shift).lower() in ("", "none", "null"):
            self.shift = None
        if self.shift is not None and self.shift not in SHIFTS:
            raise ValueError(
                f"Unknown zero-shot shift {self.shift!r}; valid choices for --env.shift: none, {', '.join(SHIFTS)}."
            )
        if self.instruction_target is not None and str(self.instruction_target).lower() in (
            "",
            "none",
            "null",
        ):
            self.instruction_target = None
        for task in self.tasks:
            try:
                check_instruction_target(task, self.instruction_target)
            except ValueError as err:
                raise ValueError(f"--env.{err}") from None
        if self.fps != ENV_FPS:
            raise ValueError(f"The endoscope env runs at {ENV_FPS} Hz; got --env.fps={self.fps}.")
        lo, hi = IMAGE_SIZE_RANGE
        if not isinstance(self.image_size, int) or not lo <= self.image_size <= hi:
            raise ValueError(
                f"--env.image_size must be an int in [{lo}, {hi}] pixels, got {self.image_size!r}."
            )
        if self.roll_offset_deg is not None and not math.isfinite(self.roll_offset_deg):
            raise ValueError(
                f"--env.roll_offset_deg must be a finite angle in degrees or None (the viewpoint "
                f"protocol's offsets), got {self.roll_offset_deg!r}."
            )
        if self.episode_length is not None and self.episode_length < 1:
            raise ValueError(f"--env.episode_length must be >= 1 or None, got {self.episode_length}.")
        if self.version not in VERSIONS:
            raise ValueError(
                f"Unknown endoscope env version {self.version!r}; valid choices for --env.version: {', '.join(VERSIONS)}."
            )
        if self.render_mode != "rgb_array":
            raise ValueError(f"The endoscope env only renders 'rgb_array', got {self.render_mode!r}.")
        self.features[IMAGE_KEY] = PolicyFeature(
            type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)
        )

    @property
    def package_name(self) -> str:
        return "lerobot_env_endoscope"

    @property
    def gym_id(self) -> str:
        return GYM_ID.replace("-v0", f"-{self.version}")

    @property
    def tasks(self) -> list[str]:
        """The procedures of `task`, in order (task id i = tasks[i])."""
        return [t.strip() for t in str(self.task).split(",") if t.strip()]

    @property
    def max_episode_steps(self) -> int:
        """The resolved step limit of a single-procedure config (see `max_steps_for`)."""
        return self.max_steps_for(self._single_task())

    def max_steps_for(self, task: str) -> int:
        """`episode_length`, else the procedure's default."""
        return self.episode_length if self.episode_length is not None else SPECS[task].max_steps

    def _single_task(self) -> str:
        if len(self.tasks) != 1:
            raise ValueError(
                f"--env.task={self.task!r} lists several procedures; ask per procedure (gym_kwargs_for)."
            )
        return self.tasks[0]

    @property
    def gym_kwargs(self) -> dict:
        return self.gym_kwargs_for(self._single_task())

    def gym_kwargs_for(self, task: str) -> dict:
        return {
            "task": task,
            "image_size": self.image_size,
            "shift": self.shift,
            "max_episode_steps": self.max_steps_for(task),
            "roll_offset_deg": self.roll_offset_deg,
            "render_mode": self.render_mode,
            "instruction_target": self.instruction_target,
        }

    def create_envs(
        self,
        n_envs: int,
        use_async_envs: bool = False,
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        """`{"endoscope": {0: VectorEnv}}` with `n_envs` copies of the env.

        Each sub-env is `gym.make` of the registered id with the config's kwargs, under a
        `TimeLimit` of `max_episode_steps` (the env receives the same limit, so its own "timeout"
        outcome and the wrapper agree), then `NestPixels` (the LeRobot camera layout), then
        LeRobot's `FreezeAfterEpisodeEnd` so that a finished sub-env is neither stepped nor
        auto-reset (a new lumen) while the others run on.
        n_envs > 1 with use_async_envs: AsyncVectorEnv with the forkserver context (each worker
        builds its own env and GL context); otherwise SyncVectorEnv.
        """
        self._check_outcome_log()
        if self.gym_id not in gym_registry:
            importlib.import_module(self.package_name)
            if self.gym_id not in gym_registry:
                raise gym.error.NameNotFound(
                    f"Environment '{self.gym_id}' not registered after importing '{self.package_name}'."
                )
        return {
            self.type: {
                i: self._vector_env(task, n_envs, use_async_envs) for i, task in enumerate(self.tasks)
            }
        }

    def _check_outcome_log(self) -> None:
        """One outcome log per run: episodes of two evaluations must never mix in one file."""
        if self.outcome_log is None:
            return
        path = Path(self.outcome_log)
        if path.is_dir():
            raise ValueError(
                f"--env.outcome_log={path} is a folder; give a file path (e.g. {path}/outcomes.jsonl)."
            )
        if path.exists() and path.stat().st_size > 0:
            n = sum(1 for line in path.read_text(encoding="utf-8").splitlines() if line.strip())
            raise ValueError(
                f"--env.outcome_log={path} already holds {n} episode(s) of an earlier run; give a new path or "
                "move that file away (it is neither appended to nor overwritten)."
            )
        path.parent.mkdir(parents=True, exist_ok=True)

    def _vector_env(self, task: str, n_envs: int, use_async_envs: bool) -> gym.vector.VectorEnv:
        from gymnasium.vector import AutoresetMode

        # Pass max_episode_steps both to the env constructor (through the spec kwargs: gym.make's
        # own `max_episode_steps` argument never reaches the constructor) and to TimeLimit.
        base = gym.spec(self.gym_id)
        spec = dataclasses.replace(
            base,
            kwargs={**base.kwargs, **self.gym_kwargs_for(task)},
            max_episode_steps=self.max_steps_for(task),
        )
        env_fns = [EnvFactory(spec, self.disable_env_checker, self.outcome_log)] * n_envs
        if use_async_envs and n_envs > 1:
            with _forkserver_preloading(WORKER_IMPORTS):
                return gym.vector.AsyncVectorEnv(
                    env_fns, context="forkserver", autoreset_mode=AutoresetMode.SAME_STEP
                )
        return gym.vector.SyncVectorEnv(env_fns, autoreset_mode=AutoresetMode.SAME_STEP)


# What every async worker imports to build its env: LeRobot's env wrappers (`lerobot.envs.utils`,
# most of LeRobot's import time) and the env itself.
WORKER_IMPORTS = ("lerobot.envs.utils", "lerobot_env_endoscope.env")


@contextlib.contextmanager
def _forkserver_preloading(modules: tuple[str, ...]):
    """Let the forkserver, if this call starts it, import `modules` once, so that the workers fork
    with them loaded instead of each importing them again (docs/performance.md has the timings).
    The process's preload list is restored afterwards; a
    forkserver already running is left as it is (its workers import on their own, as before)."""
    import multiprocessing
    import multiprocessing.forkserver as forkserver

    # CPython keeps the list on its forkserver singleton; its default preloads __main__.
    before = list(getattr(getattr(forkserver, "_forkserver", None), "_preload_modules", ["__main__"]))
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([*before, *(m for m in modules if m not in before)])
    try:
        yield
    finally:
        ctx.set_forkserver_preload(before)


__all__ = [
    "EndoscopeEnvConfig",
    "NestPixels",
    "OutcomeLog",
    "GYM_ID",
    "VERSIONS",
    "IMAGE_KEY",
    "CAMERA",
    "ENV_FPS",
]  # wrappers re-exported
