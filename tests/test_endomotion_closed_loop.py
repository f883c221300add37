"""The labelling rule in closed loop: camera-side annotator + rule (no privileged state) drive the env.

Target (issue 3): >= 90% success per procedure. Measured on protocol seeds 1000-1031, 128 px,
continuous command, noisy detector (python -m lerobot_endowam.endomotion.closed_loop --continuous):
ureteroscopy 84.4 %, esophagoscopy 96.9 %, ERCP 100 % (see README). Ureteroscopy is still below
target: the stone's calyx is found from the renal pelvis only when the stone is seen from there
(the remaining lumen losses), and the UPJ is where the tip is cramped. The floors guard the
measured rates on the first 8 protocol seeds (6/8, 8/8, 8/8) so a regression of the labels shows
up here.
"""

import numpy as np
import pytest

from lerobot_endowam.endomotion.annotate import AnnotatorConfig, Chooser
from lerobot_endowam.endomotion.closed_loop import evaluate
from lerobot_endowam.endomotion.detect import Detection
from lerobot_endowam.endomotion.kalman import TrackStep

FLOORS = {"ureteroscopy": 0.625, "esophagoscopy": 0.875, "ercp": 0.875}


@pytest.mark.parametrize("task", list(FLOORS))
def test_label_rule_reaches_the_target_in_closed_loop(task):
    r = evaluate(task, list(range(1000, 1008)), discrete=False)
    print(task, r["success_rate"], r["outcomes"], r["failures"])
    assert r["success_rate"] >= FLOORS[task], r
    assert 0.5 < r["detection_rate"] < 1.0  # the detector's misses are part of the loop


def _step(hits, detected=True):
    return TrackStep(np.array([0.7, 0.5, 0.1, 0.1, 0.0]), detected, True, 0, hits=hits)


LUMEN = TrackStep(np.array([0.5, 0.5, 0.3, 0.3, 0.0]), True, True, 1, hits=10)


def _det(depth):
    return Detection(np.array([0.7, 0.5, 0.1, 0.1, 0.0]), depth, 50)


def test_a_tentative_target_track_is_not_chosen():
    """An outlier box starts a target track; it is chosen only once confirmed by more detections."""
    chooser, cfg = Chooser(AnnotatorConfig()), AnnotatorConfig()
    for hits in range(1, cfg.confirm_hits):
        assert chooser.choose(_step(hits), _det(4.0), LUMEN, _det(40.0), 5.0).kind == "lumen"
    assert chooser.choose(_step(cfg.confirm_hits), _det(4.0), LUMEN, _det(40.0), 5.0).kind == "target"


def test_a_far_target_yields_to_the_lumen_while_a_wall_is_close():
    """Seen past a narrow tube's end, the target waits while the wall is at the tip (with hysteresis)."""
    cfg = AnnotatorConfig()
    chooser = Chooser(cfg)
    far, room = _det(20.0), cfg.yield_clear_mm + 1.0
    assert chooser.choose(_step(5), far, LUMEN, _det(40.0), room).kind == "target"
    assert chooser.choose(_step(6), far, LUMEN, _det(40.0), cfg.yield_near_mm - 0.1).kind == "lumen"
    mid = (cfg.yield_near_mm + cfg.yield_clear_mm) / 2
    assert chooser.choose(_step(7), far, LUMEN, _det(40.0), mid).kind == "lumen"  # not clear yet
    assert chooser.choose(_step(8), far, LUMEN, _det(40.0), room).kind == "target"
    # A near target (final approach to a wall target) never yields.
    assert chooser.choose(_step(9), _det(cfg.yield_depth_mm - 1), LUMEN, _det(40.0), 0.5).kind == "target"
