"""The simulator's camera-side detector over an episode: rendered classes and depth (detect.py)."""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from ..annotate import detect_renders
from ..detect import Detector, DetectorNoise, FrameDetections, RegionRule
from . import EpisodeView

NOISE_STREAM = 0xA770  # the default noise stream of a recording's annotation (episodes.annotate)


class SimulatorDetector:
    """detect.Detector on each frame's segmentation and depth; its noise is drawn from a generator
    seeded by the episode's seed and `stream` (another stream: another noise draw of the same episode)."""

    name = "simulator"
    needs_renders = True

    def __init__(
        self,
        noise: DetectorNoise | None = None,
        rule: RegionRule | None = None,
        stream: int = NOISE_STREAM,
    ):
        self.noise, self.rule, self.stream = noise or DetectorNoise(), rule or RegionRule(), stream

    def plan(self) -> dict:
        return {"name": self.name, "noise": asdict(self.noise), "rule": asdict(self.rule)}

    def detect(self, view: EpisodeView, branch: bool) -> list[FrameDetections]:
        if view.seg is None or view.depth is None:
            raise ValueError(
                "the simulator detector reads the rendered segmentation and depth, which only a "
                "simulator recording has; annotate recorded video with a pixel detector "
                "(lumen-pixel, grounding-dino, perception-net)"
            )
        rng = np.random.default_rng([view.seed, self.stream])
        detector = Detector(view.seg[0].shape[0], rng, self.noise, self.rule)
        return [detect_renders(detector, s, d, branch) for s, d in zip(view.seg, view.depth, strict=True)]
