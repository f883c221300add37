"""The env's own speed: steps per second of a full step with its rendered frame, in one process
(`endowam-speed --env`)."""

from __future__ import annotations

import time

import numpy as np

from lerobot_env_endoscope.env import EndoscopeEnv


def bench(task: str, size: int, steps: int, seed: int = 0) -> tuple[float, float]:
    """(steps/s of env.step with its frame, ms per reset). Roll-only commands keep the episode
    running, so step cost is timed apart from the (much rarer) reset with its new lumen."""
    env = EndoscopeEnv(task, image_size=size, max_episode_steps=10**6)
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    n_resets = 5
    for k in range(n_resets):
        env.reset(seed=seed + k)
    reset_ms = (time.perf_counter() - t0) / n_resets * 1e3
    env.step(np.zeros(3, np.float32))  # first upload outside the timing
    t0 = time.perf_counter()
    for _ in range(steps):
        a = np.array([0.0, rng.uniform(-1, 1), 0.0], np.float32)
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset(seed=int(rng.integers(1 << 30)))
    dt = time.perf_counter() - t0
    env.close()
    return steps / dt, reset_ms
