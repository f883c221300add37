"""endowam-build-dataset: build EndoMotion (LeRobotDataset v3) from noisy expert rollouts in the env.

    endowam-build-dataset --root DIR --repo-id ID --episodes-per-task N --seed S [--tasks ...]
        [--rolls 8] [--num-workers W] [--shard I/N] [--push-to-hub] [--image-size 128] [--bins 5]
        [--detector-noise realistic|off] [--every-target]
    endowam-build-dataset --benchmark        # the demo's size in a temporary folder, timed
    endowam-build-dataset --root DIR --repo-id ID --episodes-per-task N --seed S \
        --driver-policy CKPT [--driver-beta 0.5] [--base-dataset ROOT] [--driver-option use_amp=false]   # DAgger (endomotion/dagger.py)

Resumable: rerun the same command after an interruption (Ctrl-C says so and exits with 130). Env seeds 1000-1999 belong to the
evaluation protocol and are refused (see lerobot_endowam.endomotion.trajectory_plan). The per-procedure table
goes to stdout; the last stdout line is one JSON object (episodes, frames, frames_per_s, root,
per-stage frames/s, ...).
"""

from __future__ import annotations

import argparse
import functools
import json
import shlex
import shutil
import sys
import tempfile
from pathlib import Path

from .args import add_rule_options, policy_option, rule_options

INTERRUPTED = 130  # the shell's exit status of a command stopped by Ctrl-C (128 + SIGINT)


def driver_spec(path: Path, image_size: int, options: tuple[str, ...] = ()):
    """The `dagger.DriverSpec` of a DAgger build's --driver-policy: a saved pixel probe (one file,
    from `endowam-analyze pixel_probe --save-net`) or a LeRobot pretrained_model folder, loaded and
    checked here, before any rollout (the builder never loads a policy). Raises ValueError."""
    from lerobot_endowam.endomotion.dagger import DriverSpec
    from lerobot_endowam.endomotion.fingerprint import file_digest

    if path.is_file():
        if options:
            raise ValueError(
                f"{path} is a pixel probe, which has no policy config for the options {list(options)}"
            )
        from lerobot_endowam.analysis.pixel_probe import load_probe, probe_driver, require_current_frame

        net = load_probe(path)
        if net.image_size != image_size:
            raise ValueError(
                f"the probe {path} reads {net.image_size} px frames, the build renders {image_size}; "
                f"build with --image-size {net.image_size}"
            )
        require_current_frame(net)
        return DriverSpec(functools.partial(probe_driver, path), file_digest(path), per_task=True)
    from lerobot_endowam.policies.loading import (
        canonical_options,
        checkpoint_dir,
        load_saved_policy,
        policy_driver,
    )

    try:
        checkpoint_dir(path)
    except FileNotFoundError as e:
        raise ValueError(str(e)) from None
    recorded: tuple[str, ...] = ()
    if options:
        # Loaded once here, as the driver will be: LeRobot's parser checks the options, and an option
        # the weights do not fit (another image_size, n_bins, ...) fails now, not in the first slot.
        try:
            load_saved_policy(path, "cpu", options)
        except RuntimeError as e:
            raise ValueError(f"the options {list(options)} do not fit {path}'s weights: {e}") from None
        recorded = canonical_options(
            path, options
        )  # as the driver's config holds them: one spelling per value
    return DriverSpec(
        functools.partial(policy_driver, path, options), file_digest(path / "model.safetensors"), recorded
    )


def main(argv: list[str] | None = None) -> int:
    from lerobot_endowam.endomotion.annotate import (
        DETECTOR_NOISE,
        TARGET_DISTANCES,
        AnnotatorConfig,
        annotator_config,
    )
    from lerobot_endowam.endomotion.build import DATASET_DETECTOR_NOISE, quiet_logs
    from lerobot_endowam.endomotion.labels import LabelRule

    quiet_logs()
    from lerobot_env_endoscope.procedures import PROCEDURES

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--root",
        type=Path,
        help="dataset folder to create: new or empty, or a build of the same settings to resume or reuse",
    )
    p.add_argument("--repo-id", help="owner/name (Hub id; also the local id)")
    p.add_argument(
        "--episodes-per-task", type=int, help="expert trajectories per procedure (before augmentation)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="first training env seed (default 0; 1000-1999 are refused)"
    )
    p.add_argument(
        "--tasks",
        nargs="+",
        default=list(PROCEDURES),
        metavar="TASK",
        help=f"procedures (default all: {' '.join(PROCEDURES)})",
    )
    p.add_argument(
        "--rolls",
        type=int,
        default=8,
        help="viewpoint augmentation: 1, 2, 4 or 8 camera rolls (k * 360 / rolls degrees)",
    )
    p.add_argument("--num-workers", type=int, default=1, help="parallel worker processes")
    p.add_argument("--shard", default=None, metavar="I/N", help="build only shard I of N (0 <= I < N)")
    p.add_argument(
        "--push-to-hub", action="store_true", help="upload with LeRobotDataset.push_to_hub when done"
    )
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument(
        "--bins",
        type=int,
        default=LabelRule.n_bins,
        help=f"action bins per axis (default {LabelRule.n_bins}, LabelRule.n_bins; bin centres linspace(-1, 1, n))",
    )
    add_rule_options(p)  # --gains, --no-wall-stop: the rule behind the labels
    p.add_argument(
        "--detector-noise",
        choices=sorted(DETECTOR_NOISE),
        default=DATASET_DETECTOR_NOISE,
        help="the annotator's detector errors behind the labels: off (the rendered segmentation and "
        "depth read exactly; default) or realistic (a live detector's jitter, misses and outliers)",
    )
    p.add_argument(
        "--target-distance",
        choices=TARGET_DISTANCES,
        default=AnnotatorConfig.target_distance,
        help="how the annotator reads the target's distance for the labels: apparent (from its box's size, "
        "what the frame shows; default) or depth (the depth map; the labels before the apparent "
        "distance, which the shipped checkpoints/endowam_small was trained on)",
    )
    p.add_argument(
        "--driver-policy",
        type=Path,
        default=None,
        metavar="CKPT",
        help="DAgger: a saved policy (pretrained_model dir, or a pixel-probe file from endowam-analyze pixel_probe "
        "--save-net) drives the rollouts instead of the expert; "
        "every outcome is kept and labelled by the annotator + rule",
    )
    p.add_argument(
        "--driver-option",
        type=policy_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="DAgger: an option of the driver policy's config, as lerobot-eval's --policy.KEY=VALUE "
        "(repeatable; e.g. use_amp=false on a CPU without bfloat16 arithmetic, where torch "
        "emulates it); recorded in the build plan",
    )
    p.add_argument(
        "--driver-beta",
        type=float,
        default=0.5,
        help="DAgger: chance per step that the expert's command is executed instead (default 0.5)",
    )
    p.add_argument(
        "--base-dataset",
        type=Path,
        default=None,
        metavar="ROOT",
        help="DAgger: an EndoMotion dataset whose episodes come first in the new dataset (the aggregate)",
    )
    p.add_argument(
        "--every-target",
        action="store_true",
        help="each slot once per target of its procedure (the three calyces, the two lesions), trying "
        "the same seeds: the seed's lumen with the target (and the instruction) in each place",
    )
    p.add_argument(
        "--env-version",
        choices=("v0", "v1"),
        default="v0",
        help="the env the expert records in: v0 (every start at a random roll; default) or v1 (the "
        "canonical viewpoint, so the --rolls augmentation is the only viewpoint diversity)",
    )
    p.add_argument(
        "--benchmark",
        action="store_true",
        help="build the demo-size dataset (all procedures, 8 rolls) in a temporary folder and time it",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    options = rule_options(p, args)  # a usage error before anything is made

    from lerobot_endowam.endomotion import card
    from lerobot_endowam.endomotion.build import DEMO_EPISODES_PER_TASK, BuildConfig, build, check
    from lerobot_endowam.endomotion.trajectory_plan import parse_shard

    tmp = None
    if args.benchmark:
        if args.root is None:
            tmp = Path(tempfile.mkdtemp(prefix="endomotion_benchmark_"))
            args.root = tmp / "dataset"
        args.repo_id = args.repo_id or "local/endomotion_benchmark"
        args.episodes_per_task = args.episodes_per_task or DEMO_EPISODES_PER_TASK
        args.tasks, args.rolls = list(PROCEDURES), 8
    missing = [
        f"--{k.replace('_', '-')}"
        for k in ("root", "repo_id", "episodes_per_task")
        if getattr(args, k) is None
    ]
    if missing:
        p.error(f"missing {', '.join(missing)} (or use --benchmark)")
    if args.driver_option and args.driver_policy is None:
        p.error("--driver-option configures the --driver-policy: give one")
    try:
        driver = None
        if args.driver_policy is not None:
            try:
                driver = driver_spec(args.driver_policy, args.image_size, tuple(args.driver_option))
            except ValueError as e:
                raise ValueError(f"--driver-policy: {e}") from None
        config = BuildConfig(
            root=args.root.resolve(),
            repo_id=args.repo_id,
            episodes_per_task=args.episodes_per_task,
            seed=args.seed,
            tasks=tuple(args.tasks),
            rolls=args.rolls,
            image_size=args.image_size,
            bins=args.bins,
            shard=parse_shard(args.shard),
            num_workers=args.num_workers,
            push_to_hub=args.push_to_hub,
            annotator=annotator_config(args.detector_noise, target_distance=args.target_distance),
            driver=driver,
            driver_beta=args.driver_beta,
            base_dataset=args.base_dataset,
            every_target=args.every_target,
            rule_options=options,
            env_version=args.env_version,
        )
        check(config)  # bad input fails here, before any work
    except ValueError as e:
        p.exit(2, f"endowam-build-dataset: error: {e}\n")
    try:
        try:
            summary = build(config, progress=not args.no_progress)
        except KeyboardInterrupt:
            if tmp is not None:
                print(
                    "\nendowam-build-dataset: interrupted; the --benchmark build's temporary folder is removed",
                    file=sys.stderr,
                )
            else:
                command = shlex.join(["endowam-build-dataset", *(sys.argv[1:] if argv is None else argv)])
                print(
                    f"\nendowam-build-dataset: interrupted; the build is resumable (finished parts are kept in "
                    f"{config.work}): rerun the same command to resume it: {command}",
                    file=sys.stderr,
                )
            return INTERRUPTED
        print(card.table(card.statistics(config.root)))
        if args.benchmark:
            summary["benchmark"] = {
                "episodes_per_task": config.episodes_per_task,
                "rolls": config.rolls,
                "tasks": list(config.tasks),
                "under_5_min": summary.get("seconds", 0) < 300,
            }
        print(json.dumps(summary))
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
