"""The labelling rule in closed loop: camera-side annotator + rule (no privileged state) drive the env.

Target (issue 10): the imitation ceiling, the rule executed as EndoWAM executes its labels (5 bins,
re-planned every step), >= 90 % per procedure. Measured on protocol seeds 1000-1031, 128 px, noisy
detector, the target's distance read from its apparent size (endowam-rule-closed-loop --bins 5):
ureteroscopy 90.6 %, esophagoscopy 100 %, ERCP 100 % (dev seeds 3000-3015, the only ones chosen
on: 93.8 / 100 / 100 %). The floors guard the first protocol seeds with one episode of slack:
12 in ureteroscopy (measured 11 of 12; falling from 90 % to 75 %, 9 of 12, fails here), 8 in the
two procedures the rule solves every time (measured 8 of 8 each). The full 32 are
`endowam-rule-closed-loop --bins 5` (a command: 24 seeds took 3 minutes of the suite).
"""

import math

import numpy as np
import pytest

from lerobot_endowam.endomotion.annotate import AnnotatorConfig, Chooser
from lerobot_endowam.endomotion.closed_loop import evaluate
from lerobot_endowam.endomotion.detect import Detection, Detector, DetectorNoise
from lerobot_endowam.endomotion.kalman import TrackStep
from lerobot_endowam.endomotion.obb import apparent_distance_mm
from lerobot_env_endoscope.optics import HALF_FOV_DEG

# procedure: (episodes, successes needed)
FLOORS = {"ureteroscopy": (12, 10), "esophagoscopy": (8, 7), "ercp": (8, 7)}


@pytest.mark.parametrize("task", list(FLOORS))
def test_label_rule_reaches_the_target_in_closed_loop(task):
    episodes, needed = FLOORS[task]
    r = evaluate(task, list(range(1000, 1000 + episodes)), n_bins=5, discrete=True)
    print(task, r["success_rate"], r["outcomes"], r["failures"])
    assert r["success_rate"] * episodes >= needed, r
    assert 0.5 < r["detection_rate"] < 1.0  # the detector's misses are part of the loop


def _step(hits, detected=True):
    return TrackStep(np.array([0.7, 0.5, 0.1, 0.1, 0.0]), detected, True, 0, hits=hits)


LUMEN = TrackStep(np.array([0.5, 0.5, 0.3, 0.3, 0.0]), True, True, 1, hits=10)
# The choice's logic in millimetres: the detections below carry their distance (the depth map's).
DEPTH = AnnotatorConfig(target_distance="depth")


def _det(depth):
    return Detection(np.array([0.7, 0.5, 0.1, 0.1, 0.0]), depth, 50)


def test_a_tentative_target_track_is_not_chosen():
    """An outlier box starts a target track; it is chosen only once confirmed by more detections."""
    cfg = DEPTH
    chooser = Chooser(cfg)
    for hits in range(1, cfg.confirm_hits):
        assert chooser.choose(_step(hits), _det(4.0), LUMEN, _det(40.0), 5.0).kind == "lumen"
    assert chooser.choose(_step(cfg.confirm_hits), _det(4.0), LUMEN, _det(40.0), 5.0).kind == "target"


NO_TARGET = TrackStep(None, False, False)


def test_a_far_target_yields_to_the_lumen_while_the_tube_is_narrow():
    """Seen past a narrow tube's end, the target waits until there is room to turn to it."""
    cfg = DEPTH
    chooser = Chooser(cfg)
    far, narrow, room = _det(20.0), cfg.yield_radius_mm - 2.0, cfg.yield_radius_mm + 1.0
    for k in range(cfg.radius_window):
        assert chooser.choose(_step(5 + k), far, LUMEN, _det(40.0), 5.0, narrow).kind == "lumen"
    kinds = [
        chooser.choose(_step(10 + k), far, LUMEN, _det(40.0), 5.0, room).kind
        for k in range(cfg.radius_window)
    ]
    assert (
        kinds[0] == "lumen" and kinds[-1] == "target"
    )  # the room is a running median: one wide frame is not room
    # A near target (the final approach to a wall target) never yields.
    chooser = Chooser(cfg)
    assert (
        chooser.choose(_step(9), _det(cfg.yield_depth_mm - 1), LUMEN, _det(40.0), 0.5, narrow).kind
        == "target"
    )


def _box_of_sphere(size_mm, depth_mm):
    """The box a sphere of radius size_mm at depth depth_mm (its centre) projects to, at the view's centre."""
    side = (
        size_mm / depth_mm / math.tan(math.radians(HALF_FOV_DEG))
    )  # its radius in view units = its side / image
    return np.array([0.5, 0.5, side, side, 0.0])


def test_apparent_distance_is_the_distance_the_box_size_implies():
    assert apparent_distance_mm(_box_of_sphere(2.0, 12.0), 2.0) == pytest.approx(10.0)
    # A smaller target at the same distance looks farther: it is approached closer.
    assert apparent_distance_mm(_box_of_sphere(1.5, 12.0), 2.0) == pytest.approx(14.0)  # truly 10.5
    assert apparent_distance_mm(np.zeros(5), 2.0) == math.inf


def test_the_target_is_chosen_and_held_by_its_apparent_size_not_the_depth_map():
    """With target_distance="apparent" (the default) the depth map's distance is ignored: a small
    box is far (the lumen leads), the same target looking big is near (it is the region, and its
    distance, which the hold rule reads, is the one its size implies)."""
    cfg = AnnotatorConfig()
    size = 2.5
    chooser = Chooser(cfg, target_size_mm=size)
    far = _box_of_sphere(size, cfg.approach_mm + cfg.hysteresis_mm + 10.0)
    near = _box_of_sphere(size, 8.0)
    step = lambda box: TrackStep(box, True, True, 0, hits=9)  # noqa: E731
    # The depth map says the opposite (3 mm for the small box, 30 mm for the big one): only the size decides.
    assert chooser.choose(step(far), Detection(far, 3.0, 50), LUMEN, _det(40.0), 5.0).kind == "lumen"
    a = chooser.choose(step(near), Detection(near, 30.0, 50), LUMEN, _det(40.0), 5.0)
    assert a.kind == "target" and a.depth_mm == pytest.approx(8.0 - size)
    with pytest.raises(ValueError, match="target_size_mm > 0"):
        Chooser(cfg)
    with pytest.raises(ValueError, match="target_distance must be one of"):
        AnnotatorConfig(target_distance="median")


def test_entering_a_wide_space_without_a_target_starts_one_search():
    """After a narrow tube, a view that opens wide (the renal pelvis) is swept until the target shows."""
    cfg = DEPTH
    chooser = Chooser(cfg)
    for _ in range(cfg.tube_window):
        assert chooser.choose(NO_TARGET, None, LUMEN, _det(40.0), 2.0, 3.0).kind == "lumen"
    kinds = [
        chooser.choose(NO_TARGET, None, LUMEN, _det(40.0), 4.0, 3.0 * cfg.search_widening + 1).kind
        for _ in range(cfg.radius_window)
    ]
    assert kinds[0] == "lumen" and kinds[-1] == "search"
    a = chooser.choose(NO_TARGET, None, LUMEN, _det(40.0), 4.0, 10.0)
    assert a.kind == "search" and a.tracked and a.obb[2] == 0  # nothing to look at: the rule sweeps
    # A tentative target: the search holds it in view (its box) until it is confirmed, then it is chosen.
    a = chooser.choose(_step(1), _det(15.0), LUMEN, _det(40.0), 4.0, 10.0)
    assert a.kind == "search" and a.obb[2] > 0
    assert chooser.choose(_step(cfg.confirm_hits), _det(15.0), LUMEN, _det(40.0), 4.0, 10.0).kind == "target"
    # Found: no more searching in this episode.
    assert chooser.choose(NO_TARGET, None, LUMEN, _det(40.0), 4.0, 10.0).kind == "lumen"


def test_search_runs_out():
    cfg = DEPTH
    chooser = Chooser(cfg)
    for _ in range(cfg.tube_window):
        chooser.choose(NO_TARGET, None, LUMEN, _det(40.0), 2.0, 3.0)
    kinds = [
        chooser.choose(NO_TARGET, None, LUMEN, _det(40.0), 4.0, 12.0).kind
        for _ in range(cfg.search_steps + cfg.radius_window + 5)
    ]
    assert kinds.count("search") == cfg.search_steps and kinds[-1] == "lumen"


def _branch(hits, x=0.3):
    return TrackStep(np.array([x, 0.5, 0.2, 0.2, 0.0]), True, True, 2, hits=hits)


def test_the_instructed_branch_leads_where_there_is_room():
    """In the wide pelvis a confirmed track of the named calyx's mouth is the region (ahead of the
    lumen, which may be another calyx); in the narrow ureter the lumen keeps the lead; a confirmed
    near target still wins over the branch."""
    cfg = DEPTH
    wide, narrow = cfg.yield_radius_mm + 3.0, cfg.yield_radius_mm - 2.0
    chooser = Chooser(cfg)
    for _ in range(cfg.radius_window):
        a = chooser.choose(NO_TARGET, None, LUMEN, _det(40.0), 4.0, narrow, _branch(10), _det(30.0))
        assert a.kind == "lumen"
    kinds = [
        chooser.choose(NO_TARGET, None, LUMEN, _det(40.0), 4.0, wide, _branch(10), _det(30.0)).kind
        for _ in range(cfg.radius_window)
    ]
    assert kinds[-1] == "branch"
    a = chooser.choose(NO_TARGET, None, LUMEN, _det(40.0), 4.0, wide, _branch(10, x=0.2), _det(30.0))
    assert a.obb[0] == pytest.approx(0.2) and a.depth_mm == 30.0  # the branch's box and depth
    # Tentative (one detection, perhaps an outlier): not chosen.
    assert (
        chooser.choose(NO_TARGET, None, LUMEN, _det(40.0), 4.0, wide, _branch(1), _det(30.0)).kind == "lumen"
    )
    assert (
        chooser.choose(_step(9), _det(10.0), LUMEN, _det(40.0), 4.0, wide, _branch(10), _det(30.0)).kind
        == "target"
    )


def test_branch_region_is_the_named_branch_wall_and_top_depth_ignores_a_crack():
    """The branch detector boxes the pixels of the instructed branch's wall (SEG_BRANCH) only; the
    lumen's top depth is a percentile, so a hairline crack of far-plane pixels does not decide it."""
    from lerobot_env_endoscope.scene import SEG_BRANCH, SEG_WALL

    n = 128
    det = Detector(n, np.random.default_rng(0), DetectorNoise.off())
    seg = np.full((n, n), SEG_WALL, np.uint8)
    depth = np.full((n, n), 5.0)
    assert det.branch_region(seg, depth) is None and det.lumen_region(seg, depth) is None
    seg[20:40, 80:100] = SEG_BRANCH  # the calyx seen through its mouth, up and to the right
    depth[20:40, 80:100] = 12.0
    got = det.branch_region(seg, depth)
    assert got.pixels == 400 and got.depth_mm == 12.0
    assert got.obb[0] == pytest.approx(89.5 / n, abs=0.01) and got.obb[1] == pytest.approx(29.5 / n, abs=0.01)
    crack = np.full((n, n), 5.0)
    crack[60:66, 64] = 400.0  # six far-plane pixels along a chunk seam
    assert det.lumen_region(np.full((n, n), SEG_WALL, np.uint8), crack) is None


def test_local_radius_reads_z_depth():
    """MuJoCo's depth is along the optical axis: in a tube of radius R seen along its axis, a rim
    pixel at view radius r has z = R / (r tan(half FOV)); the estimate must give R back."""
    from lerobot_env_endoscope.optics import HALF_FOV_DEG
    from lerobot_env_endoscope.scene import SEG_WALL

    n = 128
    det = Detector(n, np.random.default_rng(0), DetectorNoise.off())
    c = (n - 1) / 2.0
    rows, cols = np.mgrid[0:n, 0:n]
    r = np.hypot((cols - c) / (n / 2.0), (rows - c) / (n / 2.0))
    for R in (3.0, 10.0):
        depth = R / np.maximum(r, 1e-3) / math.tan(math.radians(HALF_FOV_DEG))
        seg = np.full((n, n), SEG_WALL, np.uint8)
        assert det.local_radius(seg, depth) == pytest.approx(R, rel=0.02)
