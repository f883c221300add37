"""Closed-loop success of the labelling rule: the live annotator + rule drive the env.

    endowam-analyze rule_closed_loop --episodes 32 --seed 1000 [--tasks ...] [--bins 5] [--continuous]
        [--detector-noise off] [--gains ROLL BEND] [--no-wall-stop] [--map-policy CHECKPOINT]
        [--detector lumen-pixel | perception-net --detector-model FILE | grounding-dino --detector-model DIR]
        [--out results/annotation/closed_loop.json]

One JSON line per procedure (success rate, outcomes, failures with their final phase, the share of
steps without a live track and coasting). The default seeds are the evaluation protocol's; choices
are made on development seeds (3000+). `--out` adds the run to a JSON file of runs (keyed by what
steered: "privileged", or the detector's name; a rerun of the same replaces its entry) and writes
its Markdown table beside it (`endomotion.compare.closed_loop_table`).

Steering on pixels alone: by default the annotator reads the env's rendered segmentation and depth
(privileged, with the simulated detector's noise). With `--detector NAME` each step's RGB frame goes
to one of `endowam-annotate`'s pixel detectors (endomotion/detectors/, the same interface and
options), its detections to the live annotator's tracks (`Annotator.update_detections`) and their
choice to the rule; the renders are never read and the simulated noise is unused (the detector's
errors are the noise). This is the labelling rule's closed-loop success on the detections
`endowam-annotate` makes of recorded video (tracked causally here, smoothed there).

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
from lerobot_endowam.endomotion.annotate import AnnotatorConfig, procedure_args
from lerobot_endowam.endomotion.closed_loop import LiveRule, annotated_command
from lerobot_endowam.endomotion.detectors import EpisodeView, RegionDetector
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


class DetectorRule(LiveRule):
    """`LiveRule` on what `detector` finds in the live RGB frame (module docstring): the frame and the
    scope's state (for a net that reads the insertion) as a one-frame episode, its detections to the
    annotator's tracks; a frame without detections lets the tracks coast, then lose them."""

    def __init__(
        self,
        env: EndoscopeEnv,
        seed: int,
        rule: LabelRule | None = None,
        config: AnnotatorConfig = AnnotatorConfig(),
        *,
        detector: RegionDetector,
    ) -> None:
        if detector.needs_renders:
            raise ValueError(
                f"the {detector.name} detector reads the renders: the closed loop on pixels needs a pixel detector"
            )
        super().__init__(env, seed, rule, config)
        self.detector, self.seed = detector, seed
        self.branch = procedure_args(env.task)["branch"]

    def __call__(self, obs: dict) -> np.ndarray:
        view = EpisodeView(
            frames=obs["pixels"][None],
            instruction=self.env.task_description,
            task=self.env.task,
            seed=self.seed,
            states=np.asarray(obs["agent_pos"], dtype=np.float32)[None],
        )
        frames = self.detector.detect(view, self.branch)
        if len(frames) != 1:
            raise ValueError(f"the {self.detector.name} detector gave {len(frames)} detections for one frame")
        self.last = self.annotator.update_detections(frames[0])
        return annotated_command(self.last, obs, self.rule)


def read_runs(path: Path) -> dict:
    """The runs in `--out`'s file ({} where there is none yet); ValueError where it is not one."""
    path = Path(path)
    if path.suffix != ".json":
        raise ValueError(f"--out {path}: a .json file (its table goes beside it as .md)")
    if not path.exists():
        return {}
    try:
        runs = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"--out {path} exists and is not a JSON file of runs ({e})") from None
    if not isinstance(runs, dict) or not all(
        isinstance(r, dict) and "procedures" in r for r in runs.values()
    ):
        raise ValueError(f"--out {path} exists and is not a file of rule_closed_loop runs")
    return runs


def add_run(path: Path, name: str, run: dict) -> dict:
    """`run` under `name` in the JSON file of runs at `path` (created, or its entry of that name
    replaced), with the Markdown table of all its runs beside it (.md). Returns all the runs."""
    from lerobot_endowam.endomotion.compare import closed_loop_table

    path = Path(path)
    runs = read_runs(path)
    runs[name] = run
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(runs, indent=1) + "\n")
    path.with_suffix(".md").write_text(closed_loop_table(runs) + "\n")
    return runs


def run_name(args: argparse.Namespace) -> str:
    """A run's key in `--out`'s file: what steered the rule, then each setting off its default."""
    parts = [args.detector or "privileged"]
    if args.detector_noise not in (None, "realistic"):
        parts.append(f"noise {args.detector_noise}")
    if args.map_policy:
        parts.append(f"map {Path(args.map_policy).name}")
    if args.gains:
        parts.append(f"gains {args.gains[0]:g} {args.gains[1]:g}")
    if args.no_wall_stop:
        parts.append("no wall stop")
    if args.continuous:
        parts.append("continuous")
    elif args.bins != LabelRule.n_bins:
        parts.append(f"{args.bins} bins")
    if getattr(args, "shift", "none") != "none":
        parts.append(f"shift {args.shift}")
    if getattr(args, "env_version", "v0") != "v0":
        parts.append(args.env_version)
    return ", ".join(parts)


def main(argv: list[str] | None = None) -> int:
    from lerobot_endowam.cli.endowam_annotate import _add_detector_options, detector_of
    from lerobot_endowam.endomotion.annotate import DETECTOR_NOISE, annotator_config
    from lerobot_endowam.endomotion.closed_loop import LiveRule, evaluate
    from lerobot_endowam.endomotion.labels import LabelRule
    from lerobot_env_endoscope.procedures import PROCEDURES, SHIFTS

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
        "--shift",
        choices=("none", *SHIFTS),
        default="none",
        help="a zero-shot shift of the env (default none)",
    )
    p.add_argument(
        "--env-version",
        choices=("v0", "v1"),
        default="v0",
        help="v0: every start at a random roll (default); v1: the canonical viewpoint",
    )
    p.add_argument(
        "--detector-noise",
        choices=sorted(DETECTOR_NOISE),
        default=None,
        help="the privileged annotator's simulated detector errors (default realistic)",
    )
    p.add_argument(
        "--map-policy",
        metavar="CHECKPOINT",
        help="steer to this EndoWAM checkpoint's region-map centre (a pretrained_model dir with a map head)",
    )
    _add_detector_options(p, default=None)  # endowam-annotate's --detector and its options
    p._option_string_actions["--detector"].help += "; default: none, the privileged annotator on the renders"
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="JSON",
        help="add this run to a JSON file of runs and write their Markdown table beside it (.md)",
    )
    add_rule_options(p)
    args = p.parse_args(argv)
    options = rule_options(p, args)
    seeds = list(range(args.seed, args.seed + args.episodes))
    if args.out is not None:
        try:
            read_runs(args.out)
        except ValueError as e:
            p.error(str(e))
    live_rule, extra = LiveRule, {}
    steered_by: dict = {"name": "privileged", "noise": args.detector_noise or "realistic"}
    if args.detector is not None:
        if args.detector_noise is not None:
            p.error(
                "--detector-noise is the privileged annotator's; with --detector the detector's errors are the noise"
            )
        if args.map_policy:
            p.error("--map-policy steers the privileged annotator's rule; drop --detector")
        try:
            detector = detector_of(args)
        except ValueError as e:
            p.error(str(e))
        live_rule, steered_by = functools.partial(DetectorRule, detector=detector), detector.plan()
        extra = {"detector": args.detector}
    elif args.detector_model:
        p.error("--detector-model is read by --detector grounding-dino or perception-net")
    if args.map_policy:
        try:  # LeRobot's loader prints to stdout, which carries this command's JSON lines
            with contextlib.redirect_stdout(sys.stderr):
                centre = MapCentre(*load_map_policy(args.map_policy))
        except (FileNotFoundError, ValueError) as e:
            p.error(str(e))
        live_rule, extra = functools.partial(MapRule, centre=centre), {"map_policy": args.map_policy}
        steered_by = {**steered_by, "map_policy": Path(args.map_policy).name}
    results = {}
    for task in args.tasks:
        result = evaluate(
            task,
            seeds,
            args.bins,
            discrete=not args.continuous,
            config=annotator_config(args.detector_noise or "realistic"),
            rule_options=options,
            live_rule=live_rule,
            progress=bool(args.map_policy or args.detector),
            shift=None if args.shift == "none" else args.shift,
            viewpoint="canonical" if args.env_version == "v1" else "random",
        )
        print(json.dumps({**result, **extra}), flush=True)
        results[task] = result
    if args.out is not None:
        run = {"steered_by": steered_by, "seeds": [args.seed, args.episodes], "procedures": results}
        add_run(args.out, run_name(args), run)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
