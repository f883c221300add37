"""`endowam_recipe.json` beside a shipped checkpoint: the data it was trained on and what it cost.

Written by scripts/train_endowam.sh; endowam-benchmark copies it into the checkpoint's row of
results/benchmark.json (`meta.rows.<name>.recipe`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_endowam.endomotion.annotate import detector_noise_name
from lerobot_endowam.endomotion.fingerprint import dataset_fingerprint, file_digest


def label_options(plan: dict) -> dict:
    """The rule options a build's labels were made with where they differ from the defaults
    (LabelRule.record names only those; the same for every procedure)."""
    from lerobot_endowam.endomotion.labels import LATER_FIELDS

    rules = list(plan.get("labels", {}).values())
    return {k: v for k, v in (rules[0] if rules else {}).items() if k in LATER_FIELDS}


class NotReproducibleError(ValueError):
    """A build or training that no recipe command (scripts/recipe_lib.sh's variables) reproduces."""


def recipe_variables(data: dict, fast: bool = False) -> str:
    """The recipe variables (scripts/recipe_lib.sh) that reproduce a build's labels and the training
    where they differ from the defaults, as a command prefix ("" for the defaults). A build made
    with settings no variable sets (`--gains`, `--bins`, `--rolls`, a custom detector noise) is
    refused: no recipe command reproduces it."""
    from lerobot_endowam.endomotion.build import BuildConfig
    from lerobot_endowam.endomotion.labels import LabelRule

    fixed = {"bins": LabelRule.n_bins, "rolls": BuildConfig.rolls}
    if other := {k: data[k] for k, v in fixed.items() if data.get(k, v) != v}:
        raise NotReproducibleError(
            f"the build was made with {other} where the recipe always uses {fixed}; "
            "no recipe command reproduces it"
        )
    options = dict(data["label_options"])
    words = []
    if data["detector_noise"] != "off":
        if data["detector_noise"] != "realistic":
            raise NotReproducibleError(
                f"the build's detector noise ({data['detector_noise']}) is not one "
                "RECIPE_DETECTOR_NOISE names (off, realistic); no recipe command reproduces it"
            )
        words.append("RECIPE_DETECTOR_NOISE=realistic")
    if data["target_distance"] != "apparent":
        words.append(f"RECIPE_TARGET_DISTANCE={data['target_distance']}")
    if options.pop("wall_stop", True) is False:
        words.append("RECIPE_WALL_STOP=off")
    if options:
        raise NotReproducibleError(
            f"the build's labels use rule options {options} that no recipe variable sets "
            "(endowam-build-dataset --gains); no recipe command reproduces them"
        )
    if fast:
        words.append("RECIPE_FAST=on")
    return "".join(w + " " for w in words)


def trained_fast(checkpoint: Path) -> bool:
    """Whether a lerobot-train checkpoint's weights were trained the RECIPE_FAST way (compiled blocks
    under bfloat16 autocast), read from its own train_config.json: a resumed run trains as its
    first part did, whatever the environment of the resume says."""
    policy = json.loads((checkpoint / "train_config.json").read_text())["policy"]
    return bool(policy.get("use_amp")) and bool(policy.get("compile_model"))


def card(
    dataset: Path,
    heldout: Path,
    steps: int,
    episodes: int,
    train_seconds: int,
    batch_size: int = 16,
    command: str | None = None,
    fast: bool = False,
) -> dict:
    """`fast`: trained under RECIPE_FAST. The prefix names RECIPE_FAST only for the BC recipe's own
    command (None); a given command (DAgger, a baseline) trains as its own script says."""

    # The builds' own durations come from their summaries, so a resumed recipe reports what the
    # data cost when it was built, not the seconds it took to find it complete.
    def build(root: Path) -> dict:
        info = json.loads((root / "meta" / "endomotion_build.json").read_text())
        plan, summary = info["plan"], info["summary"]
        # The dataset's own totals: an aggregate (DAgger) holds its base's episodes too.
        totals = json.loads((root / "meta" / "info.json").read_text())
        return {
            "fingerprint": dataset_fingerprint(root),
            "episodes": totals["total_episodes"],
            "frames": totals["total_frames"],
            "episodes_per_task": plan["episodes_per_task"],
            "seed": plan["seed"],
            "rolls": plan["rolls"],
            "bins": plan["bins"],
            "detector_noise": detector_noise_name(plan["annotator"]["noise"]),
            # a build from before the field existed read the depth map
            "target_distance": plan["annotator"].get("target_distance", "depth"),
            "label_options": label_options(plan),
            "build_seconds": summary["seconds"],
        }

    data, held = build(dataset), build(heldout)
    data_seconds = round(data["build_seconds"] + held["build_seconds"])
    return {
        "dataset": data,
        "heldout": held,
        "commands": [
            recipe_variables(data, fast and command is None)
            + (
                command
                or f"RECIPE_STEPS={steps} RECIPE_EPISODES={episodes} RECIPE_BATCH={batch_size} "
                "./scripts/train_endowam.sh"
            )
        ],
        "steps": steps,
        "batch_size": batch_size,
        "fast": fast,
        "wall_seconds": {"data": data_seconds, "train": train_seconds, "total": data_seconds + train_seconds},
    }


def base_record(base: Path) -> dict:
    """What a fine-tune started from: its weights' digest and, for a shipped folder, its own recipe
    card; a lerobot-train checkpoint has none (its run's train_config.json is beside the weights)."""
    recipe = base / "endowam_recipe.json"
    return {
        "path": str(base),
        "weights": file_digest(base / "model.safetensors"),
        "recipe": json.loads(recipe.read_text()) if recipe.is_file() else None,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--dataset", type=Path, required=True)
    p.add_argument("--heldout", type=Path, required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--train-seconds", type=int, required=True)
    p.add_argument(
        "--data-seconds",
        type=int,
        default=None,
        help="the data stage of this invocation (seconds, when the builds were already complete)",
    )
    p.add_argument(
        "--command", default=None, help="the command that reproduces the checkpoint (default: the BC recipe)"
    )
    p.add_argument(
        "--base", type=Path, default=None, help="the checkpoint this one was fine-tuned from (DAgger)"
    )
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="the trained pretrained_model folder: whether it trained the RECIPE_FAST way is read "
        "from its train_config.json",
    )
    a = p.parse_args(argv)
    fast = a.checkpoint is not None and trained_fast(a.checkpoint)
    try:
        result = card(
            a.dataset, a.heldout, a.steps, a.episodes, a.train_seconds, a.batch_size, a.command, fast
        )
    except NotReproducibleError as e:
        p.error(str(e))
    if a.base is not None:
        result["fine_tuned_from"] = base_record(a.base)
    if a.data_seconds is not None:
        result["wall_seconds"]["data_stage_this_run"] = a.data_seconds
    a.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
