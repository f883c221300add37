"""endowam-env-bench: env steps per second (full step with its rendered frame), one process."""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from lerobot_env_endoscope.env import EndoscopeEnv
from lerobot_env_endoscope.procedures import PROCEDURES

from .args import image_size, positive_int


def bench(task: str, size: int, steps: int, seed: int = 0) -> tuple[float, float]:
    """(steps/s of env.step with its frame, ms per reset). Roll-only commands keep the episode
    running, so step cost is measured apart from the (much rarer) reset with its new lumen."""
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--sizes", type=image_size, nargs="+", default=[128, 224])
    p.add_argument("--steps", type=positive_int, default=1000)
    p.add_argument("--tasks", nargs="+", default=list(PROCEDURES), choices=PROCEDURES)
    args = p.parse_args(argv)
    rows, resets = {}, {}
    for s in args.sizes:
        for t in args.tasks:
            sps, reset_ms = bench(t, s, args.steps)
            rows[f"{t}@{s}"], resets[f"{t}@{s}"] = round(sps, 1), round(reset_ms, 1)
            print(f"{t + '@' + str(s):24s} {sps:8.1f} steps/s   reset {reset_ms:6.1f} ms")
    # This CPU is shared: the load average says how far to trust the numbers.
    print(json.dumps({"steps_per_s": rows, "reset_ms": resets, "loadavg_1min": round(os.getloadavg()[0], 2)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
