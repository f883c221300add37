"""Where the target and its look-alike lie along the lumen, and what one depth threshold separates."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_endowam.analysis import landmark_order


def test_best_threshold_puts_the_target_on_its_side_and_counts_the_rest():
    target = np.array([10.0, 12.0, 14.0, 30.0])  # the last lumen's target lies past every look-alike
    lookalike = np.array([20.0, 22.0, 24.0, 26.0])
    r = landmark_order.best_threshold(target, lookalike)
    assert r["target_first"] and r["separated"] == pytest.approx(0.75) and 14.0 < r["threshold_mm"] < 20.0
    flipped = landmark_order.best_threshold(lookalike, target)  # the target second: the other side
    assert not flipped["target_first"] and flipped["separated"] == pytest.approx(0.75)


def test_esophagoscopy_is_told_apart_by_depth_alone_and_ercp_mostly():
    eso = landmark_order.summary("esophagoscopy", range(3000, 3100))
    assert set(eso) == {"proximal", "distal"}
    assert eso["proximal"]["target_first"] and not eso["distal"]["target_first"]
    for r in eso.values():
        assert r["separated"] == 1.0
    ercp = landmark_order.summary("ercp", range(3000, 3100))["major"]
    assert not ercp["target_first"]  # the minor papilla comes first
    assert 0.5 < ercp["separated"] < 1.0  # the two depth ranges overlap
    with pytest.raises(ValueError, match="another calyx"):
        landmark_order.landmark_depths("ureteroscopy", range(1))
