"""Per-procedure statistics (as the paper's Appendix C) and the dataset card (README.md).

Everything is computed from the dataset's own columns, so the card of a dataset merged from
shards with LeRobot's tools is regenerated the same way:

    python -m lerobot_endowam.endomotion.card --root DIR --repo-id ID

The card is LeRobot's own template (`create_lerobot_dataset_card`, the one `push_to_hub` uploads)
with the EndoMotion description filled in, so the Hub page and the local README.md agree.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from lerobot_env_endoscope.procedures import PROCEDURES

from . import schema
from .export import BUILD_INFO, read_frames

PAPER = "EndoWAM: a grounded World-Action Model for generalizable endoscopic navigation (EndoMotion dataset)"


def statistics(root: Path) -> dict[str, dict]:
    """Per procedure: trajectories, episodes, frames, mean length, detection and label validity."""
    cols = [
        schema.PROCEDURE,
        schema.SOURCE_SEED,
        schema.ROLL_INDEX,
        schema.TARGET_VALID,
        schema.ACTION_VALID,
        schema.ACTION_BINS,
        "episode_index",
    ]
    f = read_frames(root, cols)
    proc = f[schema.PROCEDURE].reshape(-1)
    roll0 = f[schema.ROLL_INDEX].reshape(-1) == 0
    out = {}
    for p in np.unique(proc):
        sel = proc == p
        src = sel & roll0  # one copy of each recorded frame
        bins = f[schema.ACTION_BINS][src].astype(int)
        valid = f[schema.ACTION_VALID][src][:, 0] > 0
        # one roll-0 episode per recorded trajectory (with --every-target several share a seed)
        trajectories = len(np.unique(f["episode_index"][src]))
        out[PROCEDURES[int(p)]] = {
            "trajectories": trajectories,
            "episodes": len(np.unique(f["episode_index"][sel])),
            "frames": int(sel.sum()),
            "recorded_frames": int(src.sum()),
            "mean_length": float(src.sum() / max(trajectories, 1)),
            "detection_rate": float(np.mean(f[schema.TARGET_VALID][src])),
            "label_valid_rate": float(np.mean(valid)),
            "bin_counts": {
                a: np.bincount(bins[valid, i], minlength=int(bins.max()) + 1).tolist()
                for i, a in enumerate(schema.ACTION_NAMES)
            },
        }
    return out


def table(stats: dict[str, dict]) -> str:
    rows = [
        "| procedure | trajectories | episodes | frames | mean length | detection rate | label valid |",
        "|---|---|---|---|---|---|---|",
    ]
    tot = {"trajectories": 0, "episodes": 0, "frames": 0, "recorded_frames": 0}
    for name, s in stats.items():
        rows.append(
            f"| {name} | {s['trajectories']} | {s['episodes']} | {s['frames']} | {s['mean_length']:.1f} | "
            f"{100 * s['detection_rate']:.1f}% | {100 * s['label_valid_rate']:.1f}% |"
        )
        for k in tot:
            tot[k] += s[k]
    if len(stats) > 1:
        rows.append(
            f"| total | {tot['trajectories']} | {tot['episodes']} | {tot['frames']} | "
            f"{tot['recorded_frames'] / max(tot['trajectories'], 1):.1f} | | |"
        )
    return "\n".join(rows)


def description(root: Path, stats: dict[str, dict]) -> str:
    build = Path(root) / BUILD_INFO
    info = json.loads(build.read_text()) if build.is_file() else None
    annotated = info is not None and "source" in info["plan"]
    if annotated:
        p = info["plan"]
        opening = (
            "EndoMotion annotated from recorded endoscope video by `lerobot-endowam`'s `endowam-annotate` "
            f"(detector `{p['detector']['name']}`, camera `{p['source']['camera_key']}`): per-frame detections "
            "of the task-relevant region turned into Kalman-tracked oriented boxes, target-relative per-axis "
            "action labels, and viewpoint augmentation by camera rolls."
        )
    else:
        opening = (
            "EndoMotion rebuilt in simulation (the `lerobot_env_endoscope` MuJoCo env) for "
            "`lerobot-endowam`: privileged-expert demonstrations with injected action noise "
            "in three procedures (ureteroscopy, esophagoscopy, ERCP), annotated from what the camera sees "
            "(grounded target segmentation and depth, with realistic detector noise and misses) into "
            "Kalman-tracked oriented boxes of the task-relevant region, target-relative per-axis action "
            "labels, and viewpoint augmentation by k x 45 degree camera rolls."
        )
    lines = [
        opening,
        "",
        "## Per-procedure statistics",
        "",
        table(stats),
        "",
        "Detection rate: recorded frames with a detection of the task-relevant region (missed detections are "
        "masked by `observation.target_valid`). Label valid: frames with a live track (`observation.action_valid`).",
        "",
        "## Features",
        "",
        f"- `{schema.IMAGE}`: tip camera (video). `{schema.STATE}`: insertion mm, roll rad, bending rad.",
        f"- `{schema.ACTION}`: the labelling rule's continuous command in [-1, 1]^3 (insertion, roll, bending).",
        f"- `{schema.ACTION_BINS}` / `{schema.ACTION_VALID}`: per-axis bins of that command and their validity.",
        f"- `{schema.TARGET_OBB}` (cx, cy, w, h, angle; image fractions, y down, angle counter-clockwise) and "
        f"`{schema.TARGET_VALID}`: the region's box; future boxes (grounding supervision) load with "
        "`delta_timestamps`.",
        f"- `{schema.PHASE}`: 0 entrance, 1 traversal, 2 localization.",
        f"- `{schema.PROCEDURE}`, `{schema.SOURCE_SEED}`, `{schema.ROLL_INDEX}`, `{schema.ROLL_DEG}`: episode "
        "metadata (constant per episode).",
        "- task: the language instruction.",
    ]
    if annotated:
        s = info["summary"]
        lines += [
            "",
            "## Annotation",
            "",
            f"`endowam-annotate --detector {p['detector']['name']} --rolls {p['rolls']} --image-size "
            f"{p['image_size']} --fps {p['fps']} --bins {p['bins']}` over {s['source_episodes']} source episodes "
            f"(source fingerprint {p['source']['fingerprint']}); every parameter (detector, thresholds, "
            f"tracker, label rule) is in `{BUILD_INFO}`.",
        ]
    elif info is not None:
        s = info["summary"]
        failed = s["failed_slots"]
        p = info["plan"]
        args = (
            f"--tasks {' '.join(p['tasks'])} --episodes-per-task {p['episodes_per_task']} --seed {p['seed']} "
            f"--rolls {p['rolls']} --image-size {p['image_size']} --bins {p['bins']} --shard {p['shard']}"
        )
        lines += [
            "",
            "## Build",
            "",
            f"`endowam-build-dataset {args}`; every parameter (detector noise, tracker, "
            f"label rule, action noise) is in `{BUILD_INFO}`.",
            "",
            f"Expert attempts per kept trajectory: {s['attempts_per_trajectory']}; slots without a successful "
            f"demonstration: {len(failed)}{' ' + ', '.join(failed) if failed else ''}.",
        ]
    return "\n".join(lines)


def card_kwargs(root: Path) -> dict:
    """Keyword arguments of LeRobot's card template: what `push_to_hub(**card_kwargs(root))` takes."""
    return {
        "tags": ["endoscopy", "endomotion", "medical-robotics", "simulation"],
        "license": "apache-2.0",
        "paper": PAPER,
        "dataset_description": description(root, statistics(root)),
    }


def write_card(root: Path, repo_id: str) -> Path:
    from lerobot.datasets.io_utils import load_info
    from lerobot.datasets.utils import create_lerobot_dataset_card

    card = create_lerobot_dataset_card(
        dataset_info=load_info(Path(root)), repo_id=repo_id, **card_kwargs(root)
    )
    path = Path(root) / "README.md"
    card.save(str(path))
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="Write the EndoMotion dataset card (README.md) of a dataset folder."
    )
    p.add_argument("--root", required=True, type=Path)
    p.add_argument("--repo-id", required=True)
    args = p.parse_args(argv)
    stats = statistics(args.root)
    print(table(stats))
    print(json.dumps({"card": str(write_card(args.root, args.repo_id)), "statistics": stats}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
