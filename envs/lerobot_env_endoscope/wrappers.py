"""The wrappers `EndoscopeEnvConfig.create_envs` puts around each sub-env, and the picklable factory
that builds one (AsyncVectorEnv sends it to its forkserver workers).

Order inside a vector env: `gym.make` of the registered id (its TimeLimit), `OutcomeLog` (when
`--env.outcome_log` is set), `NestPixels` (LeRobot's camera layout), LeRobot's
`FreezeAfterEpisodeEnd`.
"""

from __future__ import annotations

import json

import gymnasium as gym

CAMERA = "endoscope"  # the one camera's name: observation.images.<CAMERA> in LeRobot


class NestPixels(gym.ObservationWrapper):
    """`pixels` (HxWx3) -> `pixels={"endoscope": HxWx3}`, LeRobot's multi-camera layout.

    `preprocess_observation` maps a flat `pixels` array to `observation.image`, and a dict to
    `observation.images.<camera>`; the dict gives the EndoMotion key `observation.images.endoscope`.
    A no-op when the env already returns the nested form.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        space = env.observation_space
        self._nest = not isinstance(space["pixels"], gym.spaces.Dict)
        if self._nest:
            self.observation_space = gym.spaces.Dict(
                {**space.spaces, "pixels": gym.spaces.Dict({CAMERA: space["pixels"]})}
            )

    def observation(self, observation: dict) -> dict:
        if not self._nest:
            return observation
        return {**observation, "pixels": {CAMERA: observation["pixels"]}}


class OutcomeLog(gym.Wrapper):
    """Appends one JSON line per finished episode to `path` (see `EndoscopeEnvConfig.outcome_log`).

    The line carries the seed of the reset that started the episode, so a reader can match it to
    lerobot-eval's episode order (`--seed` + k). One `write` of one line in append mode, so
    AsyncVectorEnv workers appending to the same file do not interleave within a line.
    """

    def __init__(self, env: gym.Env, path: str):
        super().__init__(env)
        self.path = path
        self._seed: int | None = None
        self._steps = 0
        self._tubes: list[str] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._seed, self._steps = seed, 0
        out = self.env.reset(seed=seed, options=options)
        self._tubes = [self.env.unwrapped.tip_tube()]
        return out

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        base = self.env.unwrapped
        tube = base.tip_tube()
        if tube != self._tubes[-1]:
            self._tubes.append(tube)
        if terminated or truncated:
            record = {
                "task": base.task,
                "seed": self._seed,
                "shift": base.shift,
                "roll_offset_deg": float(base.roll_offset_deg),
                "outcome": info["outcome"],
                "is_success": bool(info["is_success"]),
                "steps": self._steps,
                "phase": info.get("phase"),
                # where the target is ("lower" calyx, "distal" lesion, ...; the seed's draw or the reset option)
                "target": base.lumen.target_choice,
                # the target the instruction named: `target` unless the env's instruction_target is set
                "instruction_target": base.instruction_target or base.lumen.target_choice,
                # the tubes the tip was in, in order ("main", then a calyx, ...): a wrong branch shows
                "tubes": list(self._tubes),
            }
            with open(self.path, "a", encoding="utf-8") as f:
                f.write(json.dumps(record) + "\n")
        return obs, reward, terminated, truncated, info


class EnvFactory:
    """Picklable env constructor (AsyncVectorEnv sends it to forkserver workers)."""

    def __init__(
        self, spec: gym.envs.registration.EnvSpec, disable_env_checker: bool, outcome_log: str | None = None
    ):
        self.spec = spec
        self.disable_env_checker = disable_env_checker
        self.outcome_log = outcome_log

    def __call__(self) -> gym.Env:
        from lerobot.envs.utils import FreezeAfterEpisodeEnd

        env = gym.make(self.spec, disable_env_checker=self.disable_env_checker)
        if self.outcome_log is not None:
            env = OutcomeLog(env, self.outcome_log)
        return FreezeAfterEpisodeEnd(NestPixels(env))
