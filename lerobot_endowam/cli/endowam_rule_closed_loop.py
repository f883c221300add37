"""endowam-rule-closed-loop: closed-loop success of the labelling rule (annotator + rule drive the env).

    endowam-rule-closed-loop --episodes 32 --seed 1000 [--tasks ...] [--bins 5] [--continuous] [--detector-noise off]
        [--gains ROLL BEND] [--no-wall-stop] [--map-policy CHECKPOINT]

With --map-policy, the rule steers to the centre of an EndoWAM checkpoint's region map instead of
the annotated region's (benchmark/map_rule.py): is the map precise enough to steer by?

One JSON line per procedure (success rate, outcomes, failures with their final phase). The default
seeds are the evaluation protocol's; choices are made on development seeds (3000+).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import sys

from .args import add_rule_options, n_bins, non_negative_int, positive_int, rule_options


def main(argv: list[str] | None = None) -> int:
    from lerobot_endowam.endomotion.annotate import DETECTOR_NOISE, annotator_config
    from lerobot_endowam.endomotion.closed_loop import LiveRule, evaluate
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
    p.add_argument("--map-policy", metavar="CHECKPOINT",
                   help="steer to this EndoWAM checkpoint's region-map centre (a pretrained_model dir with a map head)")
    add_rule_options(p)
    args = p.parse_args(argv)
    options = rule_options(p, args)
    seeds = list(range(args.seed, args.seed + args.episodes))
    live_rule, extra = LiveRule, {}
    if args.map_policy:
        from lerobot_endowam.benchmark.map_rule import MapCentre, MapRule, load_map_policy

        try:  # LeRobot's loader prints to stdout, which carries this command's JSON lines
            with contextlib.redirect_stdout(sys.stderr):
                centre = MapCentre(*load_map_policy(args.map_policy))
        except (FileNotFoundError, ValueError) as e:
            p.error(str(e))
        live_rule, extra = functools.partial(MapRule, centre=centre), {"map_policy": args.map_policy}
    for task in args.tasks:
        result = evaluate(task, seeds, args.bins, discrete=not args.continuous, config=annotator_config(args.detector_noise),
                          rule_options=options, live_rule=live_rule, progress=bool(args.map_policy))
        print(json.dumps({**result, **extra}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
