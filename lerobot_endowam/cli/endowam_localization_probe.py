"""`endowam-localization-probe`: a checkpoint's held-out accuracy and box error per phase and annotator
region, and a probe of how well its box head's boxes predict the labels.

    endowam-localization-probe --checkpoint checkpoints/endowam_small --heldout outputs/recipe_clean/heldout \
        --train outputs/recipe_clean/endomotion [--out results/localization_probe.json]

Prints a Markdown table (see lerobot_endowam/benchmark/localization_probe.py for what each column
is); re-records the held-out build's trajectories to recover each frame's region (about a minute).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_endowam.cli.args import positive_int


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True, help="an EndoWAM pretrained_model with a box head")
    p.add_argument("--heldout", type=Path, required=True, help="held-out EndoMotion build (re-recorded for regions)")
    p.add_argument("--train", type=Path, required=True, help="the training build (the probe's training frames)")
    p.add_argument("--train-samples", type=positive_int, default=6000)
    p.add_argument("--heldout-samples", type=positive_int, default=4000)
    p.add_argument("--epochs", type=positive_int, default=100, help="probe MLP epochs")
    p.add_argument("--out", type=Path, help="also write the result as JSON here")
    args = p.parse_args(argv)
    if not (args.checkpoint / "model.safetensors").is_file():
        p.error(f"--checkpoint {args.checkpoint} is not a pretrained_model folder (no model.safetensors)")
    for name in ("heldout", "train"):
        if not (getattr(args, name) / "meta" / "info.json").is_file():
            p.error(f"--{name} {getattr(args, name)} is not a LeRobotDataset (no meta/info.json)")
    from lerobot_endowam.benchmark.localization_probe import print_table, probe

    try:
        result = probe(args.checkpoint, args.heldout, args.train, args.train_samples, args.heldout_samples,
                       args.epochs)
    except ValueError as e:
        p.error(str(e))
    print_table(result)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
