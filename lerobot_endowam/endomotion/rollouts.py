"""Expert demonstrations with injected action noise, recorded as a camera would see them.

The privileged expert (lerobot_env_endoscope.expert) stands in for the paper's teleoperation.
`ActionNoise` perturbs some executed commands: a burst of a few steps during which a random
roll/bending offset is added and insertion pauses (an operator's slip; pausing keeps the slip from
driving the tip into the wall). The view drifts off-centre and the expert recovers, so the data
holds recoveries. The labels never come from the executed commands: they are derived from the
frames afterwards (annotate.py, labels.py), so they stay correct under the noise.

Recorded per frame, before the step's command: the frame, the segmentation and depth an
annotator could have (Scene.render_annotations), agent_pos and the env's phase.

On-policy data (DAgger, dagger.py): with a `driver` (a trained policy), each step executes the
driver's command, or with probability `beta` the expert's, and no noise bursts are added (the
driver is the perturbation). The labels still come from the frames afterwards, so the states the
policy itself visits (drifting toward a wall, passing a target by) get the rule's correction.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from lerobot_env_endoscope.env import PHASES, EndoscopeEnv
from lerobot_env_endoscope.expert import Expert


@dataclass(frozen=True)
class ActionNoise:
    burst_rate: float = 0.05  # chance per step that a perturbation starts
    burst_steps: tuple[int, int] = (3, 8)  # its length, inclusive
    magnitude: float = 0.8  # roll / bending offset drawn uniformly in [-magnitude, magnitude]

    def __post_init__(self):
        if not 0.0 <= self.burst_rate <= 1.0:
            raise ValueError(f"burst_rate must be in [0, 1], got {self.burst_rate}")


@dataclass
class Recording:
    """One expert rollout. Arrays are per frame (T frames: the observation before each step)."""

    task: str
    seed: int
    instruction: str
    outcome: str
    frames: np.ndarray  # (T, H, W, 3) uint8
    seg: np.ndarray  # (T, H, W) uint8 SEG_* classes
    depth: np.ndarray  # (T, H, W) float32 mm
    states: np.ndarray  # (T, 3) float32 agent_pos
    phases: np.ndarray  # (T,) int64 index into env.PHASES
    noisy: np.ndarray  # (T,) bool: the command executed after this frame was not the expert's own
    seconds: dict = field(default_factory=dict)  # "simulation", "annotation" (rendering its inputs)

    def __len__(self) -> int:
        return len(self.frames)


class Driver(Protocol):
    """A controller that drives the recording instead of the expert (a saved policy or probe, made by
    the command that runs the build: dagger.DriverSpec)."""

    def reset(self) -> None:
        """Start a new episode (clear any action queue)."""

    def __call__(self, obs: dict, task: str) -> np.ndarray:
        """The env's observation and task description -> a command in [-1, 1]^3."""


def record(
    env: EndoscopeEnv,
    seed: int,
    noise: ActionNoise = ActionNoise(),
    driver: Driver | None = None,
    beta: float = 0.0,
    target: str | None = None,
) -> Recording:
    """Run the noisy expert (or, with `driver`, the driver mixed with the expert at rate `beta`) for
    one episode (env at its configured roll) and record it. `target`: the seed's lumen with the
    target placed there instead (the env's reset option)."""
    if not 0.0 <= beta <= 1.0:
        raise ValueError(
            f"beta (the chance per step of executing the expert's command) must be in [0, 1], got {beta}"
        )
    rng = np.random.default_rng([seed, 0x5E1F])  # noise stream apart from the env's own seed use
    t0 = time.perf_counter()
    obs, info = env.reset(seed=seed, options=None if target is None else {"target": target})
    expert = Expert(env)
    if driver is not None:
        driver.reset()
    frames, segs, depths, states, phases, noisy = [], [], [], [], [], []
    sim = 0.0
    ann = 0.0
    left, offset = 0, np.zeros(3)
    sim += time.perf_counter() - t0
    while True:
        t1 = time.perf_counter()
        seg, depth = env.scene.render_annotations()
        ann += time.perf_counter() - t1
        t1 = time.perf_counter()
        frames.append(obs["pixels"])
        segs.append(seg)
        depths.append(depth.astype(np.float32))
        states.append(obs["agent_pos"].astype(np.float32))
        phases.append(PHASES.index(info["phase"]))
        cmd = expert.act().astype(np.float64)  # every step: the expert keeps its own plan in sync
        if driver is not None:
            driven = rng.random() >= beta
            noisy.append(driven)
            if driven:
                cmd = np.asarray(driver(obs, env.task_description), dtype=np.float64)
        else:
            if left == 0 and rng.random() < noise.burst_rate:
                left = int(rng.integers(noise.burst_steps[0], noise.burst_steps[1], endpoint=True))
                offset = np.array([0.0, *rng.uniform(-noise.magnitude, noise.magnitude, 2)])
            noisy.append(left > 0)
            if left > 0:
                left -= 1
                cmd = cmd + offset
                cmd[0] = min(cmd[0], 0.0)
        obs, _, term, trunc, info = env.step(np.clip(cmd, -1.0, 1.0).astype(np.float32))
        sim += time.perf_counter() - t1
        if term or trunc:
            break
    return Recording(
        task=env.task,
        seed=seed,
        instruction=env.task_description,
        outcome=info["outcome"],
        frames=np.stack(frames),
        seg=np.stack(segs),
        depth=np.stack(depths),
        states=np.stack(states),
        phases=np.asarray(phases, dtype=np.int64),
        noisy=np.asarray(noisy),
        seconds={"simulation": sim, "annotation": ann},
    )
