"""One frame per procedure for the nominal env and each zero-shot shift, as one PNG (docs/env_grid.png).

endowam-analyze env_grid [--out docs/env_grid.png] [--seed 1000] [--size 160]
"""

from __future__ import annotations

import argparse

import numpy as np
from PIL import Image, ImageDraw

from lerobot_env_endoscope.env import EndoscopeEnv
from lerobot_env_endoscope.expert import Expert
from lerobot_env_endoscope.procedures import PROCEDURES, SHIFTS


def frame_near_target(task: str, shift: str | None, seed: int, size: int) -> np.ndarray:
    """Run the expert until the target is in view (so target shifts show), return that frame."""
    env = EndoscopeEnv(task, image_size=size, shift=shift)
    env.reset(seed=seed)
    ex, best = Expert(env), env.render().copy()
    for _ in range(env.max_episode_steps):
        _, _, term, trunc, _ = env.step(ex.act())
        region = env.task_region()
        if region["phase"] == "localization" and region["visible"] and region["radius"] > 0.08:
            best = env.render().copy()
            break
        if term or trunc:
            break
    env.close()
    return best


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="endowam-analyze env_grid", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="docs/env_grid.png")
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--size", type=int, default=160)
    args = p.parse_args(argv)
    cols = [None, *SHIFTS]
    s, pad, head = args.size, 4, 18
    grid = Image.new("RGB", (len(cols) * (s + pad) + 110, len(PROCEDURES) * (s + pad) + head), "white")
    draw = ImageDraw.Draw(grid)
    for j, shift in enumerate(cols):
        draw.text((110 + j * (s + pad) + 4, 3), shift or "nominal", fill="black")
    for i, task in enumerate(PROCEDURES):
        draw.text((4, head + i * (s + pad) + s // 2), task, fill="black")
        for j, shift in enumerate(cols):
            img = Image.fromarray(frame_near_target(task, shift, args.seed, s))
            grid.paste(img, (110 + j * (s + pad), head + i * (s + pad)))
    grid.save(args.out)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
