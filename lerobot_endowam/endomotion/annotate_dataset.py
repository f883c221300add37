"""`endowam-annotate`: a recorded LeRobotDataset of endoscope video -> an EndoMotion LeRobotDataset v3.

Episode by episode: read the camera's frames and the task (source.py), detect with the chosen
detector (detectors/), then the stages every EndoMotion build shares: Kalman tracks and the
region choice (annotate.annotate_detections), labels and the roll augmentation (episodes.augment),
parts and the merge with LeRobot's writer (export.py), the card (card.py). The features, card and
fingerprint are those of `endowam-build-dataset`'s datasets, so `lerobot-train --policy.type=endowam`
trains on either.

Folders and resumption as in build.py: `<root>.partial/plan.json` (what is being annotated: the
source's content fingerprint, camera, fps, detector and its thresholds, label rule), one finished
part per source episode under `parts/`, the merge renamed to `<root>` when complete. A rerun after
an interruption continues; a rerun with other settings is refused with what differs; a finished
one reports and does nothing. Everything is checked (camera key, fps, tasks, procedures, the
detector's weights) before the first episode.

The source's phases (`observation.phase`) are kept where it has them; otherwise the phase is read
from the annotation: entrance until the lumen is first tracked, traversal after, localization from
the first frame whose region is the target.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import card, export
from .annotate import AnnotatorConfig, annotator_config
from .build import check_output
from .detectors import RegionDetector
from .episodes import Annotations, annotate_view, augment
from .labels import LabelRule
from .rollouts import Recording
from .rotate import roll_angles
from .source import Source, SourceEpisode


@dataclass
class AnnotateConfig:
    root: Path
    repo_id: str
    source: Source
    detector: RegionDetector
    rolls: int = 8
    bins: int = LabelRule.n_bins
    rule_options: dict = field(default_factory=dict)
    # No simulated detector noise: the detector's own errors are the noise.
    annotator: AnnotatorConfig = field(default_factory=lambda: annotator_config("off"))
    push_to_hub: bool = False

    @property
    def work(self) -> Path:
        return self.root.with_name(self.root.name + ".partial")

    @property
    def image_size(self) -> int:
        return self.source.image_size

    @property
    def fps(self) -> int:
        return self.source.fps

    def label_rule(self, task: str) -> LabelRule:
        return LabelRule.for_task(task, self.bins, **self.rule_options)

    def procedures(self) -> list[str]:
        return sorted({e.procedure for e in self.source.episodes})

    def plan(self) -> dict:
        return json.loads(
            json.dumps(
                {
                    "repo_id": self.repo_id,
                    "source": self.source.record(),
                    "detector": self.detector.plan(),
                    "rolls": self.rolls,
                    "image_size": self.image_size,
                    "bins": self.bins,
                    "fps": self.fps,
                    "annotator": {k: v for k, v in asdict(self.annotator).items() if k != "noise"},
                    "labels": {t: self.label_rule(t).record() for t in self.procedures()},
                }
            )
        )


def check(config: AnnotateConfig) -> tuple[str, dict]:
    """Everything before any work (the source was checked when opened): ('new' | 'resume' | 'complete', plan)."""
    roll_angles(config.rolls)
    LabelRule(n_bins=config.bins, **config.rule_options)
    if "/" not in config.repo_id or config.repo_id.startswith("/") or config.repo_id.endswith("/"):
        raise ValueError(f"--repo-id must look like owner/name, got {config.repo_id!r}")
    if config.detector.needs_renders:
        raise ValueError(
            f"the {config.detector.name} detector reads simulator renders, which a recorded dataset has "
            "not; annotate with lumen-pixel, grounding-dino or perception-net"
        )
    if Path(config.root).resolve() == config.source.root.resolve():
        raise ValueError("--root must differ from the source dataset (the annotation is a new dataset)")
    if config.push_to_hub:
        from huggingface_hub import constants

        if constants.HF_HUB_OFFLINE:
            raise ValueError("--push-to-hub needs the network, but HF_HUB_OFFLINE is set")
    plan = config.plan()
    return check_output(Path(config.root), config.work, plan), plan


def phases_from_kinds(kinds: list[str]) -> np.ndarray:
    """The phase read from the annotation (0 entrance, 1 traversal, 2 localization; see the module doc)."""
    out = np.zeros(len(kinds), dtype=np.int64)
    seen_lumen = False
    on_target = False
    for i, k in enumerate(kinds):
        seen_lumen = seen_lumen or k in ("lumen", "branch", "search", "target")
        on_target = on_target or k == "target"
        out[i] = 2 if on_target else (1 if seen_lumen else 0)
    return out


def annotate_episode(config: AnnotateConfig, view) -> tuple[Recording, Annotations]:
    """One source episode -> its recording (as the shared stages read it) and annotations."""
    ann = annotate_view(view, config.detector, config.annotator)
    phases = view.phases if view.phases is not None else phases_from_kinds(ann.kinds)
    rec = Recording(
        task=view.task,
        seed=view.seed,
        instruction=view.instruction,
        outcome="recorded",
        frames=view.frames,
        seg=None,
        depth=None,
        states=view.states,
        phases=phases,
        noisy=np.zeros(len(view.frames), dtype=bool),
    )
    return rec, ann


def _part_name(ep: SourceEpisode) -> str:
    return f"episode_{ep.index:06d}"


def annotate_part(config: AnnotateConfig, ep: SourceEpisode) -> dict:
    part_dir = config.work / "parts" / _part_name(ep)
    seconds = {"decoding": 0.0, "detection": 0.0}
    t0 = time.perf_counter()
    view = config.source.read(ep)
    seconds["decoding"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rec, ann = annotate_episode(config, view)
    seconds["detection"] = time.perf_counter() - t0
    info = {
        "slot": _part_name(ep),
        "source_episode": ep.index,
        "task": ep.procedure,
        "episodes": config.rolls,
        "recorded_frames": len(rec),
        "frames": len(rec) * config.rolls,
        "detected_frames": int(ann.detected.sum()),
        "tracked_frames": int(ann.tracked.sum()),
        "seconds": seconds,
    }
    export.write_part(
        part_dir,
        config.repo_id,
        config.image_size,
        rec.instruction,
        augment(rec, ann, config.rolls, config.label_rule(ep.procedure)),
        max_frames=len(rec),
        info=info,
        fps=config.fps,
    )
    return export.read_part(part_dir)


def run(config: AnnotateConfig, progress: bool = True) -> dict:
    """Annotate (or resume, or report) the dataset; returns the summary printed as the last JSON line."""
    from tqdm import tqdm

    t_start = time.perf_counter()
    state, plan = check(config)
    if state == "complete":
        return {
            **json.loads((config.root / export.BUILD_INFO).read_text())["summary"],
            "already_complete": True,
        }
    parts = config.work / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    (config.work / "plan.json").write_text(json.dumps(plan, indent=1, sort_keys=True))
    for stale in parts.glob("*.tmp"):
        shutil.rmtree(stale)
    episodes = config.source.episodes
    done = {e.index for e in episodes if (parts / _part_name(e) / export.PART_INFO).is_file()}
    todo = [e for e in episodes if e.index not in done]
    new = []
    with tqdm(
        total=len(todo), desc="endowam-annotate", unit="ep", file=sys.stderr, disable=not progress
    ) as bar:
        for ep in todo:
            new.append(annotate_part(config, ep))
            bar.update(1)
            bar.set_postfix(frames=sum(i["frames"] for i in new), refresh=False)
    infos = [export.read_part(parts / _part_name(e)) for e in episodes]
    merged = config.work / "merged"
    if merged.exists():
        shutil.rmtree(merged)
    export.merge([parts / i["slot"] for i in infos], config.repo_id, merged)
    summary = _summary(config, infos, new, len(done), time.perf_counter() - t_start)
    build_info = {"plan": plan, "summary": summary, "parts": infos}
    (merged / export.BUILD_INFO).write_text(json.dumps(build_info, indent=1, sort_keys=True))
    card.write_card(merged, config.repo_id)
    if config.root.exists():
        config.root.rmdir()  # check_output allowed only an empty folder
    os.replace(merged, config.root)
    shutil.rmtree(config.work)
    if config.push_to_hub:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        LeRobotDataset(config.repo_id, root=config.root).push_to_hub(**card.card_kwargs(config.root))
        summary["pushed_to_hub"] = True
    return summary


def _summary(
    config: AnnotateConfig, infos: list[dict], new: list[dict], resumed: int, seconds: float
) -> dict:
    recorded = sum(i["recorded_frames"] for i in infos)
    stages = {}
    for stage in ("decoding", "detection"):
        secs = sum(i["seconds"][stage] for i in new)
        n = sum(i["recorded_frames"] for i in new)
        stages[stage] = {
            "frames": n,
            "seconds": round(secs, 3),
            "frames_per_s": round(n / secs, 1) if secs else None,
        }
    for stage in ("augmentation", "encoding"):
        secs = sum(i["seconds"][stage] for i in new)
        n = sum(i["frames"] for i in new)
        stages[stage] = {
            "frames": n,
            "seconds": round(secs, 3),
            "frames_per_s": round(n / secs, 1) if secs else None,
        }
    return {
        "root": str(config.root),
        "repo_id": config.repo_id,
        "detector": config.detector.name,
        "source_episodes": len(infos),
        "episodes": sum(i["episodes"] for i in infos),
        "frames": sum(i["frames"] for i in infos),
        "recorded_frames": recorded,
        "detection_rate": round(sum(i["detected_frames"] for i in infos) / max(1, recorded), 4),
        "tracked_rate": round(sum(i["tracked_frames"] for i in infos) / max(1, recorded), 4),
        "resumed_parts": resumed,
        "stages": stages,
        "seconds": round(seconds, 3),
        "frames_per_s": round(sum(i["frames"] for i in new) / seconds, 1) if seconds else None,
    }
