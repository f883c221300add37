"""This project's perception net as a detector: RGB frame -> predicted classes and depth -> the
simulator's region rules (detect.Detector) with the noise off (the net's errors are the noise).

The net (`endowam-analyze perception_probe --save-net`) learns the
simulator's renders from simulator frames, so it measures the annotation on pixels alone here; on
real video it is as good as its training frames are like that video. It knows the env's
instructions only (`instruction_index`).
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Protocol

import numpy as np

from ..annotate import detect_renders
from ..detect import Detector, DetectorNoise, FrameDetections, RegionRule
from . import EpisodeView

BATCH = 64


class PerceptionNet(Protocol):
    """What the detector reads of a loaded perception net (the command that builds the detector loads
    it with `lerobot_endowam.analysis.perception_probe.load_net`, so the builder needs no analysis code):
    `net(frames, instruction, insertion) -> (class logits, log depth)`, its frame size, whether it
    reads the insertion, the instruction's index and the render class of each of its classes."""

    image_size: int
    reads_insertion: bool
    seg_of_class: np.ndarray

    def __call__(self, x, instruction, insertion): ...

    def instruction_index(self, description: str) -> int: ...


class PerceptionNetDetector:
    name = "perception-net"
    needs_renders = False

    def __init__(
        self, net: PerceptionNet | None = None, model: str | None = None, rule: RegionRule | None = None
    ):
        if net is None or not model:
            raise ValueError(
                "the perception-net detector needs the loaded net and its file: endowam-annotate "
                "--detector perception-net --detector-model FILE loads a net saved by "
                "`endowam-analyze perception_probe --save-net FILE`"
            )
        self.model, self.rule, self.net = model, rule or RegionRule(), net

    def plan(self) -> dict:
        from ..fingerprint import file_digest

        return {"name": self.name, "weights": file_digest(self.model), "rule": asdict(self.rule)}

    def renders(self, view: EpisodeView) -> tuple[np.ndarray, np.ndarray]:
        """Predicted (SEG_* classes, depth mm) of every frame."""
        import torch

        n = self.net.image_size
        if view.frames.shape[1:] != (n, n, 3):
            raise ValueError(
                f"the perception net {self.model} reads {n} px frames, the episode has {view.frames.shape[1:]}; "
                f"annotate with --image-size {n}"
            )
        instr = self.net.instruction_index(view.instruction)
        segs, depths = [], []
        for i in range(0, len(view.frames), BATCH):
            x = torch.from_numpy(np.ascontiguousarray(view.frames[i : i + BATCH])).permute(0, 3, 1, 2)
            ins = None
            if self.net.reads_insertion:
                if view.states is None:
                    raise ValueError(
                        f"the perception net {self.model} reads the insertion: the episode has no state"
                    )
                ins = torch.from_numpy(view.states[i : i + BATCH, 0].astype(np.float32))
            with torch.inference_mode():
                logits, logdepth = self.net(x, torch.full((len(x),), instr), ins)
            segs.append(self.net.seg_of_class[logits.argmax(1).numpy()])
            depths.append(np.exp(logdepth.numpy()).astype(np.float32))
        return np.concatenate(segs), np.concatenate(depths)

    def detect(self, view: EpisodeView, branch: bool) -> list[FrameDetections]:
        seg, depth = self.renders(view)
        detector = Detector(seg.shape[1], np.random.default_rng(0), DetectorNoise.off(), self.rule)
        return [detect_renders(detector, s, d, branch) for s, d in zip(seg, depth, strict=True)]
