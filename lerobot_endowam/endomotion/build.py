"""One EndoMotion build: plan -> expert rollouts -> annotation -> augmentation -> parts -> dataset.

`build(config)` is what `endowam-build-dataset` runs. Folders:

    <root>.partial/plan.json         what is being built (a rerun must ask for the same thing)
    <root>.partial/parts/<slot>/     finished parts (export.py); <slot>.tmp/ = unfinished
    <root>.partial/merged/           the merge, renamed to <root> when complete
    <root>/                          the LeRobotDataset v3 (+ README.md card, meta/endomotion_build.json)

`<root>` only ever appears complete. Rerunning an interrupted build continues from the finished
parts; rerunning a finished one reports it and does nothing.

DAgger (dagger.py): with `driver` (a `dagger.DriverSpec`, made by the command that runs the build),
a trained policy drives each slot's single rollout (mixed with the expert at `driver_beta`), every
outcome is kept, and with `base_dataset` the merge puts that dataset's episodes first, so `<root>`
is the aggregate to train on.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path

from lerobot_env_endoscope.optics import IMAGE_SIZE_RANGE
from lerobot_env_endoscope.procedures import PROCEDURES

from . import card, export, trajectory_plan
from .annotate import AnnotatorConfig, annotator_config, detector_noise_name
from .dagger import DriverSpec
from .episodes import annotate, augment
from .fingerprint import dataset_fingerprint
from .labels import LATER_FIELDS, LabelRule
from .rollouts import ActionNoise, record
from .rotate import roll_angles

STAGES = ("simulation", "annotation", "augmentation", "encoding")
DATASET_DETECTOR_NOISE = "off"  # the builder's default (--detector-noise)
DEMO_EPISODES_PER_TASK = 4  # the demo-size dataset: 3 procedures x 4 trajectories x 8 rolls


@dataclass(frozen=True)
class BuildConfig:
    root: Path
    repo_id: str
    episodes_per_task: int
    seed: int = 0
    tasks: tuple[str, ...] = PROCEDURES
    rolls: int = 8
    image_size: int = 128
    bins: int = LabelRule.n_bins
    # LabelRule fields beyond the bins (roll_gain, bend_gain, wall_stop), as cli.args.rule_options gives them
    rule_options: dict = field(default_factory=dict)
    shard: tuple[int, int] = (0, 1)
    num_workers: int = 1
    push_to_hub: bool = False
    noise: ActionNoise = field(default_factory=ActionNoise)
    # The dataset's labels come from the noise-free detector (a careful offline annotation): with the
    # realistic one, the noise draw decides a quarter to a half of them (annotate.DETECTOR_NOISE).
    annotator: AnnotatorConfig = field(default_factory=lambda: annotator_config(DATASET_DETECTOR_NOISE))
    # DAgger: what drives the rollouts (a saved policy or probe, loaded by the command that runs the
    # build); its weights and config options are part of the plan (they change the rollouts).
    driver: DriverSpec | None = None
    driver_beta: float = 0.5  # chance per step that the expert's command is executed instead
    base_dataset: Path | None = None  # DAgger: an EndoMotion dataset merged first (the aggregate)
    every_target: bool = False  # each slot once per target of its procedure, in the same lumen
    # The env version the recordings are made in: "v1" records at the canonical viewpoint, so the
    # roll augmentation is the only viewpoint diversity (lerobot_env_endoscope.config.VERSIONS).
    env_version: str = "v0"

    def label_rule(self, task: str) -> LabelRule:
        return LabelRule.for_task(task, self.bins, **self.rule_options)

    @property
    def work(self) -> Path:
        return self.root.with_name(self.root.name + ".partial")

    def plan(self) -> dict:
        """Everything that decides the data (not where it goes or how many processes make it), as JSON."""
        return json.loads(
            json.dumps(
                {
                    "repo_id": self.repo_id,
                    "tasks": list(self.tasks),
                    "episodes_per_task": self.episodes_per_task,
                    "seed": self.seed,
                    "rolls": self.rolls,
                    "image_size": self.image_size,
                    "bins": self.bins,
                    "shard": f"{self.shard[0]}/{self.shard[1]}",
                    "fps": export.FPS,
                    "noise": asdict(self.noise),
                    "annotator": asdict(self.annotator),
                    "labels": {t: self.label_rule(t).record() for t in self.tasks},
                    **self._dagger_plan,
                    **({"every_target": True} if self.every_target else {}),
                    **({"env_version": self.env_version} if self.env_version != "v0" else {}),
                }
            )
        )

    @functools.cached_property
    def _dagger_plan(self) -> dict:
        """What the on-policy part depends on: the driver's weights (not where they lie), beta, the base.
        Computed once per config: `plan()` is asked several times a build, and the base's
        fingerprint reads its whole frame table."""
        out = {}
        if self.driver is not None:
            out["driver"] = self.driver.plan(self.driver_beta)
        if self.base_dataset is not None:
            out["base"] = {
                "fingerprint": dataset_fingerprint(self.base_dataset),
                "plan": json.loads((Path(self.base_dataset) / export.BUILD_INFO).read_text())["plan"],
            }
        return out

    def slots(self) -> list[trajectory_plan.Slot]:
        return trajectory_plan.slots(
            list(self.tasks), self.episodes_per_task, self.seed, self.shard, self.every_target
        )


def check(config: BuildConfig) -> str:
    """Validate everything before any work; returns 'new', 'resume' or 'complete'. Raises ValueError."""
    config.slots()  # tasks, seeds, episodes, shard
    roll_angles(config.rolls)
    LabelRule(n_bins=config.bins, **config.rule_options)
    lo, hi = IMAGE_SIZE_RANGE
    if not isinstance(config.image_size, int) or not lo <= config.image_size <= hi:
        raise ValueError(f"--image-size must be an int in [{lo}, {hi}], got {config.image_size!r}")
    if config.num_workers < 1:
        raise ValueError(f"--num-workers must be >= 1, got {config.num_workers}")
    if config.env_version not in ("v0", "v1"):
        raise ValueError(f"--env-version must be v0 or v1 (the env's versions), got {config.env_version!r}")
    _check_dagger(config)
    if "/" not in config.repo_id or config.repo_id.startswith("/") or config.repo_id.endswith("/"):
        raise ValueError(f"--repo-id must look like owner/name, got {config.repo_id!r}")
    if config.push_to_hub:
        from huggingface_hub import constants

        if constants.HF_HUB_OFFLINE:
            raise ValueError("--push-to-hub needs the network, but HF_HUB_OFFLINE is set")
    return check_output(config.root, config.work, config.plan())


def check_output(root: Path, work: Path, plan: dict) -> str:
    """Where a build writes (`root`, its `work` folder) against its `plan`: 'new', 'resume' (an
    unfinished build of the same plan) or 'complete' (a finished one). Never overwrites: another
    plan, or a folder that is no build, raises ValueError saying what differs or what to do."""
    if root.exists():
        if export.is_dataset(root):
            info_path = root / export.BUILD_INFO
            done = json.loads(info_path.read_text())["plan"] if info_path.is_file() else None
            if done == plan:
                return "complete"
            if done is None:
                raise ValueError(
                    f"{root} already holds a dataset that is no EndoMotion build (no "
                    f"{export.BUILD_INFO}); choose another --root or delete it"
                )
            raise ValueError(
                f"{root} already holds a build with other settings ({plan_changes(done, plan)}); "
                "rerun with its settings, choose another --root or delete it"
            )
        if not root.is_dir() or any(root.iterdir()):
            raise ValueError(
                f"{root} exists and is not a LeRobot dataset; choose another --root or delete it"
            )
    plan_path = work / "plan.json"
    if plan_path.is_file():
        started = json.loads(plan_path.read_text())
        if started != plan:
            raise ValueError(
                f"{work} holds an unfinished build with other settings "
                f"({plan_changes(started, plan)}); rerun with its settings to resume it, "
                "or delete it"
            )
        return "resume"
    if work.exists():
        raise ValueError(f"{work} exists but is not an EndoMotion build folder; delete it")
    return "new"


def plan_changes(old: dict, new: dict) -> str:
    """Each setting in which two plans differ, as `key: old -> new` (nested settings dotted, e.g.
    `labels.ercp.roll_gain: 1.0 -> 0.33`; a setting one plan lacks reads `(none)`)."""

    def flat(d: dict, prefix: str = "") -> dict:
        out = {}
        for k, v in d.items():
            if isinstance(v, dict) and v:
                out.update(flat(v, f"{prefix}{k}."))
            else:
                out[f"{prefix}{k}"] = v
        return out

    def filled(
        plan: dict,
    ) -> dict:  # a rule records its later fields only where they differ (LabelRule.record)
        labels = {t: {**LATER_FIELDS, **r} for t, r in plan.get("labels", {}).items()}
        return {**plan, "labels": labels} if "labels" in plan else plan

    a, b = flat(filled(old)), flat(filled(new))
    missing = "(none)"
    changes = [
        f"{k}: {json.dumps(a[k]) if k in a else missing} -> {json.dumps(b[k]) if k in b else missing}"
        for k in sorted(set(a) | set(b))
        if a.get(k, missing) != b.get(k, missing)
    ]
    return "; ".join(changes)


def _check_dagger(config: BuildConfig) -> None:
    if config.base_dataset is not None and config.driver is None:
        raise ValueError("--base-dataset aggregates on-policy data: it needs --driver-policy")
    if config.driver is None:
        return
    if not isinstance(config.driver_beta, int | float) or not 0.0 <= config.driver_beta <= 1.0:
        raise ValueError(
            f"--driver-beta must be in [0, 1] (the chance of the expert's command), got {config.driver_beta!r}"
        )
    base = config.base_dataset
    if base is None:
        return
    info = Path(base) / export.BUILD_INFO
    if not export.is_dataset(Path(base)) or not info.is_file():
        raise ValueError(f"--base-dataset {base} is not an EndoMotion dataset (no {export.BUILD_INFO})")
    if Path(base).resolve() == Path(config.root).resolve():
        raise ValueError("--base-dataset must differ from --root (the aggregate is a new dataset)")
    base_plan = json.loads(info.read_text())["plan"]
    for key, mine in (("bins", config.bins), ("image_size", config.image_size), ("fps", export.FPS)):
        if base_plan.get(key) != mine:
            raise ValueError(
                f"--base-dataset {base} was built with {key}={base_plan.get(key)}, this build "
                f"uses {key}={mine}; aggregate only datasets with the same {key}"
            )
    for task, rule in base_plan.get("labels", {}).items():
        # compared as the plan stores them (JSON: tuples read back as lists)
        theirs, mine = (
            {**LATER_FIELDS, **r} for r in (rule, json.loads(json.dumps(config.label_rule(task).record())))
        )
        differ = {
            k: (theirs.get(k), mine.get(k))
            for k in sorted(set(theirs) | set(mine))
            if theirs.get(k) != mine.get(k)
        }
        if differ:
            said = ", ".join(f"{k} {a} (base) vs {b} (this build)" for k, (a, b) in differ.items())
            raise ValueError(
                f"--base-dataset {base} labelled {task} with another rule ({said}); build with the "
                "base's label options (--gains, --no-wall-stop)"
            )
    theirs, mine = base_plan.get("annotator", {}).get("noise"), asdict(config.annotator.noise)
    if theirs != mine:
        raise ValueError(
            f"--base-dataset {base} was labelled with another detector noise "
            f"({detector_noise_name(theirs)}) than this build ({detector_noise_name(mine)}); "
            "pass the base's --detector-noise"
        )
    # A base built before the field existed read the depth map.
    theirs = base_plan.get("annotator", {}).get("target_distance", "depth")
    if theirs != config.annotator.target_distance:
        raise ValueError(
            f"--base-dataset {base} read the target's distance as {theirs!r}, this build as "
            f"{config.annotator.target_distance!r}; pass the base's --target-distance"
        )


def quiet_logs() -> None:
    """The builder encodes and never decodes video: LeRobot's torchcodec probe (a long traceback
    where no system FFmpeg exists) and the AV1 encoder's banner per episode are noise here."""
    import av

    os.environ.setdefault("SVT_LOG", "1")
    av.logging.set_level(av.logging.ERROR)  # and libav's mp4 muxer notes
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)


def _worker_init() -> None:
    """A build worker: quiet logs, and Ctrl-C left to the parent (which stops the workers and says how
    to resume), so that no worker prints a KeyboardInterrupt traceback of its own."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    quiet_logs()


# ---------------------------------------------------------------------- one slot (runs in a worker)
_ENVS: dict = {}
_DRIVERS: dict = {}


def _driver(spec: DriverSpec, task: str):
    """The driver of `task`, made once per worker process (per procedure for a per-task driver)."""
    key = (spec.weights, spec.options, task if spec.per_task else None)
    if key not in _DRIVERS:
        import torch

        torch.set_num_threads(1)  # a build worker process: one core each
        _DRIVERS[key] = spec.make(task)
    return _DRIVERS[key]


def _env(task: str, image_size: int, env_version: str = "v0"):
    from lerobot_env_endoscope.env import EndoscopeEnv

    key = (task, image_size, env_version)
    if key not in _ENVS:
        # Roll 0: the 8 viewpoints come from augmentation, never from the env's protocol offsets.
        viewpoint = "canonical" if env_version == "v1" else "random"
        _ENVS[key] = EndoscopeEnv(task, image_size=image_size, roll_offset_deg=0.0, viewpoint=viewpoint)
    return _ENVS[key]


def build_slot(config: BuildConfig, slot: trajectory_plan.Slot) -> dict:
    """Record (retrying seeds), annotate, augment and write one slot's part. Returns its part info."""
    import datasets

    datasets.disable_progress_bars()
    part_dir = config.work / "parts" / slot.name
    env = _env(slot.task, config.image_size, config.env_version)
    attempts, seconds, sim_frames = [], dict.fromkeys(STAGES, 0.0), 0
    rec = None
    # On-policy slots record once and keep any outcome: the failure is what DAgger learns from.
    driver = None if config.driver is None else _driver(config.driver, slot.task)
    for seed in slot.seeds[:1] if driver else slot.seeds:
        if driver:
            rec = record(
                env,
                seed,
                ActionNoise(burst_rate=0.0),
                driver=driver,
                beta=config.driver_beta,
                target=slot.target,
            )
        else:
            rec = record(env, seed, config.noise, target=slot.target)
        attempts.append({"seed": seed, "outcome": rec.outcome, "frames": len(rec)})
        seconds["simulation"] += rec.seconds["simulation"]
        seconds["annotation"] += rec.seconds["annotation"]
        sim_frames += len(rec)
        if rec.outcome == "success":
            break
    info = {"slot": slot.name, "task": slot.task, "attempts": attempts, "sim_frames": sim_frames}
    if rec is None or (rec.outcome != "success" and driver is None):
        export.write_empty_part(part_dir, {**info, "episodes": 0, "frames": 0, "seconds": seconds})
        return export.read_part(part_dir)
    t0 = time.perf_counter()
    ann = annotate(rec, config.annotator)
    seconds["annotation"] += time.perf_counter() - t0
    info.update(
        seed=rec.seed,
        episodes=config.rolls,
        recorded_frames=len(rec),
        frames=len(rec) * config.rolls,
        detected_frames=int(ann.detected.sum()),
        tracked_frames=int(ann.tracked.sum()),
        noisy_frames=int(rec.noisy.sum()),
        seconds=seconds,
    )
    export.write_part(
        part_dir,
        config.repo_id,
        config.image_size,
        rec.instruction,
        augment(rec, ann, config.rolls, config.label_rule(slot.task)),
        max_frames=len(rec),
        info=info,
    )
    return export.read_part(part_dir)


# ---------------------------------------------------------------------- the whole build
def build(config: BuildConfig, progress: bool = True) -> dict:
    """Build (or resume, or report) the dataset; returns the summary printed as the last JSON line."""
    t_start = time.perf_counter()
    state = check(config)
    if state == "complete":
        return {
            **json.loads((config.root / export.BUILD_INFO).read_text())["summary"],
            "already_complete": True,
        }
    parts_dir = config.work / "parts"
    parts_dir.mkdir(parents=True, exist_ok=True)
    (config.work / "plan.json").write_text(json.dumps(config.plan(), indent=1, sort_keys=True))
    for stale in parts_dir.glob("*.tmp"):
        shutil.rmtree(stale)  # an interrupted part: rebuilt from scratch

    slots = config.slots()
    done = {s.name for s in slots if (parts_dir / s.name / export.PART_INFO).is_file()}
    todo = [s for s in slots if s.name not in done]
    new_infos = _run(config, todo, progress)

    t0 = time.perf_counter()
    infos = [export.read_part(parts_dir / s.name) for s in slots]
    merged = config.work / "merged"
    if merged.exists():
        shutil.rmtree(merged)
    base = [Path(config.base_dataset)] if config.base_dataset is not None else []
    export.merge(base + [parts_dir / i["slot"] for i in infos if i["episodes"] > 0], config.repo_id, merged)
    summary = _summary(config, infos, new_infos, resumed=len(done))
    summary["stages"]["finalize"] = {"what": "merge parts, card, rename"}
    build_info = {"plan": config.plan(), "summary": summary, "parts": infos}
    (merged / export.BUILD_INFO).write_text(json.dumps(build_info, indent=1, sort_keys=True))
    card.write_card(merged, config.repo_id)
    if config.root.exists():
        config.root.rmdir()  # check() allowed only an empty folder
    os.replace(merged, config.root)
    shutil.rmtree(config.work)
    # The timings are known only now; the record inside the dataset gets them too.
    summary["stages"]["finalize"]["seconds"] = round(time.perf_counter() - t0, 3)
    summary["seconds"] = round(time.perf_counter() - t_start, 3)
    summary["frames_per_s"] = round(summary["frames_built"] / summary["seconds"], 1)
    (config.root / export.BUILD_INFO).write_text(json.dumps(build_info, indent=1, sort_keys=True))
    if config.push_to_hub:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        LeRobotDataset(config.repo_id, root=config.root).push_to_hub(**card.card_kwargs(config.root))
        summary["pushed_to_hub"] = True
    return summary


def _run(config: BuildConfig, todo: list[trajectory_plan.Slot], progress: bool) -> list[dict]:
    from tqdm import tqdm

    bar = tqdm(total=len(todo), desc="endomotion", unit="traj", file=sys.stderr, disable=not progress)
    infos = []

    def done(info: dict) -> None:
        infos.append(info)
        bar.update(1)
        bar.set_postfix(frames=sum(i.get("frames", 0) for i in infos), refresh=False)

    try:
        if config.num_workers == 1 or len(todo) <= 1:
            for slot in todo:
                done(build_slot(config, slot))
        else:
            # spawn: every worker opens its own GL context (none may be inherited from the parent).
            ctx = get_context("spawn")
            with ProcessPoolExecutor(config.num_workers, mp_context=ctx, initializer=_worker_init) as pool:
                try:
                    for fut in as_completed([pool.submit(build_slot, config, s) for s in todo]):
                        done(fut.result())
                except KeyboardInterrupt:
                    # Unfinished parts (<slot>.tmp) are rebuilt on resume: the workers stop now.
                    pool.shutdown(wait=False, cancel_futures=True)
                    for proc in list((getattr(pool, "_processes", None) or {}).values()):
                        proc.terminate()
                        proc.join()
                    raise
    finally:
        bar.close()
    return infos


def _summary(config: BuildConfig, infos: list[dict], new_infos: list[dict], resumed: int) -> dict:
    kept = [i for i in infos if i["episodes"] > 0]
    frames_built = sum(i["frames"] for i in new_infos)
    stages = {}
    for stage in STAGES:
        secs = sum(i["seconds"][stage] for i in new_infos)
        n = sum(i["sim_frames"] for i in new_infos) if stage in ("simulation", "annotation") else frames_built
        stages[stage] = {
            "frames": n,
            "seconds": round(secs, 3),
            "frames_per_s": round(n / secs, 1) if secs else None,
        }
    attempts = [len(i["attempts"]) for i in kept]
    recorded = sum(i["recorded_frames"] for i in kept)
    return {
        "root": str(config.root),
        "repo_id": config.repo_id,
        "shard": f"{config.shard[0]}/{config.shard[1]}",
        "trajectories": len(kept),
        "episodes": sum(i["episodes"] for i in kept),
        "frames": sum(i["frames"] for i in kept),
        "recorded_frames": recorded,
        "detection_rate": round(sum(i["detected_frames"] for i in kept) / max(1, recorded), 4),
        "frames_built": frames_built,
        "resumed_parts": resumed,
        "stages": stages,
        "failed_slots": [i["slot"] for i in infos if i["episodes"] == 0],
        "attempts_per_trajectory": round(sum(attempts) / len(attempts), 3) if attempts else None,
    }
