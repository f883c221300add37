"""The detectors of the annotation: one small interface, four implementations.

Every detector turns an episode's frames into per-frame `FrameDetections` (target, lumen or
orifice, instructed branch, wall readings); everything after that (Kalman tracks, the region
choice, labels, crops, rolls, export) is the same code whichever detector ran
(`annotate.annotate_detections`, `episodes.augment`).

    simulator        the camera-side annotator of simulator builds: the rendered per-pixel classes
                     and depth map (needs the renders; `endowam-build-dataset`)
    lumen-pixel      the pixel lumen detector the servo steers by (policies/lumen_detector.py):
                     the dark lumen and a colour-outlier target, from RGB alone
    grounding-dino   transformers' zero-shot object detector prompted with the instruction's
                     target, plus the pixel lumen detector for the lumen (a real video has no depth)
    perception-net   this project's perception net (analysis/perception_probe.py) trained on
                     simulator frames: predicted classes and depth, read by the simulator's region
                     rules with the noise off

A detector reports what decides its boxes (`plan()`: its name, thresholds, weights' digest), which
a build records so that a rerun with another detector is refused.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..detect import FrameDetections

DETECTORS = ("simulator", "lumen-pixel", "grounding-dino", "perception-net")
PIXEL_DETECTORS = DETECTORS[1:]  # those that read only the RGB frames


@dataclass
class EpisodeView:
    """What a detector may read of one episode (arrays per frame)."""

    frames: np.ndarray  # (T, N, N, 3) uint8
    instruction: str  # the episode's task: the language instruction
    task: str  # the procedure (lerobot_env_endoscope.procedures.PROCEDURES)
    seed: int  # the source episode's seed (or index): seeds a simulated detector's noise
    states: np.ndarray | None = None  # (T, 3) agent_pos (insertion mm, roll rad, bending rad)
    seg: np.ndarray | None = None  # (T, N, N) SEG_* classes: simulator renders only
    depth: np.ndarray | None = None  # (T, N, N) mm: simulator renders only
    phases: np.ndarray | None = None  # (T,) index into the env's PHASES, where the recording has them


class RegionDetector(Protocol):
    """Per-frame detections of an episode's task-relevant regions."""

    name: str
    needs_renders: bool  # reads EpisodeView.seg / depth (only a simulator recording has them)

    def plan(self) -> dict:
        """What decides the boxes (JSON): recorded in the build's plan."""

    def detect(self, view: EpisodeView, branch: bool) -> list[FrameDetections]:
        """One FrameDetections per frame; `branch`: the instruction names a side branch to look for."""


def make_detector(name: str, **options) -> RegionDetector:
    """The detector named `name` (one of DETECTORS) with its options (see each class). Raises ValueError."""
    if name == "simulator":
        from .simulator import SimulatorDetector

        return SimulatorDetector(**options)
    if name == "lumen-pixel":
        from .pixel import LumenPixelDetector

        return LumenPixelDetector(**options)
    if name == "grounding-dino":
        from .grounding_dino import GroundingDinoDetector

        return GroundingDinoDetector(**options)
    if name == "perception-net":
        from .perception import PerceptionNetDetector

        return PerceptionNetDetector(**options)
    raise ValueError(f"unknown detector {name!r}; choose one of {list(DETECTORS)}")


__all__ = [
    "DETECTORS",
    "PIXEL_DETECTORS",
    "EpisodeView",
    "FrameDetections",
    "RegionDetector",
    "make_detector",
]
