"""`endowam-pixel-probe`: how well a plain CNN reads the labels off the current frame, per phase.

    endowam-pixel-probe --train outputs/recipe_clean/endomotion --heldout outputs/recipe_clean/heldout \
        [--lowpass-luma 4] [--trajectories 10] [--history 3] [--epochs 8] [--stride 3] [--out results/pixel_probe.json]

`--lowpass-luma 4` shows the CNN only what the small preset's block-DCT latents keep; `--trajectories
N` trains on the first N expert trajectories per procedure; `--closed-loop-episodes N` then lets the
trained CNN drive N development seeds per procedure (from `--closed-loop-seed`, 3000) and reports
them as endowam-onpolicy-report does (into <out> with .onpolicy.json / .onpolicy.md). `--save-net F`
keeps the trained CNN, which `endowam-build-dataset --driver-policy F` can roll out for DAgger
(scripts/dagger_pixel_probe.sh). One thread: about 2.5 minutes an epoch
of 24,000 frames at 128 px on 2 CPU cores (see lerobot_endowam/benchmark/pixel_probe.py).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_endowam.cli.args import non_negative_int, positive_int


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--train", type=Path, required=True, help="the training EndoMotion build")
    p.add_argument("--heldout", type=Path, required=True, help="the held-out EndoMotion build (every frame is scored)")
    p.add_argument("--stride", type=positive_int, default=3, help="use every n-th training frame")
    p.add_argument("--trajectories", type=positive_int, default=None,
                   help="train on the first N trajectories per procedure (default: all)")
    p.add_argument("--lowpass-luma", type=int, default=None, choices=range(1, 16), metavar="{1..15}",
                   help="keep only luma DCT diagonals u+v < this (chroma u+v < 2), 4 = the small preset's encoder")
    p.add_argument("--history", type=non_negative_int, default=0,
                   help="also show the CNN frame t - HISTORY of the same episode (default 0: the current frame only)")
    p.add_argument("--epochs", type=positive_int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="also write the result (args + per-epoch curve) as JSON here")
    p.add_argument("--closed-loop-episodes", type=non_negative_int, default=0,
                   help="after training, drive this many development seeds per procedure with the CNN (needs --out)")
    p.add_argument("--closed-loop-seed", type=int, default=3000, help="first development seed of that (3000+)")
    p.add_argument("--save-net", type=Path, default=None, metavar="FILE",
                   help="save the trained CNN here (a DAgger driver for endowam-build-dataset --driver-policy)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.save_net is not None and args.save_net.exists():
        p.error(f"--save-net {args.save_net} exists; choose another file or remove it (nothing is overwritten)")
    if args.closed_loop_episodes:
        from lerobot_endowam.benchmark.onpolicy import check_dev_seeds

        if args.out is None:
            p.error("--closed-loop-episodes writes its report beside --out; give --out")
        if args.history:
            p.error("--closed-loop-episodes: only a current-frame CNN (--history 0) can drive the env")
        if args.lowpass_luma is not None:
            p.error("--closed-loop-episodes: the env's frames are not low-passed; drop --lowpass-luma")
        try:
            check_dev_seeds(args.closed_loop_seed, args.closed_loop_episodes)
        except ValueError as e:
            p.error(str(e))
    for name in ("train", "heldout"):
        if not (getattr(args, name) / "meta" / "info.json").is_file():
            p.error(f"--{name} {getattr(args, name)} is not a LeRobotDataset (no meta/info.json)")
    from lerobot_endowam.benchmark.learning_curve import dataset_bins
    from lerobot_endowam.benchmark.pixel_probe import load_frames, print_table, save_probe, train_probe

    bins = {name: dataset_bins(getattr(args, name)) for name in ("train", "heldout")}
    if bins["train"] != bins["heldout"]:
        p.error(f"the builds were labelled with different bins per axis: --train {bins['train']}, "
                f"--heldout {bins['heldout']}; rebuild one with --bins to match")
    try:
        train = load_frames(args.train, args.stride, args.trajectories, args.lowpass_luma, not args.no_progress,
                            args.history)
        heldout = load_frames(args.heldout, 1, None, args.lowpass_luma, not args.no_progress, args.history)
        curve, net = train_probe(train, heldout, bins["train"], args.epochs, seed=args.seed)
    except ValueError as e:
        p.error(str(e))
    result = {"train": str(args.train), "heldout": str(args.heldout), "stride": args.stride,
              "trajectories": args.trajectories, "lowpass_luma": args.lowpass_luma, "history": args.history, "n_bins": bins["train"],
              "train_frames": len(train["bins"]), "heldout_frames": len(heldout["bins"]), "curve": curve}  # fmt: skip
    print_table(result)
    if args.save_net is not None:
        save_probe(net, args.save_net)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    if args.closed_loop_episodes:
        side = int(train["image"].shape[-1])
        del train, heldout  # the frames (gigabytes at full size) are not needed to drive
        from lerobot_endowam.benchmark.onpolicy import drive, markdown, write
        from lerobot_endowam.benchmark.pixel_probe import ProbeDriver

        rep = drive(lambda task: ProbeDriver(net, task), f"pixel probe ({args.out.name})", bins["train"],
                    seed=args.closed_loop_seed, episodes=args.closed_loop_episodes, image_size=side,
                    progress=not args.no_progress)
        write(rep, args.out.with_suffix(".onpolicy.json"))
        print(markdown(rep), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
