"""endowam-rule-closed-loop: closed-loop success of the labelling rule (annotator + rule drive the env).

    endowam-rule-closed-loop --episodes 32 --seed 1000 [--tasks ...] [--bins 5] [--continuous] [--detector-noise off]
        [--gains ROLL BEND] [--no-wall-stop]

One JSON line per procedure (success rate, outcomes, failures with their final phase). The default
seeds are the evaluation protocol's; choices are made on development seeds (3000+).
"""

from __future__ import annotations

import argparse
import json

from .args import add_rule_options, n_bins, non_negative_int, positive_int, rule_options


def main(argv: list[str] | None = None) -> int:
    from lerobot_endowam.endomotion.annotate import DETECTOR_NOISE, annotator_config
    from lerobot_endowam.endomotion.closed_loop import evaluate
    from lerobot_endowam.endomotion.labels import LabelRule
    from lerobot_env_endoscope.procedures import PROCEDURES

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(PROCEDURES), choices=PROCEDURES, metavar="TASK")
    p.add_argument("--episodes", type=positive_int, default=32)
    p.add_argument("--seed", type=non_negative_int, default=1000, help="first episode seed (default: the protocol's)")
    p.add_argument("--bins", type=n_bins, default=LabelRule.n_bins, help="bins per axis the rule is executed as")
    p.add_argument("--continuous", action="store_true", help="execute the continuous command, not its bins")
    p.add_argument("--detector-noise", choices=sorted(DETECTOR_NOISE), default="realistic",
                   help="the live annotator's detector errors (default realistic)")
    add_rule_options(p)
    args = p.parse_args(argv)
    options = rule_options(p, args)
    seeds = list(range(args.seed, args.seed + args.episodes))
    for task in args.tasks:
        print(json.dumps(evaluate(task, seeds, args.bins, discrete=not args.continuous,
                                    config=annotator_config(args.detector_noise), rule_options=options)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
