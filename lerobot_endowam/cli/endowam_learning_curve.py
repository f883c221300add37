"""`endowam-learning-curve`: offline accuracy and closed-loop success of every checkpoint of a run.

    endowam-learning-curve --train-dir outputs/recipe/train --heldout outputs/recipe/heldout \
        --out results/learning_curve [--episodes 8] [--seed 3000]

Writes results/learning_curve.json (cached per checkpoint: a rerun evaluates only new ones) and
results/learning_curve.png. Closed-loop seeds must be development seeds (3000+ by default); the
evaluation protocol's 1000-1999 are refused.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lerobot_endowam.cli.args import positive_int


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--train-dir", type=Path, required=True, help="a lerobot-train --output_dir")
    p.add_argument(
        "--heldout", type=Path, required=True, help="an EndoMotion build from seeds not trained on"
    )
    p.add_argument(
        "--out", type=Path, default=Path("results/learning_curve"), help="writes <out>.json and <out>.png"
    )
    p.add_argument(
        "--work-dir",
        type=Path,
        default=Path("outputs/learning_curve"),
        help="lerobot-eval folders, videos and logs (not results)",
    )
    p.add_argument(
        "--label", default="endowam", help="the run's key in the JSON (several runs share one file)"
    )
    p.add_argument("--episodes", type=positive_int, default=8, help="closed-loop episodes per procedure")
    p.add_argument("--seed", type=int, default=3000, help="first development seed (3000+)")
    p.add_argument(
        "--max-samples", type=positive_int, default=1024, help="held-out frames for the offline accuracy"
    )
    p.add_argument(
        "--step-offset",
        type=int,
        default=0,
        help="steps the run started from (a fine-tune such as DAgger continues the curve there)",
    )
    p.add_argument(
        "--env-version",
        choices=("v0", "v1"),
        default="v0",
        help="the env the dev-seed episodes run in (v1: the canonical viewpoint)",
    )
    p.add_argument(
        "--refresh-offline",
        action="store_true",
        help="recompute the offline accuracy of checkpoints already in the JSON (same weights), keeping "
        "their closed-loop results",
    )
    args = p.parse_args(argv)
    if args.step_offset < 0:
        p.error(f"--step-offset must be >= 0, got {args.step_offset}")
    if args.seed < 2000 and args.seed + args.episodes > 1000:
        p.error(
            f"--seed {args.seed}: seeds 1000-1999 are the evaluation protocol's; use development seeds (3000+)"
        )
    if not (args.heldout / "meta" / "info.json").is_file():
        p.error(f"--heldout {args.heldout} is not a LeRobotDataset (no meta/info.json)")
    from lerobot_endowam.benchmark.learning_curve import checkpoints, curve

    try:
        checkpoints(args.train_dir)
    except FileNotFoundError as e:
        p.error(str(e))
    try:
        result = curve(
            args.train_dir,
            args.heldout,
            args.out,
            args.episodes,
            args.seed,
            args.max_samples,
            args.label,
            args.work_dir,
            args.step_offset,
            args.refresh_offline,
            args.env_version,
        )
    except ValueError as e:
        p.error(str(e))
    for label, run in result.items():
        for step in sorted(run["checkpoints"], key=int):
            r = run["checkpoints"][step]
            o, c = r["offline"], r["closed_loop"]
            rates = " ".join(f"{t} {100 * v:5.1f}" for t, v in c["success_rate"].items())
            print(
                f"{label:10s} step {int(step):6d}  acc ins/roll/bend {o['acc_insertion']:.3f} {o['acc_roll']:.3f} "
                f"{o['acc_bending']:.3f}  dev success {rates}  avg {100 * c['average']:5.1f}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
