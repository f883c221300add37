"""`endowam-perception-probe`: the annotator + rule driving on classes and depth learned from the RGB frame.

    endowam-perception-probe --train-seeds 0 40 --epochs 6 --save-net outputs/perception/net.pt \
        --closed-loop-episodes 16 --out results/perception_probe/probe.json
    endowam-perception-probe --load-net outputs/perception/net.pt --closed-loop-episodes 16 --out ...

Records expert episodes of `--train-seeds FIRST COUNT` per procedure (and `--heldout-seeds`, scored
per epoch), trains `PerceptionNet` on their renders (per-pixel class + depth), then drives
`--closed-loop-episodes` development seeds per procedure (from `--closed-loop-seed`, 3000) with the
annotator + rule on the net's predictions, reported as endowam-onpolicy-report does (into <out> with
.onpolicy.json / .onpolicy.md). See lerobot_endowam/benchmark/perception_probe.py.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_endowam.cli.args import add_rule_options, non_negative_int, positive_int, rule_options


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--train-seeds", type=non_negative_int, nargs=2, metavar=("FIRST", "COUNT"),
                     help="record and train on COUNT expert episodes per procedure from seed FIRST")
    src.add_argument("--load-net", type=Path, metavar="FILE", help="drive with a net saved by --save-net instead")
    p.add_argument("--heldout-seeds", type=non_negative_int, nargs=2, default=(5000, 4), metavar=("FIRST", "COUNT"),
                   help="episodes per procedure scored after each epoch (default 5000 4)")
    p.add_argument("--epochs", type=positive_int, default=6)
    p.add_argument("--seed", type=int, default=0, help="the net's initial weights and batch order")
    p.add_argument("--insertion", action="store_true",
                   help="the net also reads the scope's insertion reading (agent_pos[0]) beside the instruction: "
                        "the target and its look-alike are told apart by their order along the lumen")
    p.add_argument("--save-net", type=Path, default=None, metavar="FILE", help="keep the trained net here")
    p.add_argument("--closed-loop-episodes", type=non_negative_int, default=0,
                   help="drive this many development seeds per procedure with the learned annotator (needs --out)")
    p.add_argument("--closed-loop-seed", type=int, default=3000, help="first development seed of that (3000+)")
    p.add_argument("--out", type=Path, help="write the result (args + per-epoch curve) as JSON here")
    p.add_argument("--overlay", type=Path, default=None, metavar="PNG",
                   help="also draw frames of the first held-out episode per procedure over the rendered and the "
                        "predicted classes (rows: frame, render, net)")
    p.add_argument("--region-scores", action="store_true",
                   help="score the net on the held-out seeds per procedure, region by region as the annotator's "
                        "detector reads them (recall, precision, centre error of the target and branch boxes)")
    p.add_argument("--true-renders", nargs="+", default=[], choices=["seg", "depth", "identity"],
                   help="drive with the env's own segmentation and/or depth in place of the net's (which of the two "
                        "costs the episodes); identity: only which of the net's own target and look-alike blobs is "
                        "the target, by the render")
    add_rule_options(p)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    options = rule_options(p, args)
    if args.save_net is not None and args.save_net.exists():
        p.error(f"--save-net {args.save_net} exists; choose another file or remove it (nothing is overwritten)")
    if args.load_net is not None and args.save_net is not None:
        p.error("--save-net keeps a net trained here; with --load-net there is none")
    if args.load_net is not None and args.insertion:
        p.error("--insertion is how a net is trained; a loaded net reads the insertion if it was trained to")
    if args.train_seeds is not None and args.train_seeds[1] < 1:
        p.error("--train-seeds: COUNT must be >= 1")
    if {"seg", "identity"} <= set(args.true_renders):
        p.error("--true-renders seg already holds the render's identity of every blob: drop identity")
    if args.closed_loop_episodes:
        from lerobot_endowam.benchmark.onpolicy import check_dev_seeds

        if args.out is None:
            p.error("--closed-loop-episodes writes its report beside --out; give --out")
        try:
            check_dev_seeds(args.closed_loop_seed, args.closed_loop_episodes)
        except ValueError as e:
            p.error(str(e))
    elif args.load_net is not None and args.overlay is None and not args.region_scores:
        p.error("--load-net only drives, draws or scores: give --closed-loop-episodes, --overlay or --region-scores")
    if args.region_scores and args.out is None:
        p.error("--region-scores writes its scores into --out; give --out")
    import torch

    from lerobot_endowam.benchmark import perception_probe as pp
    from lerobot_endowam.endomotion.labels import LabelRule
    from lerobot_env_endoscope.procedures import PROCEDURES

    torch.set_num_threads(2)
    result: dict = {"rule_options": options, "true_renders": args.true_renders}
    try:
        if args.load_net is not None:
            net = pp.load_net(args.load_net)
            result["net"] = str(args.load_net)
            result["reads_insertion"] = net.reads_insertion
        else:
            first, count = args.train_seeds
            hfirst, hcount = args.heldout_seeds
            train = pp.record_views(tuple(PROCEDURES), range(first, first + count), progress=not args.no_progress)
            heldout = pp.record_views(tuple(PROCEDURES), range(hfirst, hfirst + hcount),
                                      progress=not args.no_progress)  # fmt: skip
            curve, net = pp.train_net(train, heldout, args.epochs, seed=args.seed, reads_insertion=args.insertion)
            result.update(reads_insertion=args.insertion, train_seeds=[first, count], heldout_seeds=[hfirst, hcount], train_frames=len(train["image"]),
                          heldout_frames=len(heldout["image"]), epochs=args.epochs, seed=args.seed,
                          parameters=pp.parameters(net), curve=curve)  # fmt: skip
            del train, heldout
            if args.save_net is not None:
                pp.save_net(net, args.save_net)
    except ValueError as e:
        p.error(str(e))
    if args.overlay is not None:
        pp.overlay(net, args.heldout_seeds[0], args.overlay)
    if args.region_scores:
        hfirst, hcount = args.heldout_seeds
        result["region_scores"] = {"heldout_seeds": [hfirst, hcount]}
        for task in PROCEDURES:
            views = pp.record_views((task,), range(hfirst, hfirst + hcount), net.image_size, progress=False)
            result["region_scores"][task] = pp.region_scores(pp.predict_classes(net, views), views["cls"].numpy())
            print(f"{task}: {result['region_scores'][task]}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    if args.closed_loop_episodes:
        from lerobot_endowam.benchmark.onpolicy import drive, markdown, write

        true = f", the env's own {' + '.join(args.true_renders)}" if args.true_renders else ""
        name = f"learned annotator + rule ({args.out.name}{true})"
        rep = drive(lambda task: pp.PerceivedRule(net.perceive, task, net.image_size, rule_options=options,
                                                     true_renders=tuple(args.true_renders)), name,
                    LabelRule.n_bins, seed=args.closed_loop_seed, episodes=args.closed_loop_episodes,
                    image_size=net.image_size, progress=not args.no_progress, rule_options=options)  # fmt: skip
        write(rep, args.out.with_suffix(".onpolicy.json"))
        print(markdown(rep), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
