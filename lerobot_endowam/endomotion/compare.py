"""An annotated build against the privileged build of the same episodes (`endowam-annotate compare`),
and the table of the labelling rule's closed loop on each detector (`closed_loop_table`).

Episodes are matched by (procedure, source seed, roll) and frames by their index: `endowam-annotate
record-sim` records the rollouts `endowam-build-dataset` annotates from its renders, so frame i of
one is frame i of the other. Reported, on the recorded view (roll 0) and per procedure:

- label agreement: per axis, the share of frames labelled valid by both whose bins agree, overall
  and per phase (the privileged build's phase);
- validity: the share of the privileged build's valid frames the annotation also labels valid;
- OBB centre error: the median distance between the two boxes' centres, in view radii (the
  field of view's radius is 1), where both have a box (they may be different regions);
- track continuity: the share of frames lost (no live track, labels invalid) and coasting (a track
  but no detection in that frame), for both builds.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_env_endoscope.env import PHASES
from lerobot_env_endoscope.procedures import PROCEDURES

from . import schema
from .export import BUILD_INFO, is_dataset, read_frames

COLUMNS = [
    schema.PROCEDURE,
    schema.SOURCE_SEED,
    schema.ROLL_INDEX,
    "frame_index",
    schema.ACTION_BINS,
    schema.ACTION_VALID,
    schema.TARGET_OBB,
    schema.TARGET_VALID,
    schema.PHASE,
]


def _frames(root: Path) -> dict[tuple[int, int, int], dict[str, np.ndarray]]:
    if not is_dataset(root) or not (Path(root) / BUILD_INFO).is_file():
        raise ValueError(f"{root} is not an EndoMotion dataset (no {BUILD_INFO})")
    f = read_frames(root, COLUMNS)
    roll0 = f[schema.ROLL_INDEX][:, 0] == 0
    keys = np.stack([f[schema.PROCEDURE][:, 0], f[schema.SOURCE_SEED][:, 0]], 1)[roll0]
    out = {}
    for key in {tuple(k) for k in keys.tolist()}:
        sel = roll0 & (f[schema.PROCEDURE][:, 0] == key[0]) & (f[schema.SOURCE_SEED][:, 0] == key[1])
        order = np.argsort(f["frame_index"][sel][:, 0])
        out[key] = {c: f[c][sel][order] for c in COLUMNS}
    return out


def _continuity(ep: dict) -> tuple[int, int]:
    valid = ep[schema.ACTION_VALID][:, 0] > 0
    detected = ep[schema.TARGET_VALID][:, 0] > 0
    return int((~valid).sum()), int((valid & ~detected).sum())


def compare(privileged: Path, annotated: Path) -> dict:
    """The agreement of `annotated` with `privileged`, per procedure (see the module doc)."""
    a, p = _frames(annotated), _frames(privileged)
    shared = sorted(set(a) & set(p))
    if not shared:
        raise ValueError(
            f"{annotated} and {privileged} share no episode (procedure, source seed): annotate the "
            "`endowam-annotate record-sim` recording of the privileged build's --episodes-per-task and --seed"
        )
    out = {}
    for proc in sorted({k[0] for k in shared}):
        agree = np.zeros(3)
        both = 0
        phase_agree = {ph: [0, 0] for ph in PHASES}
        valid_p = valid_pa = 0
        errors = []
        lost = {"annotated": 0, "privileged": 0}
        coast = {"annotated": 0, "privileged": 0}
        frames = 0
        for key in (k for k in shared if k[0] == proc):
            ea, ep = a[key], p[key]
            n = min(len(ea["frame_index"]), len(ep["frame_index"]))
            if len(ea["frame_index"]) != len(ep["frame_index"]):
                raise ValueError(
                    f"episode {PROCEDURES[proc]} seed {key[1]} has {len(ea['frame_index'])} frames in "
                    f"{annotated} and {len(ep['frame_index'])} in {privileged}: not the same recording"
                )
            frames += n
            va = ea[schema.ACTION_VALID][:, 0] > 0
            vp = ep[schema.ACTION_VALID][:, 0] > 0
            ok = va & vp
            same = ea[schema.ACTION_BINS] == ep[schema.ACTION_BINS]  # (n, 3)
            agree += same[ok].sum(0)
            both += int(ok.sum())
            phase = ep[schema.PHASE][:, 0].astype(int)
            for i, ph in enumerate(PHASES):
                sel = ok & (phase == i)
                phase_agree[ph][0] += int(same[sel].all(1).sum())
                phase_agree[ph][1] += int(sel.sum())
            valid_p += int(vp.sum())
            valid_pa += int(ok.sum())
            boxes = (ea[schema.TARGET_OBB][:, 2] > 0) & (ep[schema.TARGET_OBB][:, 2] > 0)
            d = ea[schema.TARGET_OBB][boxes, :2] - ep[schema.TARGET_OBB][boxes, :2]
            errors.extend((2.0 * np.hypot(d[:, 0], d[:, 1])).tolist())  # image fraction -> view radii
            for name, ep_ in (("annotated", ea), ("privileged", ep)):
                lo, co = _continuity(ep_)
                lost[name] += lo
                coast[name] += co
        out[PROCEDURES[proc]] = {
            "episodes": sum(1 for k in shared if k[0] == proc),
            "frames": frames,
            "label_agreement": {
                ax: round(float(agree[i] / both), 4) if both else None
                for i, ax in enumerate(schema.ACTION_NAMES)
            },
            "label_agreement_all_axes_by_phase": {
                ph: round(c / t, 4) if t else None for ph, (c, t) in phase_agree.items()
            },
            "valid_recall": round(valid_pa / valid_p, 4) if valid_p else None,
            "obb_centre_error_median": round(float(np.median(errors)), 4) if errors else None,
            "obb_centre_error_p90": round(float(np.percentile(errors, 90)), 4) if errors else None,
            "lost_rate": {k: round(v / frames, 4) for k, v in lost.items()},
            "coasting_rate": {k: round(v / frames, 4) for k, v in coast.items()},
        }
    return out


def table(results: dict[str, dict]) -> str:
    """Markdown: one row per (annotated build, procedure)."""
    rows = [
        "| annotation | procedure | episodes | frames | agree insertion | agree roll | agree bending | "
        "agree all, entrance / traversal / localization | valid recall | OBB centre error (median, p90) | "
        "lost (annotated / privileged) | coasting (annotated / privileged) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def pct(v):
        return "n/a" if v is None else f"{100 * v:.1f}%"

    for name, per in results.items():
        for proc, r in sorted(per.items(), key=lambda kv: PROCEDURES.index(kv[0])):
            la, ph = r["label_agreement"], r["label_agreement_all_axes_by_phase"]
            err = r["obb_centre_error_median"]
            rows.append(
                f"| {Path(name).name} | {proc} | {r['episodes']} | {r['frames']} | {pct(la['insertion'])} | "
                f"{pct(la['roll'])} | {pct(la['bending'])} | "
                f"{' / '.join(pct(ph[p]) for p in PHASES)} | {pct(r['valid_recall'])} | "
                f"{'n/a' if err is None else f'{err:.3f}, {r["obb_centre_error_p90"]:.3f}'} | "
                f"{pct(r['lost_rate']['annotated'])} / {pct(r['lost_rate']['privileged'])} | "
                f"{pct(r['coasting_rate']['annotated'])} / {pct(r['coasting_rate']['privileged'])} |"
            )
    return "\n".join(rows)


def closed_loop_table(runs: dict[str, dict]) -> str:
    """Markdown of `endowam-analyze rule_closed_loop --out`'s runs: one row per (what steered the
    labelling rule, procedure), its success, the count of each failure, and the share of steps (mean
    over episodes) whose chosen region was detected, coasted on its track, or had no track."""
    from lerobot_env_endoscope.env import OUTCOMES

    ends = [o for o in OUTCOMES if o not in ("running", "success")]
    rows = [
        "| steered by | procedure | seeds | success | "
        + " | ".join(o.replace("_", " ") for o in ends)
        + " | detected steps | lost steps | coasting steps | mean steps |",
        "|---|---|---|---|" + "---|" * len(ends) + "---|---|---|---|",
    ]
    for name, run in runs.items():
        first, count = run["seeds"]
        for proc, r in sorted(run["procedures"].items(), key=lambda kv: PROCEDURES.index(kv[0])):
            rows.append(
                f"| {name} | {proc} | {first}-{first + count - 1} | "
                f"{r['outcomes']['success']} / {r['episodes']} ({100 * r['success_rate']:.1f}%) | "
                + " | ".join(str(r["outcomes"][o]) for o in ends)
                + f" | {100 * r['detection_rate']:.1f}% | {100 * r['lost_rate']:.1f}% | "
                f"{100 * r['coasting_rate']:.1f}% | {r['mean_steps']:.0f} |"
            )
    return "\n".join(rows)
