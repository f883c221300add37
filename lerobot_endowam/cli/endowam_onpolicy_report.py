"""`endowam-onpolicy-report`: why a saved policy misses its target, from its own rollouts.

    endowam-onpolicy-report --checkpoint DIR --out results/onpolicy/NAME.json [--episodes 8] [--seed 3000] [--oracle-axes roll]

DIR is a pretrained_model folder, or a frame CNN saved by `endowam-pixel-probe --save-net`.

Rolls the policy out on development seeds (3000+; the evaluation protocol's 1000-1999 are refused),
labels each frame it visits with the annotator + rule that label EndoMotion, and writes <out>.json
and <out>.md: per procedure and phase how often the policy's bins agree with the rule's (exact, or
on the wrong side of hold), and each episode's closest approach to the target (distance, image
offset, steps within reach and centred). See lerobot_endowam/benchmark/onpolicy.py.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from lerobot_endowam.cli.args import add_rule_options, image_size, positive_int, rule_options


def main(argv: list[str] | None = None) -> int:
    from lerobot_endowam.endomotion.annotate import DETECTOR_NOISE
    from lerobot_env_endoscope.procedures import PROCEDURES
    from lerobot_env_endoscope.steering import AXES

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model folder (config + model.safetensors) or a saved pixel probe file")
    p.add_argument("--out", type=Path, required=True, help="writes <out> (JSON) and <out> with .md (tables)")
    p.add_argument("--tasks", nargs="+", default=list(PROCEDURES), choices=PROCEDURES, metavar="TASK")
    p.add_argument("--episodes", type=positive_int, default=8, help="rollouts per procedure")
    p.add_argument("--seed", type=int, default=3000, help="first development seed (3000+)")
    p.add_argument("--detector-noise", choices=sorted(DETECTOR_NOISE), default="realistic",
                   help="the observing annotator's detector errors (default realistic, as endowam-rule-closed-loop)")
    p.add_argument("--image-size", type=image_size, default=128, help="the env's render size (the registered env's 128)")
    p.add_argument("--max-episode-steps", type=positive_int, default=None,
                   help="cut each episode short (a timeout) for a quick look; default the procedure's limit")
    p.add_argument("--oracle-axes", nargs="+", default=[], choices=AXES, metavar="AXIS",
                   help="the rule drives these axes instead of the policy (insertion, roll, bending): which "
                        "axis's errors cost the episodes; the policy's own bins are still the ones compared")
    add_rule_options(p)  # the rule that observes (and drives --oracle-axes): the one the policy's labels came from
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    options = rule_options(p, args)
    if args.out.suffix != ".json":
        p.error(f"--out must name a .json file, got {args.out}")
    if not (args.checkpoint.is_file() or (args.checkpoint / "model.safetensors").is_file()):
        p.error(f"--checkpoint {args.checkpoint} holds no model.safetensors (a pretrained_model folder) "
                "and is no file (a frame CNN saved by endowam-pixel-probe --save-net)")
    from lerobot_endowam.benchmark.onpolicy import check_dev_seeds, markdown, report, write
    from lerobot_endowam.endomotion.annotate import annotator_config

    try:
        check_dev_seeds(args.seed, args.episodes)
    except ValueError as e:
        p.error(str(e))
    # The report names the checkpoint as given, relative to here when it lies below (no machine paths).
    ckpt = Path(os.path.relpath(args.checkpoint)) if args.checkpoint.is_absolute() else args.checkpoint
    try:
        rep = report(ckpt, tuple(args.tasks), args.episodes, args.seed, annotator_config(args.detector_noise),
                     args.image_size, args.max_episode_steps, progress=not args.no_progress,
                     oracle_axes=tuple(args.oracle_axes), rule_options=options)
    except ValueError as e:  # a file that is no saved probe, or one of another image size
        p.error(str(e))
    rep["detector_noise"] = args.detector_noise
    write(rep, args.out)
    print(markdown(rep), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
