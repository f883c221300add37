"""Where the calyces are in the view when the privileged expert reaches the renal pelvis.

The instruction names a calyx ("upper", "middle", "lower"). Whether those words can mean a
direction in the view depends on how the camera is rolled when the calyces come into sight: the
scope bends only in the camera's up plane, so the expert rolls to turn, and the roll it has taken
since the start (`agent_pos`'s roll) adds to the start's own roll. For each episode this records, at
the first step of the localization phase, the roll since the start and each calyx's direction in
the image (degrees clockwise from straight up, towards the middle of the calyx).

    endowam-analyze calyx_view --seeds 3000 3024 --out results/analysis/calyx_view.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from lerobot_endowam.cli.args import non_negative_int


def image_direction_deg(position: np.ndarray, frame: np.ndarray, point: np.ndarray) -> float:
    """Direction of `point` in the image of a camera at `position` with `frame` (columns right, up,
    forward): 0 is straight up, 90 right, -90 left."""
    d = np.asarray(point, dtype=np.float64) - position
    return math.degrees(math.atan2(float(d @ frame[:, 0]), float(d @ frame[:, 1])))


def episode(env, seed: int) -> dict | None:
    """One expert episode: the roll since the start and each calyx's image direction at the first
    localization step (None if the episode never gets there)."""
    from lerobot_env_endoscope.expert import Expert

    obs, info = env.reset(seed=seed)
    expert = Expert(env, detours=True)
    calyces = {name: tube for name, tube in env.lumen.tubes.items() if name != "main"}
    while True:
        obs, _, terminated, truncated, info = env.step(expert.act())
        if info["phase"] == "localization":
            position, frame = env.scope.tip_pose()
            return {
                "seed": seed,
                "instruction_target": env.lumen.target_choice,
                "roll_since_start_deg": round(math.degrees(float(obs["agent_pos"][1])), 1),
                "calyx_direction_deg": {
                    name: round(image_direction_deg(position, frame, tube.points[len(tube.points) // 2]), 1)
                    for name, tube in calyces.items()
                },
            }
        if terminated or truncated:
            return None


def summary(rows: list[dict]) -> dict:
    rolls = np.abs([r["roll_since_start_deg"] for r in rows])
    return {
        "episodes": len(rows),
        "abs_roll_since_start_deg": {
            "median": float(np.median(rolls)),
            "min": float(rolls.min()),
            "max": float(rolls.max()),
        },
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="endowam-analyze calyx_view", description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", nargs=2, type=non_negative_int, default=(3000, 3024), metavar=("FIRST", "END"))
    p.add_argument("--image-size", type=int, default=64, help="frames are not read; a small size is faster")
    p.add_argument("--out", type=Path, help="write the episodes and the summary as JSON")
    args = p.parse_args(argv)
    first, end = args.seeds
    if end <= first:
        p.error(f"--seeds FIRST END needs END > FIRST, got {first} {end}")
    if first < 2000 and end > 1000:
        p.error("--seeds overlap the evaluation protocol's seeds 1000-1999; use development seeds (3000+)")
    from lerobot_env_endoscope.env import EndoscopeEnv

    env = EndoscopeEnv(task="ureteroscopy", image_size=args.image_size)
    try:
        rows = [r for r in (episode(env, s) for s in range(first, end)) if r is not None]
    finally:
        env.close()
    if not rows:
        p.error("no episode reached the localization phase")
    out = {"episodes": rows, "summary": summary(rows)}
    for r in rows:
        print(json.dumps(r))
    print(json.dumps(out["summary"]))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
