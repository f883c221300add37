"""From one recording to its EndoMotion episodes: annotation, then one episode per roll angle.

annotate_view(): any detector (detectors/), then the shared stages after detection: Kalman tracks and
the region choice (annotate.annotate_detections). annotate(): the same with the simulator's
detector over the recorded segmentation/depth, what endowam-build-dataset runs.
augment(): for roll angle theta = k * 360 / rolls, frames and boxes rotated together
(rotate.py) and the action labels re-derived from the rotated boxes (labels.py). State,
validity, phase and instruction do not change with the roll: agent_pos reads the encoders
relative to the episode start, like the env's; a rolled camera sees the same things.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from lerobot_env_endoscope.procedures import PROCEDURES

from . import schema
from .annotate import AnnotatorConfig, FrameAnnotation, annotate_detections, procedure_args
from .detectors import EpisodeView, RegionDetector
from .labels import LabelRule, Labels, label_frames
from .rollouts import Recording
from .rotate import roll_angles, rotate_frames, rotate_obbs


@dataclass
class Annotations:
    kinds: list[str]
    obbs: np.ndarray  # (T, 5)
    detected: np.ndarray  # (T,) bool
    tracked: np.ndarray  # (T,) bool
    depth_mm: np.ndarray  # (T,)
    near_mm: np.ndarray  # (T,)

    @classmethod
    def stack(cls, frames: list[FrameAnnotation]) -> Annotations:
        return cls(
            [f.kind for f in frames],
            np.stack([f.obb for f in frames]),
            np.array([f.detected for f in frames]),
            np.array([f.tracked for f in frames]),
            np.array([f.depth_mm for f in frames], dtype=np.float64),
            np.array([f.near_mm for f in frames], dtype=np.float64),
        )


def view_of(rec: Recording) -> EpisodeView:
    """What a detector may read of a recording (its renders are None for a recorded video)."""
    return EpisodeView(rec.frames, rec.instruction, rec.task, rec.seed, rec.states, rec.seg, rec.depth)


def annotate_view(
    view: EpisodeView, detector: RegionDetector, config: AnnotatorConfig = AnnotatorConfig()
) -> Annotations:
    """Detect with `detector`, then track and choose the regions (the same stages for every detector)."""
    args = procedure_args(view.task)
    frames = detector.detect(view, args["branch"])
    if len(frames) != len(view.frames):
        raise RuntimeError(
            f"the {detector.name} detector gave {len(frames)} detections for {len(view.frames)} frames"
        )
    return Annotations.stack(annotate_detections(frames, config, **args))


def annotate(
    rec: Recording, config: AnnotatorConfig = AnnotatorConfig(), stream: int = 0xA770
) -> Annotations:
    """Annotate a recording with the simulator's detector; its noise is seeded by the recording's seed
    (and `stream`: another stream is another noise draw of the same recording)."""
    from .detectors.simulator import SimulatorDetector

    return annotate_view(view_of(rec), SimulatorDetector(config.noise, config.rule, stream), config)


def roll_labels(rec: Recording, ann: Annotations, angle: float, rule: LabelRule) -> tuple[np.ndarray, Labels]:
    """The boxes rotated by `angle` (zero where nothing is tracked) and the labels derived from them."""
    obbs = rotate_obbs(ann.obbs, angle)
    obbs[~ann.tracked] = 0.0  # no track: no box (and no labels, see labels.py)
    return obbs, label_frames(ann.kinds, obbs, ann.depth_mm, ann.near_mm, ann.tracked, rec.states[:, 2], rule)


def augment(rec: Recording, ann: Annotations, rolls: int, rule: LabelRule) -> Iterator[dict]:
    """The rolls episodes of a recording, each a dict of per-frame arrays keyed by feature name."""
    n = len(rec)
    constant = {
        schema.STATE: rec.states.astype(np.float32),
        schema.TARGET_VALID: ann.detected.astype(np.float32)[:, None],
        schema.PHASE: rec.phases.astype(np.float32)[:, None],
        schema.PROCEDURE: np.full((n, 1), PROCEDURES.index(rec.task), dtype=np.int64),
        schema.SOURCE_SEED: np.full((n, 1), rec.seed, dtype=np.int64),
    }
    for k, angle in enumerate(roll_angles(rolls)):
        obbs, labels = roll_labels(rec, ann, angle, rule)
        yield {
            schema.IMAGE: rotate_frames(rec.frames, angle),
            schema.ACTION: labels.action,
            schema.ACTION_BINS: labels.bins.astype(np.float32),
            schema.ACTION_VALID: labels.valid,
            schema.TARGET_OBB: obbs.astype(np.float32),
            schema.ROLL_INDEX: np.full((n, 1), k, dtype=np.int64),
            schema.ROLL_DEG: np.full((n, 1), angle, dtype=np.float32),
            **constant,
        }
