"""The learning curve of a `lerobot-train` run: offline accuracy and closed-loop success per checkpoint.

For every checkpoint `<train_dir>/checkpoints/<step>/pretrained_model` of a run of EndoWAM or of a
baseline with continuous actions (ACT):

- offline: per-axis accuracy of the executed action (chunk position 0) and of the whole chunk
  against the labels of held-out EndoMotion episodes (a build from seeds the training never saw),
  through LeRobot's pre-processor and the policy's own inference path (EndoWAM's argmax bins; a
  baseline's commands through its post-processor, binned with the labels' edges);
- closed loop: `lerobot-eval` on development seeds (3000+, never the protocol's 1000-1999), all
  procedures in one call, success and failure kind per procedure from `--env.outcome_log`.

Results are cached per checkpoint in `<out>.json`, so a rerun evaluates only new checkpoints;
`<out>.png` draws both curves. `endowam-learning-curve --help` has the flags.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import torch

from ..endomotion.fingerprint import file_digest
from ..plugin import register
from .catalog import PROCEDURES
from .runner import EvalRun, eval_job, read_eval, run_jobs

DEV_SEED = 3000  # development seeds: every choice is made on these, never on the protocol's


def checkpoints(train_dir: Path) -> list[tuple[int, Path]]:
    """(step, pretrained_model dir) of a lerobot-train output folder, by step."""
    found = []
    for d in sorted((Path(train_dir) / "checkpoints").glob("[0-9]*")):
        model = d / "pretrained_model"
        if (model / "model.safetensors").is_file():
            found.append((int(d.name), model))
    if not found:
        raise FileNotFoundError(f"no checkpoints/<step>/pretrained_model with weights under {train_dir}")
    return found


def _heldout_batches(config, root: Path, max_samples: int, batch_size: int):
    """Raw (not preprocessed) batches of up to `max_samples` frames of an EndoMotion build, evenly
    spaced, loaded as lerobot-train loads them for `config` (its delta timestamps)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/heldout", root=root)
    ds = LeRobotDataset("local/heldout", root=root, delta_timestamps=resolve_delta_timestamps(config, meta))
    idx = np.linspace(0, len(ds) - 1, min(max_samples, len(ds))).round().astype(int)
    for start in range(0, len(idx), batch_size):
        yield torch.utils.data.default_collate([ds[int(i)] for i in idx[start : start + batch_size]])


def _frame_columns(batch: dict, hit, labels, valid, now: int = 0) -> dict:
    """The per-frame columns every policy's pass records (see `heldout_frames`); `now` is the
    current frame's position among the observation keys' delta indices (`current_frame_index`)."""
    from lerobot_endowam.endomotion.schema import (
        PHASE,
        PROCEDURE,
        SOURCE_SEED,
        STATE,
        TARGET_OBB,
        TARGET_VALID,
    )
    from lerobot_endowam.policies.endowam.core import per_frame
    from lerobot_endowam.policies.endowam.grounding import obb_regression_target

    b = len(labels)
    out = {
        "hit": hit.float(),
        "valid": valid,
        "bins": labels,
        "phase": per_frame(batch, PHASE)[:, now].float(),
        "box_valid": per_frame(batch, TARGET_VALID)[:, now],
        "state": batch[STATE].reshape(b, -1, 3)[:, now],
        "frame": per_frame(batch, "frame_index")[:, 0],  # not an observation key: the current frame's
        "obb": obb_regression_target(batch[TARGET_OBB].reshape(b, -1, 5)[:, now].float()),
    }
    for key, name in ((PROCEDURE, "proc"), (SOURCE_SEED, "seed")):  # builder datasets record them
        if key in batch:
            out[name] = per_frame(batch, key)[:, 0]
    return out


def heldout_frames(
    policy, preprocessor, root: Path, max_samples: int, batch_size: int = 64
) -> dict[str, np.ndarray]:
    """One inference pass of `policy` over up to `max_samples` frames of an EndoMotion build (evenly
    spaced), loaded as lerobot-train loads them. Per frame, as numpy arrays: `hit` and `valid`
    (K, 3) (the predicted bin is the label's, the label counts), `bins` (K, 3) labels, the current
    frame's `phase`, `box_valid`, `state`, `frame` index (`proc`, `seed` where the build records
    them), the annotated box `obb`
    (6, as `obb_regression_target` writes it), and with a box head its prediction `pred` (6) and
    `box_err`, the centre distance in view units (FOV radius 1); with a region-map head `map_err`,
    the same distance for the centre of the map's peak blob (`grounding.map_centre`); with
    `map_conditioning`, `hit_annotated_map` (K, 3): `hit` with the annotated box's coverage in the map's
    place where the frame has one (`box_occupancy`, the map's training target), what this action
    expert would do with a perfect map."""
    from lerobot_endowam.endomotion.schema import TARGET_OBB, TARGET_VALID
    from lerobot_endowam.policies.endowam.core import per_frame
    from lerobot_endowam.policies.endowam.grounding import map_centre, with_annotated_region
    from lerobot_endowam.policies.endowam.modeling_endowam import chunk_labels

    box_head = policy.model.box_head  # None without lambda_box
    map_head = policy.model.region_map_head  # None without lambda_region_map
    cols: dict[str, list] = {}
    with torch.inference_mode():
        for batch in _heldout_batches(policy.config, root, max_samples, batch_size):
            labels, valid = chunk_labels(batch, policy.config.n_bins)
            feats, state = policy.features(preprocessor(batch))
            with (
                policy.precision()
            ):  # = predict_logits, sharing H (and the map, which it reads with map_conditioning)
                maps = None if map_head is None else map_head.predict(feats).float()
                pred = policy.model.action_logits(feats, state, maps).argmax(-1)
                boxes = None if box_head is None else box_head.predict(feats)[:, 0].float()
                if policy.config.map_conditioning:
                    has_box = per_frame(batch, TARGET_VALID)[:, 0] > 0.5
                    mixed = with_annotated_region(maps, batch[TARGET_OBB][:, 0], has_box)
                    pred_annotated = policy.model.action_logits(feats, state, mixed).argmax(-1)
            out = _frame_columns(batch, pred == labels, labels, valid)
            if policy.config.map_conditioning:
                out["hit_annotated_map"] = (pred_annotated == labels).float()
            centres = None if maps is None else map_centre(maps)
            centre = batch[TARGET_OBB][:, 0, :2].float()  # the annotated box's
            if box_head is not None:
                out["pred"] = boxes
                out["box_err"] = 2.0 * torch.linalg.vector_norm(boxes[:, :2] - centre, dim=-1)
            if centres is not None:
                out["map_err"] = 2.0 * torch.linalg.vector_norm(centres - centre, dim=-1)
            for k, v in out.items():
                cols.setdefault(k, []).append(v)
    return {k: torch.cat(v).numpy() for k, v in cols.items()}


def dataset_bins(root: Path) -> int:
    """The bins per axis an EndoMotion build was labelled with (meta/endomotion_build.json)."""
    from lerobot_endowam.endomotion.labels import LabelRule

    build = Path(root) / "meta" / "endomotion_build.json"
    plan = json.loads(build.read_text()).get("plan", {}) if build.is_file() else {}
    return int(plan.get("bins", LabelRule.n_bins))


def baseline_heldout_frames(checkpoint: Path, root: Path, max_samples: int, batch_size: int = 64) -> dict:
    """`heldout_frames` for a policy with continuous actions (ACT, Diffusion Policy): its action chunk
    for the current frame (from its observation history where it has one: LeRobot's policies read a
    dataset batch at their own delta indices), through its own pre- and post-processor, binned with
    the labels' edges (`action_labels`, the build's bins), against the labels of the actions from the
    current step on."""
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from lerobot_endowam.policies.endowam.modeling_endowam import action_labels, chunk_labels

    register()
    policy = get_policy_class(policy_type(checkpoint)).from_pretrained(checkpoint).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    n_bins, now = dataset_bins(root), current_action_index(policy.config)
    cols: dict[str, list] = {}
    with torch.inference_mode():
        for batch in _heldout_batches(policy.config, root, max_samples, batch_size):
            labels, valid = (t[:, now:] for t in chunk_labels(batch, n_bins))
            policy.reset()  # empty observation queues: the policy reads the batch's own history
            chunk = post(policy.predict_action_chunk(pre(dict(batch))))  # (B, K', 3) env commands
            k = min(chunk.shape[1], labels.shape[1])
            pred = action_labels(chunk[:, :k].float(), n_bins)[0]
            out = _frame_columns(
                batch, pred == labels[:, :k], labels[:, :k], valid[:, :k], current_frame_index(policy.config)
            )
            for key, v in out.items():
                cols.setdefault(key, []).append(v)
    return {k: torch.cat(v).numpy() for k, v in cols.items()}


def current_action_index(config) -> int:
    """Where the current step's action sits in the chunk a dataset batch loads for `config`: 0 for
    ACT and EndoWAM, n_obs_steps - 1 for Diffusion Policy (its actions start with the history's)."""
    indices = list(config.action_delta_indices)
    if 0 not in indices:
        raise ValueError(
            f"{config.type}'s action_delta_indices {indices[:4]}... do not include the current step 0"
        )
    return indices.index(0)


def current_frame_index(config) -> int:
    """The current frame's position among the delta indices a batch loads observations at (0 when
    it loads the current frame alone; n_obs_steps - 1 for Diffusion Policy's history)."""
    indices = config.observation_delta_indices
    return 0 if indices is None else list(indices).index(0)


def policy_type(checkpoint: Path) -> str:
    """The `type` of a pretrained_model folder's config.json (endowam, act, ...)."""
    return json.loads((Path(checkpoint) / "config.json").read_text())["type"]


def offline_accuracy(
    checkpoint: Path, heldout_root: Path, max_samples: int = 1024, batch_size: int = 64
) -> dict:
    """Per-axis accuracy of the predicted bins on held-out frames (evenly spaced over the dataset):
    EndoWAM's argmax bins, or a continuous policy's commands binned like the labels."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_endowam.policies.endowam.action_expert import AXES
    from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy
    from lerobot_env_endoscope.env import PHASES

    if policy_type(checkpoint) == "endowam":
        policy = EndoWAMPolicy.from_pretrained(checkpoint).eval()
        pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
        f = heldout_frames(policy, pre, heldout_root, max_samples, batch_size)
    else:
        f = baseline_heldout_frames(checkpoint, heldout_root, max_samples, batch_size)
    valid = f["valid"].astype(np.float64)  # counts and rates in float64, as they are recorded
    scored = f["hit"].astype(np.float64) * valid
    hits, counts = scored.sum(0), valid.sum(0)  # (K, 3)
    # The executed action (chunk position 0) per phase of the current frame: the final approach is a
    # small share of the frames, so the overall accuracy can hide that the policy misses it.
    phase = f["phase"].round().astype(int)
    # With `map_conditioning`: the same with the annotated region in the map's place (`heldout_frames`).
    annotated = f["hit_annotated_map"].astype(np.float64) * valid if "hit_annotated_map" in f else None
    # With a current-region box head: how far its box centre is from the annotated one (view units,
    # FOV radius 1), per phase: whether H knows where the region (the lumen, then the target) is.
    seen = f["box_valid"] > 0.5
    by_phase = {}
    for p, name in enumerate(PHASES):
        here = phase == p
        n, hit = valid[here, 0].sum(0), scored[here, 0].sum(0)
        by_phase[name] = {
            "labels": int(n[0]),
            **{f"acc_{a}": float(hit[i] / max(n[i], 1)) for i, a in enumerate(AXES)},
            **_centre_errors(f, "box_err", "box", here & seen),
            **_centre_errors(f, "map_err", "map", here & seen),
            **({} if annotated is None else _accuracies(annotated[here, 0].sum(0), n, "_annotated_map")),
        }
    first = hits[0] / np.maximum(counts[0], 1)
    chunk = hits.sum(0) / np.maximum(counts.sum(0), 1)
    extra = {} if annotated is None else _accuracies(annotated[:, 0].sum(0), counts[0], "_annotated_map")
    return {
        "samples": len(f["phase"]),
        **{f"acc_{a}": float(first[i]) for i, a in enumerate(AXES)},
        **{f"acc_{a}_chunk": float(chunk[i]) for i, a in enumerate(AXES)},
        **extra,
        "by_phase": by_phase,
    }


def _accuracies(hits: np.ndarray, counts: np.ndarray, suffix: str) -> dict:
    """(3,) hits and label counts -> {acc_<axis><suffix>: rate}."""
    from lerobot_endowam.policies.endowam.action_expert import AXES

    return {f"acc_{a}{suffix}": float(hits[i] / max(counts[i], 1)) for i, a in enumerate(AXES)}


def _centre_errors(f: dict, column: str, name: str, rows: np.ndarray) -> dict:
    """Median and 90th percentile of a centre-error column over rows, and how many: {} where the
    checkpoint has no such head or no row has a detected region. The box head's keys keep the names
    runs recorded before the region map existed (`box_centre_error_median`, `boxes`)."""
    errs = f[column][rows].astype(np.float64) if column in f else np.zeros(0)
    if not len(errs):
        return {}
    count = "boxes" if name == "box" else f"{name}s"
    return {
        f"{name}_centre_error_median": float(np.median(errs)),
        f"{name}_centre_error_p90": float(np.percentile(errs, 90)),
        count: len(errs),
    }


def closed_loop(
    checkpoint: Path,
    out_dir: Path,
    episodes: int,
    seed: int = DEV_SEED,
    tasks: tuple[str, ...] = PROCEDURES,
    batch_size: int = 8,
    env_version: str = "v0",
) -> dict:
    """lerobot-eval on `episodes` seeds per procedure from `seed` of the env's `env_version`; per
    procedure success and outcomes."""
    if seed < 2000 and seed + episodes > 1000:
        raise ValueError(
            f"seeds {seed}..{seed + episodes - 1} overlap the evaluation protocol's 1000-1999; "
            f"the learning curve uses development seeds ({DEV_SEED}+)"
        )
    run = EvalRun(
        policy_type(checkpoint),
        None,
        out_dir,
        episodes,
        tasks,
        seed=seed,
        batch_size=min(batch_size, episodes),
        env_version=env_version,
    )
    # The runner skips a finished evaluation (and starts a half-written one over); the weights a
    # finished one evaluated are stamped beside it, so a retrained checkpoint at the same step is
    # never credited with the old weights' rollouts.
    stamp, weights = out_dir / "weights.txt", file_digest(checkpoint / "model.safetensors")
    if run.complete() and (not stamp.is_file() or stamp.read_text().strip() != weights):
        raise ValueError(
            f"{out_dir} holds a finished lerobot-eval of other weights than {checkpoint} (or of "
            "unrecorded ones); move it away to evaluate these (nothing is deleted)"
        )
    job = eval_job(run, None, checkpoint, "cpu", out_dir.parent)
    job.log = out_dir.parent / f"{out_dir.name}.log"
    run_jobs([job], parallel=1, desc=f"eval {checkpoint.parent.name}", cpus=1)
    if job.status not in ("ok", "skipped"):
        raise RuntimeError(f"lerobot-eval failed for {checkpoint}; see {job.log}")
    stamp.write_text(weights + "\n")
    per_task = read_eval(run)
    total = sum(r["success"] for r in per_task.values())
    return {
        "seeds": [seed, seed + episodes - 1],
        "per_task": per_task,
        "success_rate": {t: r["success"] / r["trials"] for t, r in per_task.items()},
        "average": total / (episodes * len(tasks)),
    }


def curve(
    train_dir: Path,
    heldout_root: Path,
    out: Path,
    episodes: int = 8,
    seed: int = DEV_SEED,
    max_samples: int = 1024,
    label: str = "endowam",
    work: Path = Path("outputs/learning_curve"),
    step_offset: int = 0,
    refresh_offline: bool = False,
    env_version: str = "v0",
) -> dict:
    """Evaluate every checkpoint not in `<out>.json` yet; write the JSON and the PNG (lerobot-eval's
    folders and logs go to `work`). `step_offset`: the steps the run started from (a fine-tune, e.g.
    DAgger from a 6000-step checkpoint, is drawn where it continues that curve). `refresh_offline`:
    recompute the offline accuracy of the checkpoints already there (the same weights), keeping their
    closed-loop results: the offline measures this version records, for seconds, not an eval."""
    if step_offset < 0:
        raise ValueError(f"step_offset must be >= 0, got {step_offset}")
    out_json = out.with_suffix(".json")
    result = json.loads(out_json.read_text()) if out_json.exists() else {}
    kind = policy_type(checkpoints(train_dir)[0][1])
    run = result.setdefault(
        label,
        {
            "policy": kind,
            "train_dir": _rel(train_dir),
            "heldout": _rel(heldout_root),
            "dev_seeds": [seed, seed + episodes - 1],
            "checkpoints": {},
            **({"step_offset": step_offset} if step_offset else {}),
            **({"env_version": env_version} if env_version != "v0" else {}),
        },
    )
    if run.get("env_version", "v0") != env_version:
        raise ValueError(
            f"{out_json} holds {label!r} evaluated on {run.get('env_version', 'v0')}, not {env_version}; "
            "use another --label"
        )
    if run.get("policy", "endowam") != kind:
        raise ValueError(
            f"{out_json} holds {label!r} (policy {run.get('policy', 'endowam')}) but {train_dir} trains "
            f"policy {kind}; use another --label"
        )
    if run.get("train_dir") not in (None, _rel(train_dir)):
        raise ValueError(
            f"{out_json} holds {label!r} from {run['train_dir']}, not {_rel(train_dir)}; use another "
            "--label (a run's rows are never mixed with another's)"
        )
    if run.get("step_offset", 0) != step_offset:
        raise ValueError(
            f"{out_json} holds {label!r} with step_offset {run.get('step_offset', 0)}, not {step_offset}; "
            "use another --label"
        )
    rows = run["checkpoints"]
    for step, ckpt in checkpoints(train_dir):
        key, weights = str(step + step_offset), file_digest(ckpt / "model.safetensors")
        cached = rows.get(key, {})
        if cached.get("weights") == weights and cached.get("closed_loop", {}).get("seeds") == [
            seed,
            seed + episodes - 1,
        ]:
            if not refresh_offline:
                continue
            row = {**cached, "offline": offline_accuracy(ckpt, heldout_root, max_samples)}
        else:
            row = {"weights": weights, "offline": offline_accuracy(ckpt, heldout_root, max_samples)}
            row["closed_loop"] = closed_loop(
                ckpt, work / label / f"step{step + step_offset:06d}", episodes, seed, env_version=env_version
            )
        rows[key] = row
        out_json.parent.mkdir(parents=True, exist_ok=True)
        out_json.write_text(json.dumps(result, indent=2) + "\n")  # after every checkpoint: resumable
    plot(result, out.with_suffix(".png"))
    return result


def best_checkpoint(curve_json: Path, label: str, train_dir: Path) -> tuple[int, Path]:
    """The checkpoint of `train_dir` that succeeds most on the development seeds, as `label`'s rows of
    `curve_json` (written by `curve`) record it: (its step in the run, its pretrained_model dir). Ties
    go to the later step (more training for the same dev result). Only rows whose weights are the
    checkpoint's count; a checkpoint without one (not evaluated yet) is an error, not skipped."""
    run = json.loads(Path(curve_json).read_text()).get(label)
    if run is None:
        raise ValueError(
            f"{curve_json} holds no run {label!r}; run endowam-learning-curve --label {label} first"
        )
    offset, rows = run.get("step_offset", 0), run["checkpoints"]
    scored = []
    for step, ckpt in checkpoints(train_dir):
        row = rows.get(str(step + offset))
        if row is None or row.get("weights") != file_digest(ckpt / "model.safetensors"):
            raise ValueError(
                f"{label!r} in {curve_json} has no closed-loop result for {ckpt} (step {step}); "
                "run endowam-learning-curve on this train dir first"
            )
        scored.append((row["closed_loop"]["average"], step, ckpt))
    _, step, ckpt = max(scored, key=lambda t: (t[0], t[1]))
    return step, ckpt


def main(argv: list[str] | None = None) -> int:
    """`python -m lerobot_endowam.benchmark.learning_curve --best JSON LABEL TRAIN_DIR`: print the
    dev-best checkpoint's step and folder (for scripts that ship it)."""
    import argparse

    p = argparse.ArgumentParser(description=main.__doc__)
    p.add_argument("--best", nargs=3, metavar=("JSON", "LABEL", "TRAIN_DIR"), required=True)
    args = p.parse_args(argv)
    curve_json, label, train_dir = args.best
    try:
        step, ckpt = best_checkpoint(Path(curve_json), label, Path(train_dir))
    except (ValueError, FileNotFoundError) as e:
        p.error(str(e))
    print(step, ckpt)
    return 0


AXIS_STYLES = {"insertion": "-", "roll": "--", "bending": ":"}
TASK_MARKERS = dict(zip(PROCEDURES, ("^", "s", "D"), strict=True))
OUTCOME_COLORS = {
    "success": "tab:green",
    "wall_impaction": "tab:orange",
    "lumen_loss": "tab:purple",
    "timeout": "tab:red",
}


def plot(result: dict, path: Path) -> Path:
    """Four panels: held-out accuracy (all frames, localization frames), dev-seed success, how the
    dev episodes ended. One colour per run, one line style per axis (one marker per procedure), the
    keys in two compact legends under the panels, so that many runs stay readable."""
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    fig = Figure(figsize=(21, 5.4))  # no pyplot: no global backend state
    FigureCanvasAgg(fig)
    ax1, ax4, ax2, ax3 = fig.subplots(1, 4)
    # tab10 then tab20's light shades: 20 runs before two share a colour
    palette = [f"C{i}" for i in range(10)] + [matplotlib.colormaps["tab20"](2 * i + 1) for i in range(10)]
    colors = {label: palette[i % len(palette)] for i, label in enumerate(result)}
    for label, run in result.items():
        c = colors[label]
        steps = sorted(int(s) for s in run["checkpoints"])
        rows = [run["checkpoints"][str(s)] for s in steps]
        # Rows evaluated before the per-phase split was recorded have no localization point.
        local = [
            (s, r["offline"]["by_phase"]["localization"])
            for s, r in zip(steps, rows, strict=True)
            if "by_phase" in r["offline"]
        ]
        for axis, style in AXIS_STYLES.items():
            ax1.plot(steps, [r["offline"][f"acc_{axis}"] for r in rows], style, color=c, marker="o", ms=3)
            if local:
                ax4.plot(
                    [s for s, _ in local],
                    [row[f"acc_{axis}"] for _, row in local],
                    style,
                    color=c,
                    marker="o",
                    ms=3,
                )
        for task, marker in TASK_MARKERS.items():
            ax2.plot(
                steps,
                [100 * r["closed_loop"]["success_rate"].get(task, np.nan) for r in rows],
                marker,
                color=c,
                alpha=0.5,
                ms=4,
            )
        ax2.plot(steps, [100 * r["closed_loop"]["average"] for r in rows], "-", color=c, lw=2)
    # How the dev-seed episodes ended, checkpoint by checkpoint: why a target is missed. Every EndoWAM
    # run whose steps do not repeat an earlier run's (a fine-tune continues the curve; a side run
    # stopped at a step the main run also has is left to the other panels); baselines (runs of
    # another policy, older runs recorded no policy and are EndoWAM's) are left to the other panels.
    steps, rows = [], []
    for _, run in sorted(result.items(), key=lambda kv: kv[0] != "endowam"):  # the main run first
        if run.get("policy", "endowam") != "endowam":
            continue
        for s in sorted(int(k) for k in run["checkpoints"]):
            if s not in steps:
                steps.append(s)
                rows.append(run["checkpoints"][str(s)]["closed_loop"]["per_task"].values())
    gap = min((b - a for a, b in itertools.pairwise(sorted(steps))), default=1)
    bottom = np.zeros(len(steps))
    for kind, color in OUTCOME_COLORS.items():
        n = np.array([sum(t["outcomes"][kind] for t in row) for row in rows], dtype=float)
        ax3.bar(steps, n, width=0.6 * gap, bottom=bottom, label=kind, color=color)
        bottom += n
    ax1.set(
        xlabel="training step",
        ylabel="accuracy (held-out episodes)",
        title="offline, executed action",
        ylim=(0, 1),
    )
    ax4.set(
        xlabel="training step",
        ylabel="accuracy (held-out localization frames)",
        title="offline, executed action, final approach",
        ylim=(0, 1),
    )
    ax2.set(
        xlabel="training step",
        ylabel="success %",
        title="closed loop, development seeds (line: average)",
        ylim=(0, 100),
    )
    ax3.set(
        xlabel="training step",
        ylabel="episodes (all procedures)",
        title="how the dev-seed episodes ended (EndoWAM)",
    )
    for ax in (ax1, ax4, ax2, ax3):
        ax.grid(alpha=0.3)
    ax3.legend(fontsize=8)
    runs = [Line2D([], [], color=colors[label], lw=2, label=label) for label in result]
    keys = [Line2D([], [], color="k", ls=style, label=axis) for axis, style in AXIS_STYLES.items()]
    keys += [Line2D([], [], color="k", ls="", marker=m, label=task) for task, m in TASK_MARKERS.items()]
    fig.legend(
        handles=runs,
        loc="lower left",
        ncol=min(len(runs), 6),
        fontsize=8,
        title="run",
        frameon=False,
        bbox_to_anchor=(0.01, 0.0),
    )
    fig.legend(
        handles=keys,
        loc="lower right",
        ncol=len(keys),
        fontsize=8,
        title="axis (line) / procedure (marker)",
        frameon=False,
        bbox_to_anchor=(0.99, 0.0),
    )
    fig.tight_layout(rect=(0, 0.14, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


def _rel(path: Path) -> str:
    """Repo- or cwd-relative path for the results (never this machine's absolute path)."""
    path = Path(path).resolve()
    for base in (Path(__file__).resolve().parents[2], Path.cwd()):
        try:
            return str(path.relative_to(base))
        except ValueError:
            continue
    return path.name


if __name__ == "__main__":
    raise SystemExit(main())
