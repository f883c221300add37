"""The camera-side annotator: detector + Kalman tracks -> each frame's task-relevant box.

Two tracks run side by side, one on the instructed target, one on the lumen/orifice ahead (a third
on the instructed branch, below). The task-relevant region is the target once it is tracked and
near (its distance within `approach_mm`, the env's localization distance; once chosen it stays
chosen up to `approach_mm + hysteresis_mm` so the choice does not flicker), else the instructed
branch where there is one (below), else the lumen. This mirrors the paper's phases from what the
camera sees: cannulate the orifice, follow the lumen, then reach the target.

The target's distance is read from what the frame shows (`target_distance="apparent"`): its box's
apparent size, as if it were the procedure's largest target (`ProcedureSpec.largest_target_mm`,
obb.apparent_distance_mm). A policy sees the box but not the depth map, so labels that switch and
hold on the depth map's distance are not a function of its input: a frame classifier got only
half of the final approach's labels right (`endowam-analyze pixel_probe`). Assuming the largest size makes
a smaller target look farther, so it is approached closer: every target is held within the env's
reach distance. `target_distance="depth"` reads the depth map (the median depth of the target's
pixels), as EndoMotion was labelled before.

Two guards, both from the view alone:
- a target track counts only once confirmed (`confirm_hits` detections): a single outlier box
  (the detector's look-alike or random patch, whose depth is the view's median, i.e. "near" in a
  narrow tube) otherwise takes over and the rule turns hard toward nothing;
- a far target (depth > `yield_depth_mm`) yields to the lumen while the tube is narrow (the
  room, a running median of the local radius read from the depth at the rim of the view, is below
  `yield_radius_mm`): a stone seen past the end of the ureter cannot be turned to from inside it
  (bending sweeps the tip into a 2 mm clearance); the lumen carries the tip out first. A near
  target (the final approach to a wall target) never yields.

The instructed branch: where the instruction names the side branch that holds the target (the
"{where} calyx" of ureteroscopy), a third track follows that branch's wall, seen through its mouth
(the detector's grounded branch class). Once confirmed it is the region, ahead of the lumen,
wherever the room is at least `yield_radius_mm` (the renal pelvis, where the deepest part of the
view is often another calyx or the pelvis' own end), so the tip turns into the named calyx. In the
narrow ureter the lumen keeps the lead; in the calyx itself the lumen and the target take over.

Search: when the view opens into a wide space after a narrow tube (the room exceeds
`search_widening` x the median room of the last `tube_window` frames, e.g. ureter -> renal pelvis)
and no target or branch is confirmed, the region is "search" for up to `search_steps` frames, once per
episode: the rule sweeps the view (labels.py: creep, roll, tip bent to `search_bend_deg`); a
tentative target track (seen, not yet confirmed) is held still in view until it is confirmed
(then it is the target) or lost. In a lumen that only narrows (esophagus, duodenum) it never starts.

Two modes share the detector, the tracker model and the choice (`Chooser`):
- `annotate_sequence`: a recorded trajectory, with Kalman-smoothed tracks (the dataset's labels);
- `Annotator.update`: frame by frame, causal filter only (the closed-loop controller).
"""

from __future__ import annotations

import collections
from dataclasses import asdict, dataclass, field

import numpy as np

from lerobot_env_endoscope.procedures import check_task

from .detect import Detection, Detector, DetectorNoise, FrameDetections, RegionRule
from .kalman import OBBTracker, TrackerConfig, TrackStep, track
from .obb import apparent_distance_mm

KINDS = ("none", "lumen", "target", "search", "branch")
TARGET_DISTANCES = ("apparent", "depth")  # AnnotatorConfig.target_distance


@dataclass(frozen=True)
class AnnotatorConfig:
    approach_mm: float = 25.0
    hysteresis_mm: float = 10.0
    confirm_hits: int = (
        3  # detections a target (or branch) track needs before it is chosen (outliers never get there)
    )
    yield_radius_mm: float = (
        5.0  # a far target yields to the lumen while the room (local radius) is below this ...
    )
    yield_depth_mm: float = 12.0  # ... and the target is farther than this (seen past a narrow tube's end)
    radius_window: int = 5  # frames in the running median of the local radius ("room"; holes, phantom walls)
    tube_window: int = 30  # frames in the median radius of the tube just travelled
    search_widening: float = 2.5  # entering a wide space: room > this x the tube just travelled ...
    search_steps: int = 40  # ... starts a search of this many frames (once), unless a target is confirmed
    target_distance: str = (
        "apparent"  # the target's distance: "apparent" (from its box's size) or "depth" (depth map)
    )
    noise: DetectorNoise = field(default_factory=DetectorNoise)
    rule: RegionRule = field(default_factory=RegionRule)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)

    def __post_init__(self):
        if self.target_distance not in TARGET_DISTANCES:
            raise ValueError(
                f"target_distance must be one of {TARGET_DISTANCES}, got {self.target_distance!r}"
            )


# The detector's error models by name (`--detector-noise` of the build and the rule check).
# "realistic" simulates a live detector (jitter, misses, bursts, outliers); "off" reads the
# rendered segmentation and depth exactly, like a careful offline annotator. Two realistic
# annotations of the same recordings disagree on many of their labels (`endowam-analyze
# label_agreement`), which caps what a policy can learn from a frame.
DETECTOR_NOISE = {"realistic": DetectorNoise(), "off": DetectorNoise.off()}


def detector_noise_name(noise: dict | None) -> str:
    """The DETECTOR_NOISE name of a noise as a build plan records it (asdict), else "custom {...}"."""
    return next((name for name, n in DETECTOR_NOISE.items() if asdict(n) == noise), f"custom {noise}")


def annotator_config(detector_noise: str = "realistic", **kw) -> AnnotatorConfig:
    """The annotator with one of the DETECTOR_NOISE models."""
    if detector_noise not in DETECTOR_NOISE:
        raise ValueError(f"detector noise must be one of {sorted(DETECTOR_NOISE)}, got {detector_noise!r}")
    return AnnotatorConfig(noise=DETECTOR_NOISE[detector_noise], **kw)


@dataclass
class FrameAnnotation:
    """The annotation of one frame (all rotation-invariant except `obb`)."""

    kind: str  # one of KINDS
    obb: np.ndarray  # (5,) box of the chosen region (zeros when kind == "none")
    detected: bool  # the chosen region was detected in this frame (-> target_valid)
    tracked: bool  # the chosen region has a live track (-> action labels valid)
    depth_mm: (
        float  # distance of the chosen region (the target's as `target_distance` reads it: the hold rule)
    )
    near_mm: float = float("inf")  # nearest wall in view (used by the rule's wall stop)


class Chooser:
    """Picks the frame's region from the tracks (stateful: the approach hysteresis, the room, the search).

    target_size_mm: the size the target's apparent distance assumes (the procedure's largest
    target); needed when `config.target_distance` is "apparent", unused with "depth".
    """

    def __init__(self, config: AnnotatorConfig, target_size_mm: float | None = None):
        if config.target_distance == "apparent" and not (target_size_mm and target_size_mm > 0):
            raise ValueError(
                "target_distance='apparent' reads the target's distance from its box's size: give "
                f"target_size_mm > 0 (ProcedureSpec.largest_target_mm), got {target_size_mm!r}"
            )
        self.cfg = config
        self._size_mm = target_size_mm if config.target_distance == "apparent" else None
        self._target_depth = float("inf")
        self._on_target = False
        self._radii: collections.deque[float] = collections.deque(maxlen=config.radius_window)
        self._tube: collections.deque[float] = collections.deque(maxlen=config.tube_window)
        self._searched = False
        self._search_left = 0

    def _room(self, radius_mm: float) -> float:
        """Running median of the local radius; starts the search when the view opens into a wide space."""
        self._radii.append(radius_mm)
        room = float(np.median(self._radii))
        widened = len(self._tube) == self._tube.maxlen and room > self.cfg.search_widening * float(
            np.median(self._tube)
        )
        if widened and not self._searched:
            self._searched, self._search_left = True, self.cfg.search_steps
        self._tube.append(room)
        return room

    def choose(
        self,
        t: TrackStep,
        t_det: Detection | None,
        lu: TrackStep,
        l_det: Detection | None,
        near_mm: float,
        radius_mm: float = float("inf"),
        br: TrackStep | None = None,
        b_det: Detection | None = None,
    ) -> FrameAnnotation:
        if t.detected and t_det is not None:
            self._target_depth = (
                t_det.depth_mm if self._size_mm is None else apparent_distance_mm(t_det.obb, self._size_mm)
            )
        if not t.tracked:
            self._target_depth = float("inf")
        limit = self.cfg.approach_mm + (self.cfg.hysteresis_mm if self._on_target else 0.0)
        confirmed = t.tracked and t.hits >= self.cfg.confirm_hits
        self._on_target = confirmed and self._target_depth <= limit
        room = self._room(radius_mm) if np.isfinite(radius_mm) else float("inf")
        yielded = (
            self._on_target
            and room < self.cfg.yield_radius_mm
            and self._target_depth > self.cfg.yield_depth_mm
        )
        if self._on_target and not (yielded and lu.tracked):
            self._search_left = 0  # found
            return FrameAnnotation("target", t.obb, t.detected, True, self._target_depth, near_mm)
        # The instructed branch, once confirmed, leads the way where there is room to turn to it.
        branch = br is not None and br.tracked and br.hits >= self.cfg.confirm_hits
        if branch and (room >= self.cfg.yield_radius_mm or not lu.tracked):
            self._search_left = 0
            return FrameAnnotation(
                "branch", br.obb, br.detected, True, b_det.depth_mm if b_det else 0.0, near_mm
            )
        if self._search_left > 0 and not confirmed:
            # Look around; a tentative target (seen, not yet confirmed) is held in view to confirm it.
            self._search_left -= 1
            box = t.obb if t.tracked else np.zeros(5)
            return FrameAnnotation("search", box, t.detected, True, self._target_depth, near_mm)
        if lu.tracked:
            return FrameAnnotation(
                "lumen", lu.obb, lu.detected, True, l_det.depth_mm if l_det else 0.0, near_mm
            )
        return FrameAnnotation("none", np.zeros(5), False, False, 0.0, near_mm)


def procedure_args(task: str) -> dict:
    """What the annotator is told of a procedure (`branch`, `target_size_mm` of annotate_sequence and
    Annotator): the procedure's own spec, never a shift's (a zero-shot shift is not announced)."""
    spec = check_task(task)
    return {"branch": spec.target_in_branch, "target_size_mm": spec.largest_target_mm}


def detect_renders(detector: Detector, seg: np.ndarray, depth: np.ndarray, branch: bool) -> FrameDetections:
    """One frame's detections from its segmentation (SEG_* classes) and depth (mm): the simulator's
    camera-side detector (detectors.SimulatorDetector runs it over an episode)."""
    detector.next_frame()
    return FrameDetections(
        detector.detect_target(seg, depth),
        detector.detect_lumen(seg, depth),
        detector.nearest_wall(seg, depth),
        detector.local_radius(seg, depth),
        detector.detect_branch(seg, depth) if branch else None,
    )


def _box(d: Detection | None) -> np.ndarray | None:
    return None if d is None else d.obb


def annotate_detections(
    frames: list[FrameDetections],
    config: AnnotatorConfig = AnnotatorConfig(),
    branch: bool = False,
    target_size_mm: float | None = None,
) -> list[FrameAnnotation]:
    """The stages after detection, whichever detector made `frames`: Kalman-smoothed tracks of the
    target, the lumen (and the instructed branch), then each frame's region (`Chooser`).

    branch: the instruction names the side branch that holds the target (procedures.ProcedureSpec
    .target_in_branch), so the branch is tracked too.
    target_size_mm: the procedure's largest target (ProcedureSpec.largest_target_mm), see Chooser.
    """
    t_steps = track([_box(f.target) for f in frames], config.tracker, smooth=True)
    l_steps = track([_box(f.lumen) for f in frames], config.tracker, smooth=True)
    b_steps = (
        track([_box(f.branch) for f in frames], config.tracker, smooth=True)
        if branch
        else [None] * len(frames)
    )
    chooser = Chooser(config, target_size_mm)
    return [
        chooser.choose(t, f.target, lu, f.lumen, f.near_mm, f.radius_mm, b, f.branch)
        for t, lu, b, f in zip(t_steps, l_steps, b_steps, frames, strict=True)
    ]


def annotate_sequence(
    segs,
    depths,
    rng: np.random.Generator,
    config: AnnotatorConfig = AnnotatorConfig(),
    branch: bool = False,
    target_size_mm: float | None = None,
) -> list[FrameAnnotation]:
    """Annotate a recorded trajectory (T segmentations and depth maps) with smoothed tracks: the
    simulator's detector (noise drawn from `rng`), then `annotate_detections`."""
    detector = Detector(segs[0].shape[0], rng, config.noise, config.rule)
    frames = [detect_renders(detector, s, d, branch) for s, d in zip(segs, depths, strict=True)]
    return annotate_detections(frames, config, branch, target_size_mm)


class Annotator:
    """Frame-by-frame (causal) annotator for a controller on live frames (`branch`, `target_size_mm`: see
    annotate_sequence)."""

    def __init__(
        self,
        image_size: int,
        rng: np.random.Generator,
        config: AnnotatorConfig = AnnotatorConfig(),
        branch: bool = False,
        target_size_mm: float | None = None,
    ):
        self.detector = Detector(image_size, rng, config.noise, config.rule)
        self.target = OBBTracker(config.tracker)
        self.lumen = OBBTracker(config.tracker)
        self.branch = OBBTracker(config.tracker) if branch else None
        self.chooser = Chooser(config, target_size_mm)

    def update(self, seg: np.ndarray, depth: np.ndarray) -> FrameAnnotation:
        """Annotate the next frame from its segmentation (SEG_* classes) and depth (mm)."""
        return self.update_detections(detect_renders(self.detector, seg, depth, self.branch is not None))

    def update_detections(self, f: FrameDetections) -> FrameAnnotation:
        """Annotate the next frame from any detector's detections (detectors.RegionDetector.detect_frame)."""
        t = self.target.step(_box(f.target))
        lu = self.lumen.step(_box(f.lumen))
        b = None if self.branch is None else self.branch.step(_box(f.branch))
        return self.chooser.choose(t, f.target, lu, f.lumen, f.near_mm, f.radius_mm, b, f.branch)
