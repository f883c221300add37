"""Per-frame detector of the task-relevant regions, from camera-side renderings only.

It stands in for the paper's Grounding DINO. Its input is what an annotator of the endoscope
video could have: the rendered per-pixel classes (`Scene.render_annotations`: the instructed
target is told apart from look-alikes, as a grounded detector prompted with the instruction
does) and the depth map (a depth estimate of the view). Nothing privileged: no centreline, no
pose, no target position.

- target: the pixels of the instructed target inside the field of view -> box of their moments,
  with the median depth of those pixels (how far the target is).
- lumen / orifice: where the view sees far. Within a tube, the pixels whose depth exceeds a
  look-ahead L = 2 x (local radius) look through the cross-section L ahead, so their centroid is
  that cross-section's centre: aiming there is pure pursuit of the centreline. The local radius
  is read from the depth at the rim of the field of view: the depth map is along the optical
  axis (z, as MuJoCo renders it), so a rim pixel at view radius r sees the wall at lateral
  distance z * r * tan(half FOV) (the median over the rim annulus). When
  nothing is that deep (a turn, a wall ahead), or in the antechamber (all far), the deepest part
  of the view is used: depth >= the geometric mean of its top (the `top_percentile` depth) and median.

`DetectorNoise` then makes the boxes realistic: centre, size and angle jitter, independent and
burst misses (glare, blur), small targets missed more often, and rare outlier boxes (the tracker
must gate them out). Noise draws come from the generator given, so a seed fixes them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lerobot_env_endoscope.optics import HALF_FOV_DEG
from lerobot_env_endoscope.scene import SEG_BRANCH, SEG_DISTRACTOR, SEG_OCCLUDER, SEG_TARGET

from . import obb as obb_ops


@dataclass(frozen=True)
class RegionRule:
    """How the regions are read from segmentation and depth (no noise)."""

    fov_radius: float = 0.95  # ignore the soft rim of the optics
    min_target_px: int = 4  # fewer target pixels: not a detection
    min_branch_px: int = 20  # fewer pixels of the instructed branch's wall: not a detection
    min_contrast: float = 1.5  # top depth / median depth below this: no lumen in view
    lookahead_radii: float = 2.0  # L in local radii
    lookahead_mm: tuple[float, float] = (4.0, 40.0)  # clip of L
    min_lumen_px: int = 8  # fewer pixels beyond L: fall back to the deepest part
    rim: float = 0.85  # rim annulus (view radius) used to estimate the local radius
    near_quantile: float = 2.0  # percentile of the view's depth read as the nearest wall
    top_percentile: float = (
        99.8  # ... and as the deepest: a hairline crack at a wall seam is a few far pixels
    )


@dataclass(frozen=True)
class DetectorNoise:
    """Realistic detector errors. `DetectorNoise.off()` gives the noise-free detector."""

    centre_sigma: float = 0.05  # centre jitter, fraction of the box's mean side
    centre_floor: float = 0.004  # plus this much (image fraction), about half a pixel at 128
    log_size_sigma: float = 0.08  # multiplicative side error
    angle_sigma_deg: float = 6.0
    miss_rate: float = 0.05  # independent misses
    small_px: float = 10.0  # targets of about this many pixels are missed half the time more
    burst_start: float = 0.015  # chance per frame that a burst of misses starts (glare, blur)
    burst_stop: float = 0.35  # chance per frame that it ends (mean length ~3 frames)
    outlier_rate: float = 0.02  # a box on a look-alike (or anywhere) instead of the region

    @staticmethod
    def off() -> DetectorNoise:
        return DetectorNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0)


@dataclass
class Detection:
    obb: np.ndarray  # (5,) schema OBB
    depth_mm: float  # how far the region is: target, median depth of its pixels; lumen, the deepest depth
    pixels: int


@dataclass
class FrameDetections:
    """One frame's detections (None: missed) and wall readings: what every detector gives the tracks.

    A detector without a depth estimate leaves `near_mm` and `radius_mm` infinite: the rule's wall
    stop then never caps a command, and the annotator's room (yield, search) is never read.
    """

    target: Detection | None
    lumen: Detection | None
    near_mm: float = math.inf
    radius_mm: float = math.inf
    branch: Detection | None = None


class Detector:
    """Target, lumen and branch detectors of one episode (holds the burst-miss state and the generator)."""

    def __init__(
        self,
        image_size: int,
        rng: np.random.Generator,
        noise: DetectorNoise = DetectorNoise(),
        rule: RegionRule = RegionRule(),
    ):
        self.size, self.rng, self.noise, self.rule = image_size, rng, noise, rule
        n = image_size
        c = (n - 1) / 2.0
        self._rows, self._cols = np.mgrid[0:n, 0:n]
        xx = (self._cols - c) / (n / 2.0)
        yy = -(self._rows - c) / (n / 2.0)
        r = np.hypot(xx, yy)
        self._fov = r <= rule.fov_radius
        self._rim = self._fov & (r > rule.rim)
        # MuJoCo's depth is along the optical axis (z), not along the ray: a pixel at view radius r
        # (r = 1 at the half FOV) sees a point at lateral distance z * r * tan(half FOV).
        self._lateral = r * math.tan(math.radians(HALF_FOV_DEG))
        self._in_burst = False

    def next_frame(self) -> None:
        """Advance the burst-miss state by one frame (call once per frame, before detecting)."""
        n = self.noise
        self._in_burst = (
            (self.rng.random() >= n.burst_stop) if self._in_burst else (self.rng.random() < n.burst_start)
        )

    # ------------------------------------------------------------------ regions (noise-free)
    def _class_region(self, seg: np.ndarray, depth: np.ndarray, cls: int, min_px: int) -> Detection | None:
        """Box of the FOV pixels of one segmentation class, with their median depth."""
        mask = self._fov & (seg == cls)
        n = int(mask.sum())
        if n < min_px:
            return None
        box = obb_ops.from_pixels(self._rows[mask], self._cols[mask], self.size)
        return Detection(box, float(np.median(depth[mask])), n)

    def target_region(self, seg: np.ndarray, depth: np.ndarray) -> Detection | None:
        return self._class_region(seg, depth, SEG_TARGET, self.rule.min_target_px)

    def branch_region(self, seg: np.ndarray, depth: np.ndarray) -> Detection | None:
        """The instructed branch (the calyx named by the instruction) seen through its mouth."""
        return self._class_region(seg, depth, SEG_BRANCH, self.rule.min_branch_px)

    def lumen_region(self, seg: np.ndarray, depth: np.ndarray) -> Detection | None:
        rule = self.rule
        ok = self._fov & (seg != SEG_OCCLUDER)
        d = depth[ok]
        if d.size == 0:
            return None
        top, med = float(np.percentile(d, rule.top_percentile)), float(np.median(d))
        if top < rule.min_contrast * med:
            return None
        radius = self.local_radius(seg, depth, med)
        look = float(np.clip(rule.lookahead_radii * radius, *rule.lookahead_mm))
        mask = ok & (depth >= look)
        if int(mask.sum()) < rule.min_lumen_px:
            mask = ok & (depth >= math.sqrt(top * med))
        return Detection(
            obb_ops.from_pixels(self._rows[mask], self._cols[mask], self.size), top, int(mask.sum())
        )

    def local_radius(self, seg: np.ndarray, depth: np.ndarray, fallback: float | None = None) -> float:
        """The tube's local radius (mm) from the rim annulus: median of z * r * tan(half FOV)."""
        rim = self._rim & (seg != SEG_OCCLUDER)
        if rim.sum() >= 20:
            return float(np.median(depth[rim] * self._lateral[rim]))
        ok = self._fov & (seg != SEG_OCCLUDER)
        return float(np.median(depth[ok])) if fallback is None and ok.any() else float(fallback or 0.0)

    def nearest_wall(self, seg: np.ndarray, depth: np.ndarray) -> float:
        """How close the wall is (mm): a low percentile of the view's depth, lens debris excluded."""
        ok = self._fov & (seg != SEG_OCCLUDER)
        return float(np.percentile(depth[ok], self.rule.near_quantile)) if ok.any() else 0.0

    # ------------------------------------------------------------------ noisy detections
    def detect_target(self, seg: np.ndarray, depth: np.ndarray) -> Detection | None:
        region = self.target_region(seg, depth)
        if (
            region is not None
            and self.rng.random() < self.noise.small_px / (self.noise.small_px + region.pixels) * 0.5
        ):
            region = None  # small, far targets are the hard ones for a detector
        return self._noisy(region, seg, depth, lookalike=SEG_DISTRACTOR)

    def detect_lumen(self, seg: np.ndarray, depth: np.ndarray) -> Detection | None:
        return self._noisy(self.lumen_region(seg, depth), seg, depth, lookalike=None)

    def detect_branch(self, seg: np.ndarray, depth: np.ndarray) -> Detection | None:
        return self._noisy(self.branch_region(seg, depth), seg, depth, lookalike=None)

    def _noisy(self, region: Detection | None, seg, depth, lookalike: int | None) -> Detection | None:
        n, rng = self.noise, self.rng
        if self._in_burst or rng.random() < n.miss_rate:
            return None
        if rng.random() < n.outlier_rate:
            return self._outlier(seg, depth, lookalike)
        if region is None:
            return None
        box = region.obb.copy()
        side = math.sqrt(box[2] * box[3])
        box[:2] += rng.normal(0.0, n.centre_sigma * side + n.centre_floor, 2)
        box[2:4] *= np.exp(rng.normal(0.0, n.log_size_sigma, 2))
        box[4] = float(obb_ops.wrap_angle(box[4] + math.radians(rng.normal(0.0, n.angle_sigma_deg))))
        return Detection(box, region.depth_mm, region.pixels)

    def _outlier(self, seg, depth, lookalike: int | None) -> Detection | None:
        """A confident wrong box: on the look-alike when one is in view, else a random patch."""
        rng = self.rng
        if lookalike is not None:
            mask = self._fov & (seg == lookalike)
            if mask.sum() >= self.rule.min_target_px:
                return Detection(
                    obb_ops.from_pixels(self._rows[mask], self._cols[mask], self.size),
                    float(np.median(depth[mask])),
                    int(mask.sum()),
                )
        r, phi = 0.8 * math.sqrt(rng.random()), rng.uniform(0, 2 * math.pi)
        side = rng.uniform(0.05, 0.25)
        box = np.array(
            [
                0.5 + 0.5 * r * math.cos(phi),
                0.5 - 0.5 * r * math.sin(phi),
                side,
                side * rng.uniform(0.5, 1.0),
                rng.uniform(-math.pi / 2, math.pi / 2),
            ]
        )
        return Detection(box, float(np.median(depth[self._fov])), 0)
