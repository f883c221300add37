"""endowam-label-agreement: how far the annotator's detector noise decides the action labels.

    endowam-label-agreement --episodes 3 --seed 7000 [--tasks ...] [--image-size 128] [--bins 5]

One JSON line per procedure: per-axis agreement of the 5-bin labels of the same expert recordings
annotated with two realistic noise draws, realistic vs noise-free, and noise-free twice
(lerobot_endowam.endomotion.label_agreement). Seeds 1000-1999 are the evaluation protocol's and
are refused.
"""

from __future__ import annotations

import argparse
import json

from .args import image_size, n_bins, non_negative_int, positive_int


def main(argv: list[str] | None = None) -> int:
    from lerobot_endowam.endomotion.label_agreement import agreement
    from lerobot_endowam.endomotion.labels import LabelRule
    from lerobot_endowam.endomotion.trajectory_plan import EVAL_SEEDS
    from lerobot_env_endoscope.procedures import PROCEDURES

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(PROCEDURES), choices=PROCEDURES, metavar="TASK")
    p.add_argument("--episodes", type=positive_int, default=3, help="expert recordings per procedure")
    p.add_argument("--seed", type=non_negative_int, default=7000, help="first env seed (not 1000-1999)")
    p.add_argument("--image-size", type=image_size, default=128)
    p.add_argument("--bins", type=n_bins, default=LabelRule.n_bins)
    args = p.parse_args(argv)
    seeds = list(range(args.seed, args.seed + args.episodes))
    if any(s in EVAL_SEEDS for s in seeds):
        p.error(f"--seed/--episodes reach the evaluation protocol's seeds {EVAL_SEEDS.start}-{EVAL_SEEDS.stop - 1}")
    for task in args.tasks:
        print(json.dumps(agreement(task, seeds, args.image_size, args.bins)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
