"""The pixel lumen detector (policies/lumen_detector.py) as an annotation detector: RGB frames only.

The lumen is the dark region's centroid, its box a square of the dark region's equivalent radius;
the target is the colour-outlier blob's (ungrounded: a look-alike of another colour is found too).
Neither reads depth, so the wall readings stay unknown (detect.FrameDetections) and there is no
branch track.
"""

from __future__ import annotations

import numpy as np

from ..detect import Detection, FrameDetections
from . import EpisodeView

BATCH = 64  # frames per forward pass


def _config(**thresholds):
    from lerobot_endowam.policies.lumen_servo.configuration_lumen_servo import LumenServoConfig

    fields = set(LumenServoConfig.__dataclass_fields__)
    unknown = sorted(set(thresholds) - fields)
    if unknown:
        raise ValueError(
            f"lumen-pixel has no thresholds {unknown}; LumenServoConfig's fields are {sorted(fields)}"
        )
    return LumenServoConfig(**thresholds)


def view_box(xy: np.ndarray, radius: float, image_size: int) -> np.ndarray:
    """A square schema OBB of a circle (centre in view units: x right, y up; radius in view units)."""
    side = max(float(radius), 1.0 / image_size)  # one image side is 2 view units; at least one pixel
    return np.array([(1.0 + xy[0]) / 2.0, (1.0 - xy[1]) / 2.0, side, side, 0.0])


class LumenPixelDetector:
    """Lumen and target from the pixel lumen detector; `thresholds` are LumenServoConfig fields."""

    name = "lumen-pixel"
    needs_renders = False

    def __init__(self, detect_target: bool = True, **thresholds):
        self.cfg = _config(**thresholds)
        self.detect_target = detect_target
        self.thresholds = thresholds

    def plan(self) -> dict:
        names = sorted(self.cfg.__dataclass_fields__)
        lumen = ("roi_radius", "blur_frac", "dark_quantile", "lumen_extent", "lumen_min_contrast", "vignette")
        target = [k for k in names if k.startswith("target_") or k == "mucosa_ring"]
        return {
            "name": self.name,
            "lumen": {k: getattr(self.cfg, k) for k in lumen},
            "target": {k: getattr(self.cfg, k) for k in target} if self.detect_target else None,
        }

    def boxes(self, frames: np.ndarray) -> tuple[list[Detection | None], list[Detection | None]]:
        """(lumen, target) detections of (T, N, N, 3) uint8 frames."""
        import torch

        from lerobot_endowam.policies.lumen_detector import detect

        n = frames.shape[1]
        lumens: list[Detection | None] = []
        targets: list[Detection | None] = []
        for i in range(0, len(frames), BATCH):
            x = (
                torch.from_numpy(np.ascontiguousarray(frames[i : i + BATCH])).permute(0, 3, 1, 2).float()
                / 255.0
            )
            with torch.inference_mode():
                d = detect(x, self.cfg)
            for k in range(len(x)):
                lumens.append(
                    Detection(view_box(d.lumen_xy[k].numpy(), float(d.lumen_radius[k]), n), 0.0, 0)
                    if bool(d.lumen_visible[k])
                    else None
                )
                targets.append(
                    Detection(view_box(d.target_xy[k].numpy(), float(d.target_radius[k]), n), 0.0, 0)
                    if self.detect_target and bool(d.target_visible[k])
                    else None
                )
        return lumens, targets

    def detect(self, view: EpisodeView, branch: bool) -> list[FrameDetections]:
        lumens, targets = self.boxes(view.frames)
        return [FrameDetections(t, lu) for t, lu in zip(targets, lumens, strict=True)]
