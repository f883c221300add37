"""endowam-analyze calyx_view: the calyces' image directions at the pelvis, and its refusals."""

import json

import numpy as np
import pytest

from lerobot_endowam.analysis import calyx_view


def test_image_direction_is_clockwise_from_up():
    frame = np.eye(3)  # right = x, up = y, forward = z
    at = np.zeros(3)
    assert calyx_view.image_direction_deg(at, frame, [0.0, 1.0, 5.0]) == pytest.approx(0.0)
    assert calyx_view.image_direction_deg(at, frame, [1.0, 0.0, 5.0]) == pytest.approx(90.0)
    assert calyx_view.image_direction_deg(at, frame, [-1.0, 0.0, 5.0]) == pytest.approx(-90.0)


def test_two_expert_episodes_reach_the_pelvis_with_every_calyx_placed(tmp_path):
    out = tmp_path / "calyx_view.json"
    assert calyx_view.main(["--seeds", "3000", "3002", "--image-size", "32", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["summary"]["episodes"] == len(result["episodes"]) == 2
    for row in result["episodes"]:
        assert set(row["calyx_direction_deg"]) == {"upper", "middle", "lower"}
        assert all(-180 <= a <= 180 for a in row["calyx_direction_deg"].values())
        assert -180 <= row["roll_since_start_deg"] <= 180


@pytest.mark.parametrize("seeds", [["1000", "1010"], ["3005", "3005"]])
def test_protocol_seeds_and_an_empty_range_are_refused(seeds):
    with pytest.raises(SystemExit):
        calyx_view.main(["--seeds", *seeds])
