"""endowam-expert: run the privileged scripted expert and report its success (last line JSON)."""

from __future__ import annotations

import argparse
import collections
import json
import sys

from tqdm import tqdm

from lerobot_env_endoscope.env import OUTCOMES, EndoscopeEnv
from lerobot_env_endoscope.expert import run_episode
from lerobot_env_endoscope.procedures import PROCEDURES, SHIFTS

from .args import image_size, non_negative_int, positive_int


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--task", required=True, choices=PROCEDURES)
    p.add_argument("--episodes", type=positive_int, default=32)
    p.add_argument(
        "--seed",
        type=non_negative_int,
        default=1000,
        help="first episode seed (viewpoint protocol: seed mod 32)",
    )
    p.add_argument(
        "--shift",
        default="none",
        choices=["none", *SHIFTS],
        help="a zero-shot shift of the env's appearance (default: none, the nominal env)",
    )
    p.add_argument("--image-size", type=image_size, default=128)
    p.add_argument(
        "--env-version",
        choices=("v0", "v1"),
        default="v0",
        help="v0: every start at a random roll (default); v1: the canonical viewpoint",
    )
    p.add_argument("--video", default=None, help="write the rollouts as one mp4")
    args = p.parse_args(argv)
    args.shift = None if args.shift == "none" else args.shift  # the env's and the summary's nominal
    viewpoint = "canonical" if args.env_version == "v1" else "random"
    env = EndoscopeEnv(args.task, image_size=args.image_size, shift=args.shift, viewpoint=viewpoint)
    frames: list | None = [] if args.video else None
    results = []
    for ep in tqdm(range(args.episodes), desc=f"expert {args.task}", file=sys.stderr):
        results.append(run_episode(env, args.seed + ep, frames))
    env.close()
    if args.video:
        from .video import write_mp4

        write_mp4(args.video, frames, fps=EndoscopeEnv.metadata["render_fps"])
    counts = collections.Counter(r["outcome"] for r in results)
    summary = {
        "task": args.task,
        "shift": args.shift,
        "episodes": args.episodes,
        "seed": args.seed,
        "success_rate": counts["success"] / args.episodes,
        "outcomes": {k: counts.get(k, 0) for k in OUTCOMES if k != "running"},
        "mean_steps": sum(r["steps"] for r in results) / args.episodes,
        "env_version": args.env_version,
        "detours": True,  # run_episode's reference expert (stall detours); results without it are older
        "video": args.video,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
