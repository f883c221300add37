"""Can the insertion depth tell the instructed target from its look-alike?

In esophagoscopy and ERCP the target and its look-alike sit on the same lumen, and the
instruction names the target by order (the "proximal" / "distal" lesion, before or after the
polyp; the major papilla, with the minor one 18-26 mm before it), which one frame does not show.
The scope's insertion reading (`agent_pos[0]`, EndoWAM's `observation.state` token) grows with
the distance the tip has come. This reads, from the env's anatomy generator alone (no rendering),
where the two landmarks lie along the lumen past its orifice, and finds per instruction the one
depth threshold that puts the most lumens' target on the instructed side and their look-alike on
the other: the share it separates is what a per-frame learner given the depth could read.

    endowam-analyze landmark_order --seeds 3000 1000 --out results/analysis/landmark_order.json

The episode's start lies 22-30 mm before the orifice (`EndoscopeEnv._initial_pose`), so the
insertion reading there is the depth past the orifice plus that offset (8 mm of spread the
threshold does not see). Ureteroscopy is refused: its look-alike lies in another calyx, named by
the branch, not by order along the lumen.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

ORDERED_TASKS = ("esophagoscopy", "ercp")


def landmark_depths(task: str, seeds: range) -> list[dict]:
    """Per lumen: its instruction's choice and the target's and look-alike's arc length past the
    orifice (mm), from `build_lumen` with each seed's generator."""
    from lerobot_env_endoscope.anatomy import build_lumen
    from lerobot_env_endoscope.procedures import check_task

    if task not in ORDERED_TASKS:
        raise ValueError(
            f"{task!r}: the look-alike is told apart by order only in {ORDERED_TASKS} "
            "(ureteroscopy's lies in another calyx, named by the branch)"
        )
    spec = check_task(task)
    rows = []
    for seed in seeds:
        lumen = build_lumen(spec, np.random.default_rng(seed))
        target = lumen.target
        lookalike = next(lm for lm in lumen.landmarks if not lm.is_target)
        if target.tube != "main" or lookalike.tube != "main":
            raise ValueError(f"{task} seed {seed}: a landmark off the main lumen; its depth is not an order")
        rows.append(
            {
                "seed": seed,
                "choice": lumen.target_choice,
                "target_mm": target.s - lumen.entrance_s,
                "lookalike_mm": lookalike.s - lumen.entrance_s,
            }
        )
    return rows


def best_threshold(target_mm: np.ndarray, lookalike_mm: np.ndarray, step_mm: float = 0.5) -> dict:
    """The depth T that separates the most lumens: target before T and look-alike after it when
    the target comes first on average, the other way round otherwise."""
    first = bool(target_mm.mean() < lookalike_mm.mean())
    lo, hi = float(min(target_mm.min(), lookalike_mm.min())), float(max(target_mm.max(), lookalike_mm.max()))
    best_share, best_t = -1.0, lo
    for t in np.arange(lo, hi + step_mm, step_mm):
        ok = (target_mm < t) & (lookalike_mm > t) if first else (target_mm > t) & (lookalike_mm < t)
        if ok.mean() > best_share:
            best_share, best_t = float(ok.mean()), float(t)
    return {"target_first": first, "threshold_mm": best_t, "separated": best_share}


def summary(task: str, seeds: range) -> dict:
    rows = landmark_depths(task, seeds)
    out = {}
    for choice in sorted({r["choice"] for r in rows}):
        sel = [r for r in rows if r["choice"] == choice]
        t = np.array([r["target_mm"] for r in sel])
        d = np.array([r["lookalike_mm"] for r in sel])
        out[choice] = {
            "lumens": len(sel),
            "target_mm": [float(t.min()), float(t.max())],
            "lookalike_mm": [float(d.min()), float(d.max())],
            **best_threshold(t, d),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="endowam-analyze landmark_order", description=__doc__.split("\n")[0])
    p.add_argument(
        "--seeds",
        nargs=2,
        type=int,
        default=(3000, 1000),
        metavar=("START", "COUNT"),
        help="lumens from these seeds (development seeds by default)",
    )
    p.add_argument("--out", type=Path, default=None, help="also write the numbers to this JSON file")
    args = p.parse_args(argv)
    start, count = args.seeds
    if count < 1 or start < 0:
        p.error("--seeds START COUNT: START >= 0, COUNT >= 1")
    seeds = range(start, start + count)
    result = {
        "seeds": [start, start + count - 1],
        "tasks": {task: summary(task, seeds) for task in ORDERED_TASKS},
    }
    for task, per_choice in result["tasks"].items():
        for choice, r in per_choice.items():
            print(
                f"{task:13s} {choice:8s} {r['lumens']:4d} lumens: target {r['target_mm'][0]:.0f}-{r['target_mm'][1]:.0f} mm, "
                f"look-alike {r['lookalike_mm'][0]:.0f}-{r['lookalike_mm'][1]:.0f} mm past the orifice; "
                f"one threshold at {r['threshold_mm']:.1f} mm separates {100 * r['separated']:.1f} %"
            )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
