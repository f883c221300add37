"""Closed-loop success of the labelling rule: the live annotator + rule drive the env.

    endowam-analyze rule_closed_loop --episodes 32 --seed 1000 [--tasks ...] [--bins 5] [--continuous]
        [--detector-noise off] [--gains ROLL BEND] [--no-wall-stop] [--map-policy CHECKPOINT]

One JSON line per procedure (success rate, outcomes, failures with their final phase). The default
seeds are the evaluation protocol's; choices are made on development seeds (3000+).

Is an EndoWAM checkpoint's region map precise enough to steer by? With `--map-policy` the rule
drives the env as in `endomotion.closed_loop`, with one change: wherever the annotator steers to a
region (the lumen, the instructed branch, the target), the region's centre comes from the
checkpoint's region map on the live frame (`grounding.map_centre`, the peak blob's centre) instead
of the annotation. Everything else the rule reads stays the annotator's (which region, its size and
distance, the track, the nearest wall), so the success rate says what the map's localisation costs
a controller that is the rule itself: if the rule cannot steer on the map, no action expert that
reads it can; if it can, what is missing is the expert's imitation of the rule. The map also says
which region it found: where it marks a look-alike, the centre is the look-alike's, as it would be
for the expert.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_endowam.cli.args import add_rule_options, n_bins, non_negative_int, positive_int, rule_options
from lerobot_endowam.endomotion.annotate import AnnotatorConfig
from lerobot_endowam.endomotion.closed_loop import LiveRule, annotated_command
from lerobot_endowam.endomotion.labels import LabelRule
from lerobot_env_endoscope.env import EndoscopeEnv

STEERED_KINDS = ("lumen", "target", "branch")  # the kinds whose command steers to the box's centre


def load_map_policy(path: str | Path) -> tuple[Any, Any]:
    """(EndoWAM policy in eval mode, its pre-processor) of a checkpoint with a region map head."""
    from lerobot_endowam.policies.loading import load_saved_policy

    policy, pre, _ = load_saved_policy(path)
    if getattr(policy.model, "region_map_head", None) is None:
        raise ValueError(
            f"{path} has no region map (an EndoWAM trained with lambda_region_map > 0 has one); "
            "--map-policy needs one"
        )
    return policy, pre


class MapCentre:
    """The checkpoint's region-map centre (x, y in image fractions) on one env observation, fed as
    lerobot-eval feeds it (`policies.loading.env_batch`, then the checkpoint's pre-processor)."""

    def __init__(self, policy: Any, pre: Any) -> None:
        self.policy, self.pre = policy, pre

    def __call__(self, obs: dict, task: str) -> np.ndarray:
        import torch

        from lerobot_endowam.policies.endowam.grounding import map_centre
        from lerobot_endowam.policies.loading import env_batch

        with torch.inference_mode():
            feats, _ = self.policy.features(self.pre(env_batch(obs, task)))
            with self.policy.precision():
                logits = self.policy.model.region_map_head.predict(feats).float()
        return map_centre(logits)[0].numpy().astype(np.float64)


class MapRule(LiveRule):
    """`LiveRule` steering to the region map's centre (module docstring). `errors` collects, on every
    frame where the annotator detected the region it steers to, the distance from the map's centre
    to the annotated one in view radii (the learning curve's `map_err`)."""

    def __init__(
        self,
        env: EndoscopeEnv,
        seed: int,
        rule: LabelRule | None = None,
        config: AnnotatorConfig = AnnotatorConfig(),
        *,
        centre: MapCentre,
    ) -> None:
        super().__init__(env, seed, rule, config)
        self.centre = centre
        self.errors: list[float] = []

    def __call__(self, obs: dict) -> np.ndarray:
        self.last = a = self.annotator.update(*self.env.scene.render_annotations())
        if a.tracked and a.kind in STEERED_KINDS:
            c = self.centre(obs, self.env.task_description)
            if a.detected:
                self.errors.append(float(2.0 * np.linalg.norm(c - a.obb[:2])))
            a = dataclasses.replace(a, obb=np.concatenate([c, a.obb[2:]]).astype(a.obb.dtype))
        return annotated_command(a, obs, self.rule)

    def episode_extras(self) -> dict:
        return {"centre_errors": self.errors}


def main(argv: list[str] | None = None) -> int:
    from lerobot_endowam.endomotion.annotate import DETECTOR_NOISE, annotator_config
    from lerobot_endowam.endomotion.closed_loop import LiveRule, evaluate
    from lerobot_endowam.endomotion.labels import LabelRule
    from lerobot_env_endoscope.procedures import PROCEDURES

    p = argparse.ArgumentParser(prog="endowam-analyze rule_closed_loop", description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", nargs="+", default=list(PROCEDURES), choices=PROCEDURES, metavar="TASK")
    p.add_argument("--episodes", type=positive_int, default=32)
    p.add_argument(
        "--seed", type=non_negative_int, default=1000, help="first episode seed (default: the protocol's)"
    )
    p.add_argument(
        "--bins", type=n_bins, default=LabelRule.n_bins, help="bins per axis the rule is executed as"
    )
    p.add_argument("--continuous", action="store_true", help="execute the continuous command, not its bins")
    p.add_argument(
        "--detector-noise",
        choices=sorted(DETECTOR_NOISE),
        default="realistic",
        help="the live annotator's detector errors (default realistic)",
    )
    p.add_argument(
        "--map-policy",
        metavar="CHECKPOINT",
        help="steer to this EndoWAM checkpoint's region-map centre (a pretrained_model dir with a map head)",
    )
    add_rule_options(p)
    args = p.parse_args(argv)
    options = rule_options(p, args)
    seeds = list(range(args.seed, args.seed + args.episodes))
    live_rule, extra = LiveRule, {}
    if args.map_policy:
        try:  # LeRobot's loader prints to stdout, which carries this command's JSON lines
            with contextlib.redirect_stdout(sys.stderr):
                centre = MapCentre(*load_map_policy(args.map_policy))
        except (FileNotFoundError, ValueError) as e:
            p.error(str(e))
        live_rule, extra = functools.partial(MapRule, centre=centre), {"map_policy": args.map_policy}
    for task in args.tasks:
        result = evaluate(
            task,
            seeds,
            args.bins,
            discrete=not args.continuous,
            config=annotator_config(args.detector_noise),
            rule_options=options,
            live_rule=live_rule,
            progress=bool(args.map_policy),
        )
        print(json.dumps({**result, **extra}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
