"""How much of a label is the frame, and how much the annotator's noise draw.

One expert recording is annotated twice with the realistic detector (two noise seeds) and once
noise-free; the share of frames whose 5-bin label agrees, per axis, bounds the per-frame accuracy
any policy can reach on labels of that annotator (a policy sees the frame, not the noise draw).

    endowam-analyze label_agreement --episodes 3 --seed 7000 [--tasks ...] [--image-size 128] [--bins 5]

One JSON line per procedure: per-axis agreement of the labels of the same expert recordings annotated
with two realistic noise draws, realistic vs noise-free, and noise-free twice. Seeds 1000-1999 are
the evaluation protocol's and are refused.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from lerobot_endowam.cli.args import image_size, n_bins, non_negative_int, positive_int
from lerobot_env_endoscope.env import EndoscopeEnv

from ..endomotion.annotate import annotator_config
from ..endomotion.episodes import annotate, roll_labels
from ..endomotion.labels import LabelRule
from ..endomotion.rollouts import ActionNoise, Recording, record

AXES = ("insertion", "roll", "bending")


def labels_of(
    rec: Recording, detector_noise: str, noise_seed: int, rule: LabelRule
) -> tuple[np.ndarray, np.ndarray]:
    """(T, 3) bins and (T,) validity of one annotation of a recording, as the builder labels it."""
    _, labels = roll_labels(
        rec, annotate(rec, annotator_config(detector_noise), stream=noise_seed), 0.0, rule
    )
    return labels.bins, labels.valid[:, 0] > 0


def agreement(task: str, seeds: list[int], image_size: int = 128, n_bins: int | None = None) -> dict:
    """Per-axis share of frames (valid in both) whose bins agree: two realistic draws, realistic vs
    noise-free, and two noise-free annotations (1.0 when the noise-free labels are a function of
    the recording)."""
    rule = LabelRule.for_task(task, n_bins)
    env = EndoscopeEnv(task, image_size=image_size, roll_offset_deg=0.0)
    pairs = {"realistic_vs_realistic": [], "realistic_vs_off": [], "off_vs_off": []}
    frames = 0
    try:
        for seed in seeds:
            rec = record(env, seed, ActionNoise())
            frames += len(rec)
            draws = {
                name: labels_of(rec, noise, k, rule)
                for name, noise, k in (
                    ("a", "realistic", 1),
                    ("b", "realistic", 2),
                    ("o1", "off", 3),
                    ("o2", "off", 4),
                )
            }
            for pair, (x, y) in zip(pairs, (("a", "b"), ("a", "o1"), ("o1", "o2")), strict=True):
                (bx, vx), (by, vy) = draws[x], draws[y]
                both = vx & vy
                pairs[pair].append(bx[both] == by[both])
    finally:
        env.close()
    out = {"task": task, "seeds": seeds, "frames": frames, "bins": rule.n_bins}
    for pair, hits in pairs.items():
        hits = np.concatenate(hits)
        out[pair] = {a: round(float(hits[:, i].mean()), 4) if len(hits) else None for i, a in enumerate(AXES)}
    return out


def main(argv: list[str] | None = None) -> int:
    from lerobot_endowam.endomotion.labels import LabelRule
    from lerobot_endowam.endomotion.trajectory_plan import EVAL_SEEDS
    from lerobot_env_endoscope.procedures import PROCEDURES

    p = argparse.ArgumentParser(prog="endowam-analyze label_agreement", description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(PROCEDURES), choices=PROCEDURES, metavar="TASK")
    p.add_argument("--episodes", type=positive_int, default=3, help="expert recordings per procedure")
    p.add_argument("--seed", type=non_negative_int, default=7000, help="first env seed (not 1000-1999)")
    p.add_argument("--image-size", type=image_size, default=128)
    p.add_argument("--bins", type=n_bins, default=LabelRule.n_bins)
    args = p.parse_args(argv)
    seeds = list(range(args.seed, args.seed + args.episodes))
    if any(s in EVAL_SEEDS for s in seeds):
        p.error(
            f"--seed/--episodes reach the evaluation protocol's seeds {EVAL_SEEDS.start}-{EVAL_SEEDS.stop - 1}"
        )
    for task in args.tasks:
        print(json.dumps(agreement(task, seeds, args.image_size, args.bins)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
