"""Why the final approach fails: a checkpoint's held-out accuracy and box error split by the
annotator's region, and how well the labels can be read off its box head.

EndoMotion stores the env's phase of each frame, not which region the annotator steered to. The
two differ: the annotator turns to the target only once it is confirmed and within 25 mm
(camera-side depth), so part of the "localization" frames still follow the lumen or the instructed
branch while the target is in view. This re-records the held-out build's trajectories (the same
seeds, noise and annotator; the builds are deterministic, and a length mismatch is refused) to get
each frame's region, then reports for the checkpoint:

- per phase x region: the executed action's per-axis accuracy and the box head's median centre
  error (view units, FOV radius 1) against the annotated box;
- a probe: the same small MLP trained on the training build to predict the labels from a box +
  state + procedure, once from the annotated boxes and once from the checkpoint's predicted boxes,
  evaluated on the held-out frames per phase. The predicted-box probe trains on the box head's
  boxes of frames it was fitted on and has no detection flag (the annotated one sees a zero box
  where the region was not detected), so the gap bounds, rather than isolates, what the box
  head's imprecision costs.

    endowam-analyze localization_probe --checkpoint checkpoints/endowam_small \
        --heldout outputs/recipe_clean/heldout --train outputs/recipe_clean/endomotion \
        [--out results/analysis/localization_probe.json]

Prints a Markdown table; re-records the held-out build's trajectories to recover each frame's region.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from lerobot_endowam.cli.args import positive_int
from lerobot_endowam.endomotion import schema

REGION_KINDS = ("lumen", "target", "branch", "search", "none")


def region_kinds(heldout_root: Path) -> dict[tuple[int, int], list[str]]:
    """{(procedure index, source seed): the annotator's region kind per frame} of a held-out build."""
    import pandas as pd

    from lerobot_endowam.endomotion.build import BuildConfig
    from lerobot_endowam.endomotion.episodes import annotate
    from lerobot_endowam.endomotion.export import BUILD_INFO
    from lerobot_endowam.endomotion.rollouts import record
    from lerobot_env_endoscope.env import EndoscopeEnv
    from lerobot_env_endoscope.procedures import PROCEDURES

    plan = json.loads((heldout_root / BUILD_INFO).read_text())["plan"]
    if plan.get("every_target"):  # its recordings are told apart by their target, not by their seed
        raise ValueError(
            f"{heldout_root} was built with --every-target; the probe re-records each seed once: "
            "build the held-out set without it"
        )
    ours = BuildConfig(
        root=heldout_root, repo_id=plan["repo_id"], episodes_per_task=1, image_size=plan["image_size"]
    )
    for key in ("noise", "annotator", "labels"):
        mine = ours.plan()[key]
        if key == "labels" and not set(plan[key]) <= set(mine):
            raise ValueError(
                f"{heldout_root} holds tasks this version does not know: {sorted(set(plan[key]) - set(mine))}"
            )
        mine = {t: mine[t] for t in plan[key]} if key == "labels" else mine
        if mine != plan[key]:
            raise ValueError(
                f"{heldout_root} was built with another {key} than this version's defaults; "
                "rebuild it with endowam-build-dataset to probe it"
            )
    frames = pd.concat(pd.read_parquet(f) for f in sorted((heldout_root / "data").glob("*/*.parquet")))
    roll0 = frames[frames[schema.ROLL_INDEX] == 0]
    lengths = roll0.groupby([schema.PROCEDURE, schema.SOURCE_SEED]).size()
    out = {}
    for (proc, seed), n in lengths.items():
        # As the builder records: roll 0 (the 8 viewpoints come from augmentation).
        env = EndoscopeEnv(PROCEDURES[int(proc)], image_size=plan["image_size"], roll_offset_deg=0.0)
        rec = record(env, int(seed), ours.noise)
        env.close()
        if len(rec) != n:
            raise RuntimeError(
                f"re-recording {PROCEDURES[int(proc)]} seed {seed} gave {len(rec)} frames, the build "
                f"has {n}: not the same simulation; rebuild {heldout_root} with this version"
            )
        out[(int(proc), int(seed))] = list(annotate(rec, ours.annotator).kinds)
    return out


def _probe(train: dict, test: dict, which: str, epochs: int, seed: int = 0) -> np.ndarray:
    """MLP(box + state + procedure) -> 5-bin labels, trained on `train`; (N_test, 3) hits on `test`."""

    def inputs(d):
        box = d["pred"] if which == "predicted" else d["obb"] * d["box_valid"][:, None]
        proc = np.eye(3, dtype=np.float32)[d["proc"].astype(int)]
        return torch.as_tensor(np.concatenate([box, d["state"], proc], axis=1), dtype=torch.float32)

    g = torch.Generator().manual_seed(seed)
    x, y, m = inputs(train), torch.as_tensor(train["bins"]).long(), torch.as_tensor(train["label_valid"])
    mu, sd = x.mean(0), x.std(0) + 1e-6
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], 128),
        torch.nn.GELU(),
        torch.nn.Linear(128, 128),
        torch.nn.GELU(),
        torch.nn.Linear(128, 15),
    )
    torch.nn.init.zeros_(net[-1].bias)
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    for _ in range(epochs):
        perm = torch.randperm(len(x), generator=g)
        for s in range(0, len(x), 256):
            i = perm[s : s + 256]
            logits = net((x[i] - mu) / sd).view(-1, 3, 5)
            ce = torch.nn.functional.cross_entropy(logits.flatten(0, 1), y[i].flatten(), reduction="none")
            loss = (ce.view(-1, 3) * m[i]).sum() / m[i].sum().clamp_min(1.0)
            opt.zero_grad()
            loss.backward()
            opt.step()
    with torch.no_grad():
        pred = net((inputs(test) - mu) / sd).view(-1, 3, 5).argmax(-1).numpy()
    return (pred == test["bins"]).astype(np.float64)


def _acc(hits: np.ndarray, valid: np.ndarray) -> list[float] | None:
    n = valid.sum(0)
    return None if (n == 0).all() else [round(float(v), 3) for v in (hits * valid).sum(0) / np.maximum(n, 1)]


def probe(
    checkpoint: Path,
    heldout_root: Path,
    train_root: Path,
    train_samples: int = 6000,
    heldout_samples: int = 4000,
    epochs: int = 100,
) -> dict:
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy
    from lerobot_env_endoscope.env import PHASES

    from ..benchmark.learning_curve import heldout_frames

    policy = EndoWAMPolicy.from_pretrained(checkpoint).eval()
    if policy.model.box_head is None:
        raise ValueError(f"{checkpoint} has no box head (trained with lambda_box=0): nothing to probe")
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))

    def load(root: Path, n: int) -> dict:
        f = heldout_frames(policy, pre, root, n)
        # The executed action (chunk position 0) is what the probe and the accuracy score.
        return {**f, "hit": f["hit"][:, 0], "label_valid": f["valid"][:, 0], "bins": f["bins"][:, 0]}

    kinds = region_kinds(heldout_root)
    test, train = load(heldout_root, heldout_samples), load(train_root, train_samples)
    region = np.array(
        [
            kinds[(int(p), int(s))][int(f)]
            for p, s, f in zip(test["proc"], test["seed"], test["frame"], strict=True)
        ]
    )
    err = test["box_err"]
    probes = {w: _probe(train, test, w, epochs) for w in ("annotated", "predicted")}
    rows = []
    for p, phase in enumerate(PHASES):
        for kind in REGION_KINDS:
            sel = (test["phase"] == p) & (region == kind)
            if not sel.any():
                continue
            boxed = sel & (test["box_valid"] > 0.5)
            rows.append(
                {
                    "phase": phase,
                    "region": kind,
                    "frames": int(sel.sum()),
                    "accuracy": _acc(test["hit"][sel], test["label_valid"][sel]),
                    "box_centre_error_median": round(float(np.median(err[boxed])), 4)
                    if boxed.any()
                    else None,
                    "probe_annotated": _acc(probes["annotated"][sel], test["label_valid"][sel]),
                    "probe_predicted": _acc(probes["predicted"][sel], test["label_valid"][sel]),
                }
            )
    return {
        "checkpoint": str(checkpoint),
        "heldout_frames": len(region),
        "train_frames": len(train["phase"]),
        "rows": rows,
    }


def print_table(result: dict) -> None:
    def fmt(v):
        return "-" if v is None else " / ".join(f"{x:.2f}" for x in v) if isinstance(v, list) else f"{v:.3f}"

    print(
        "| phase | region | frames | accuracy | box error | probe on annotated box | probe on predicted box |"
    )
    print("|---|---|---:|---|---:|---|---|")
    for r in result["rows"]:
        print(
            f"| {r['phase']} | {r['region']} | {r['frames']} | {fmt(r['accuracy'])} | "
            f"{fmt(r['box_centre_error_median'])} | {fmt(r['probe_annotated'])} | {fmt(r['probe_predicted'])} |"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="endowam-analyze localization_probe",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--checkpoint", type=Path, required=True, help="an EndoWAM pretrained_model with a box head"
    )
    p.add_argument(
        "--heldout", type=Path, required=True, help="held-out EndoMotion build (re-recorded for regions)"
    )
    p.add_argument(
        "--train", type=Path, required=True, help="the training build (the probe's training frames)"
    )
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
    try:
        result = probe(
            args.checkpoint, args.heldout, args.train, args.train_samples, args.heldout_samples, args.epochs
        )
    except ValueError as e:
        p.error(str(e))
    print_table(result)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
