"""endowam-annotate: annotate a recorded LeRobotDataset of endoscope video into EndoMotion (LeRobotDataset v3).

    endowam-annotate --dataset ROOT_OR_REPO_ID --root OUT --repo-id ID --detector grounding-dino \
        --detector-model DIR_OR_HUB_ID [--camera-key observation.images.endoscope] [--fps 10] \
        [--image-size 128] [--rolls 8] [--procedure ercp] [--box-threshold 0.35] [--text-threshold 0.25]
    endowam-annotate convert --videos-manifest MANIFEST.csv --root DIR --repo-id ID [--fps 10]   # a video folder
    endowam-annotate record-sim --root DIR --repo-id ID --tasks ercp --episodes-per-task N --seed S
    endowam-annotate speed [--detectors lumen-pixel grounding-dino] [--frames 64]   # frames/s per detector
    endowam-annotate compare --privileged ROOT --annotated ROOT [--out results/annotation/x.json]

Resumable: rerun the same command after an interruption; a rerun with other settings is refused with
what differs; an existing output is never overwritten. Every input (camera key, fps, tasks,
procedures, the detector's weights) is checked before the first episode. The per-procedure table
goes to stdout; the last stdout line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from .args import add_rule_options, image_size, n_bins, positive_int, rule_options

INTERRUPTED = 130
COMMANDS = ("convert", "record-sim", "speed", "compare")


def _add_detector_options(p: argparse.ArgumentParser, default: str | None = "grounding-dino") -> None:
    from lerobot_endowam.endomotion.detectors import PIXEL_DETECTORS

    p.add_argument(
        "--detector",
        choices=PIXEL_DETECTORS,
        default=default,
        help="grounding-dino (transformers' zero-shot detector for the target, the pixel lumen detector for "
        "the lumen), lumen-pixel (the servo's pixel detector alone) or perception-net (this project's net "
        "trained on simulator frames)",
    )
    p.add_argument(
        "--detector-model",
        default=None,
        metavar="DIR_OR_ID",
        help="grounding-dino: a local folder or a Hub id (e.g. IDEA-Research/grounding-dino-tiny; fetched "
        "only when named and online); perception-net: the file of `endowam-analyze perception_probe --save-net`",
    )
    p.add_argument("--box-threshold", type=float, default=0.35, help="grounding-dino: box score threshold")
    p.add_argument(
        "--text-threshold", type=float, default=0.25, help="grounding-dino: phrase score threshold"
    )
    p.add_argument(
        "--prompt",
        default=None,
        help="grounding-dino: the text prompt ('{instruction}' is filled in; default: the instruction itself)",
    )
    p.add_argument("--device", default="cpu", help="grounding-dino: torch device (cpu, cuda)")


def load_perception_net(path: str | None):
    """The saved perception net as the perception-net detector reads it (its render classes and
    instruction index beside its forward)."""
    from pathlib import Path

    from lerobot_endowam.analysis import perception_probe

    if not path or not Path(path).is_file():
        raise ValueError(
            f"the perception-net detector needs --detector-model FILE, a net saved by "
            f"`endowam-analyze perception_probe --save-net FILE` (got {path!r})"
        )
    net = perception_probe.load_net(path)
    net.seg_of_class = perception_probe._SEG_OF_CLASS
    net.instruction_index = perception_probe.instruction_index
    return net


def detector_of(args: argparse.Namespace, name: str | None = None):
    from lerobot_endowam.endomotion.detectors import make_detector

    name = name or args.detector
    if name == "grounding-dino":
        return make_detector(
            name,
            model=args.detector_model,
            box_threshold=args.box_threshold,
            text_threshold=args.text_threshold,
            prompt=args.prompt,
            device=args.device,
        )
    if name == "perception-net":
        return make_detector(name, net=load_perception_net(args.detector_model), model=args.detector_model)
    if args.detector_model and name == args.detector:
        raise ValueError(f"--detector-model is not read by the {name} detector")
    return make_detector(name)


def annotate_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="endowam-annotate", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--dataset", required=True, help="the recorded LeRobotDataset: a local folder or a Hub repo id"
    )
    p.add_argument("--root", required=True, type=Path, help="EndoMotion dataset folder to create")
    p.add_argument("--repo-id", required=True, help="owner/name of the EndoMotion dataset")
    p.add_argument(
        "--camera-key", default="observation.images.endoscope", help="the endoscope camera's feature"
    )
    p.add_argument(
        "--fps",
        type=positive_int,
        default=10,
        help="EndoMotion's frame rate; the source's fps must be a multiple",
    )
    p.add_argument("--image-size", type=image_size, default=128, help="frames: centre square resized to this")
    p.add_argument("--rolls", type=int, default=8, help="viewpoint augmentation: 1, 2, 4 or 8 camera rolls")
    p.add_argument("--bins", type=n_bins, default=5, help="action bins per axis")
    p.add_argument(
        "--procedure",
        default=None,
        help="the procedure of every episode (its label rule and target size), where neither the dataset's "
        "endomotion.procedure_index column nor the task names it",
    )
    p.add_argument(
        "--episodes", type=int, nargs="+", default=None, help="annotate only these source episodes"
    )
    _add_detector_options(p)
    add_rule_options(p)
    p.add_argument(
        "--push-to-hub", action="store_true", help="upload with LeRobotDataset.push_to_hub when done"
    )
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    options = rule_options(p, args)

    from lerobot_endowam.endomotion import card
    from lerobot_endowam.endomotion.annotate_dataset import AnnotateConfig, check, run
    from lerobot_endowam.endomotion.build import quiet_logs
    from lerobot_endowam.endomotion.source import Source, local_root

    quiet_logs()
    try:
        source = Source(
            local_root(args.dataset),
            args.camera_key,
            args.fps,
            args.image_size,
            args.procedure,
            args.episodes,
        )
        config = AnnotateConfig(
            root=args.root.resolve(),
            repo_id=args.repo_id,
            source=source,
            detector=detector_of(args),
            rolls=args.rolls,
            bins=args.bins,
            rule_options=options,
            push_to_hub=args.push_to_hub,
        )
        check(config)
    except ValueError as e:
        p.exit(2, f"endowam-annotate: error: {e}\n")
    try:
        summary = run(config, progress=not args.no_progress)
    except KeyboardInterrupt:
        command = shlex.join(["endowam-annotate", *argv])
        print(
            f"\nendowam-annotate: interrupted; finished episodes are kept in {config.work}: rerun the same "
            f"command to resume: {command}",
            file=sys.stderr,
        )
        return INTERRUPTED
    print(card.table(card.statistics(config.root)))
    print(json.dumps(summary))
    return 0


def convert_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="endowam-annotate convert",
        description="A folder of procedure videos and a manifest (video, instruction, procedure) -> a LeRobotDataset.",
    )
    p.add_argument("--videos-manifest", required=True, type=Path, help="CSV (with a header) or JSON list")
    p.add_argument("--root", required=True, type=Path, help="dataset folder to create")
    p.add_argument("--repo-id", required=True)
    p.add_argument(
        "--fps", type=positive_int, default=10, help="frames per second kept (must divide each video's)"
    )
    p.add_argument("--image-size", type=image_size, default=128)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    from lerobot_endowam.endomotion.build import quiet_logs
    from lerobot_endowam.endomotion.recordings import convert

    quiet_logs()
    try:
        out = convert(
            args.videos_manifest, args.root, args.repo_id, args.fps, args.image_size, not args.no_progress
        )
    except ValueError as e:
        p.exit(2, f"endowam-annotate convert: error: {e}\n")
    print(json.dumps(out))
    return 0


def record_sim_main(argv: list[str]) -> int:
    from lerobot_env_endoscope.procedures import PROCEDURES

    p = argparse.ArgumentParser(
        prog="endowam-annotate record-sim",
        description="Simulator episodes as a plain recording (frames, state, task): endowam-build-dataset's "
        "rollouts of the same --episodes-per-task and --seed, without their renders.",
    )
    p.add_argument("--root", required=True, type=Path)
    p.add_argument("--repo-id", required=True)
    p.add_argument("--tasks", nargs="+", default=list(PROCEDURES), choices=PROCEDURES)
    p.add_argument("--episodes-per-task", type=positive_int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=image_size, default=128)
    p.add_argument(
        "--with-phase", action="store_true", help="also record the env's phase (observation.phase)"
    )
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    from lerobot_endowam.endomotion.build import quiet_logs
    from lerobot_endowam.endomotion.recordings import record_sim

    quiet_logs()
    try:
        out = record_sim(
            args.root,
            args.repo_id,
            args.tasks,
            args.episodes_per_task,
            args.seed,
            args.image_size,
            args.with_phase,
            not args.no_progress,
        )
    except ValueError as e:
        p.exit(2, f"endowam-annotate record-sim: error: {e}\n")
    print(json.dumps(out))
    return 0


def speed_main(argv: list[str]) -> int:
    from lerobot_endowam.endomotion.detectors import PIXEL_DETECTORS

    p = argparse.ArgumentParser(
        prog="endowam-annotate speed",
        description="Frames/s of each detector and of the stages after detection on this machine. "
        "grounding-dino without --detector-model times Grounding DINO tiny's configuration with random "
        "weights (the real model's cost).",
    )
    p.add_argument(
        "--detectors", nargs="+", choices=PIXEL_DETECTORS, default=["lumen-pixel", "grounding-dino"]
    )
    p.add_argument("--frames", type=positive_int, default=32)
    p.add_argument("--image-size", type=image_size, default=128)
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    _add_detector_options(p, default=None)
    args = p.parse_args(argv)
    from lerobot_endowam.endomotion.speed import measure

    try:
        out = measure(args, detector_of)
    except ValueError as e:
        p.exit(2, f"endowam-annotate speed: error: {e}\n")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps(out))
    return 0


def compare_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(
        prog="endowam-annotate compare",
        description="Label agreement per axis and phase, OBB centre error and track continuity of an "
        "annotated build against the privileged build of the same episodes.",
    )
    p.add_argument("--privileged", required=True, type=Path, help="endowam-build-dataset's dataset")
    p.add_argument("--annotated", required=True, type=Path, nargs="+", help="endowam-annotate's datasets")
    p.add_argument("--out", type=Path, default=None, help="JSON to write (and a .md table beside it)")
    args = p.parse_args(argv)
    from lerobot_endowam.endomotion.compare import compare, table

    try:
        out = {a.name: compare(args.privileged, a) for a in args.annotated}  # no machine paths in results
    except ValueError as e:
        p.exit(2, f"endowam-annotate compare: error: {e}\n")
    md = table(out)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n")
        args.out.with_suffix(".md").write_text(md + "\n")
    print(md)
    print(json.dumps(out))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in COMMANDS:
        command, rest = argv[0], argv[1:]
        return {
            "convert": convert_main,
            "record-sim": record_sim_main,
            "speed": speed_main,
            "compare": compare_main,
        }[command](rest)
    return annotate_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
