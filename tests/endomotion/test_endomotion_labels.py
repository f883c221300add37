"""Action labels follow the documented rule (labels.py) on constructed offsets."""

import math

import numpy as np
import pytest

from lerobot_endowam.endomotion.labels import LOST_COMMAND, LabelRule, command, is_lost, label_frames
from lerobot_env_endoscope.optics import HALF_FOV_DEG
from lerobot_env_endoscope.scope import BEND_STEP_DEG, ROLL_STEP_DEG
from lerobot_env_endoscope.steering import from_bins, steer, to_bins

RULE = LabelRule.for_task("esophagoscopy")
FAR = 50.0  # mm: no wall near, target far


def box(dx, dy, side=0.1, angle=0.0):
    """A box centred at view offset (dx, dy) (x right, y up, FOV radius 1)."""
    return np.array([0.5 + dx / 2, 0.5 - dy / 2, side, side, angle])


def rule_says(dx, dy, radius=0.0, advance=True, bend=0.0, rule=RULE):
    return steer(
        dx,
        dy,
        radius,
        half_fov_deg=HALF_FOV_DEG,
        roll_step_deg=ROLL_STEP_DEG,
        bend_step_deg=BEND_STEP_DEG,
        advance=advance,
        bend_rad=bend,
        roll_gain=rule.roll_gain,
        bend_gain=rule.bend_gain,
    )


def offset_at(deg: float) -> float:
    """The normalised image offset of a point `deg` degrees off the optical axis."""
    return math.tan(math.radians(deg)) / math.tan(math.radians(HALF_FOV_DEG))


def test_the_gains_widen_each_bins_band_of_offsets():
    """A 2.5-degree offset on the bending axis asks the expert's gain (1) for a half bend; the labels'
    gain 0.33 holds until 3.6 degrees and gives a half bend up to 10.9 (5 bins: edges 0.2, 0.6)."""
    gentle = LabelRule.for_task("esophagoscopy", roll_gain=0.33, bend_gain=0.33)

    def bend(deg, rule):
        return to_bins(command("lumen", box(0.0, offset_at(deg), 0.4), FAR, FAR, True, 0.0, rule), 5)[2]

    assert (RULE.roll_gain, RULE.bend_gain) == (1.0, 1.0)  # the default is the expert's
    assert [bend(d, RULE) for d in (1.0, 2.5, 4.0)] == [2, 3, 4]
    assert [bend(d, gentle) for d in (1.0, 3.0, 4.0, 10.0, 12.0)] == [2, 2, 3, 3, 4]
    # The same for roll: an offset 15 degrees clockwise of up (far from the centre) is a full roll
    # back at gain 1 (one step turns 10 degrees), a half roll at 0.33.
    dx, dy = 0.5 * math.sin(math.radians(15)), 0.5 * math.cos(math.radians(15))
    assert to_bins(rule_says(dx, dy), 5)[1] == 0 and to_bins(rule_says(dx, dy, rule=gentle), 5)[1] == 1


def test_without_the_wall_stop_a_centred_lumen_is_advanced_into_even_beside_a_wall():
    """The wall stop reads the nearest wall from depth; `wall_stop=False` leaves the advance as the
    box asks, while the bend stop (deflecting further beside a wall) still applies."""
    free = LabelRule.for_task("esophagoscopy", wall_stop=False)
    near = 0.5  # mm: a wall at the tip
    assert command("lumen", box(0.0, 0.0, 0.4), FAR, near, True, 0.0, RULE)[0] == 0.0
    assert command("lumen", box(0.0, 0.0, 0.4), FAR, near, True, 0.0, free)[0] == 1.0
    up = box(0.0, offset_at(10.0), 0.4)  # bend up from straight: deflecting further
    assert (
        command("lumen", up, FAR, near, True, 0.0, free)[2]
        == 0.0
        < command("lumen", up, FAR, FAR, True, 0.0, free)[2]
    )
    assert free.record()["wall_stop"] is False and "wall_stop" not in RULE.record()


def test_a_builds_record_of_the_rule_names_the_gains_only_where_they_change_the_labels():
    """Builds from before the gains existed recorded the rule without them; the default rule's
    record is still that, so such a build is recognised (endomotion/build.py compares plans)."""
    assert "roll_gain" not in RULE.record() and "bend_gain" not in RULE.record()
    assert set(RULE.record()) | {"roll_gain", "bend_gain", "wall_stop"} == set(vars(RULE))
    gentle = LabelRule.for_task("esophagoscopy", roll_gain=0.33)
    assert gentle.record()["roll_gain"] == 0.33 and "bend_gain" not in gentle.record()


@pytest.mark.parametrize("gains", [(0.0, 0.33), (0.33, 1.5), (-0.1, 0.33)])
def test_gains_outside_zero_to_one_are_refused(gains):
    with pytest.raises(ValueError, match="roll_gain and bend_gain must be in"):
        LabelRule(roll_gain=gains[0], bend_gain=gains[1])
    with pytest.raises(ValueError, match="roll_gain and bend_gain must be in"):
        steer(
            0.1,
            0.1,
            0.0,
            half_fov_deg=HALF_FOV_DEG,
            roll_step_deg=ROLL_STEP_DEG,
            bend_step_deg=BEND_STEP_DEG,
            roll_gain=gains[0],
            bend_gain=gains[1],
        )


@pytest.mark.parametrize(
    "dx,dy",
    [
        (0.0, 0.0),
        (0.0, 0.3),
        (0.0, -0.3),
        (0.05, 0.0),
        (0.5, 0.0),
        (-0.5, 0.1),
        (0.3, 0.3),
        (-0.2, -0.6),
        (0.1, 0.02),
    ],
)
def test_lumen_labels_are_the_steering_rule(dx, dy):
    cmd = command("lumen", box(dx, dy, side=0.4), FAR, FAR, True, 0.0, RULE)
    np.testing.assert_allclose(cmd, rule_says(dx, dy), atol=1e-6)


def test_documented_bins_on_constructed_offsets():
    """3 bins per axis: 0 negative, 1 hold, 2 positive (insertion advance / roll / bend up)."""

    def bins(dx, dy, kind="lumen", depth=FAR, near=FAR, side=0.1):
        return to_bins(command(kind, box(dx, dy, side), depth, near, True, 0.0, RULE)).tolist()

    assert bins(0.0, 0.0) == [2, 1, 1]  # centred: advance, hold roll and bending
    assert bins(0.0, 0.4) == [1, 1, 2]  # above, on the bending axis: bend up, no advance
    assert bins(0.0, -0.4) == [1, 1, 0]  # below: bend down
    assert bins(0.5, 0.0) == [
        1,
        0,
        1,
    ]  # right: roll it onto the bending axis first (positive roll = clockwise)
    assert bins(-0.5, 0.0) == [1, 2, 1]  # left: the other roll
    assert bins(0.0, 0.0, "target", depth=5.0) == [1, 1, 1]  # target reached: hold
    assert bins(0.0, 0.0, "target", side=0.7) == [0, 1, 1]  # target filling the view: retract
    assert bins(0.0, 0.0, near=0.5) == [1, 1, 1]  # wall at the tip: no advancing
    lost = command("none", np.zeros(5), 0.0, FAR, False, 0.0, RULE)
    assert to_bins(lost).tolist() == [0, 1, 1]


def test_roll_sign_turns_the_offset_onto_the_bending_axis():
    """A positive roll turns the scene clockwise: an offset to the right (clockwise of up by 90
    degrees) needs a negative roll to come up to the bending axis."""
    cmd = command("lumen", box(0.4, 0.4), FAR, FAR, True, 0.0, RULE)
    assert cmd[1] < 0  # offset 45 degrees clockwise from up: roll back by 45 degrees
    assert math.isclose(cmd[1], -1.0)  # 45 degrees is more than one 10-degree step


def test_search_sweeps_the_view_and_holds_a_tentative_target():
    """Search (a wide space, no target yet): creep, roll, bend toward search_bend_deg; with a
    tentative target's box in the frame, hold still so the detector can confirm it."""
    sweep = command("search", np.zeros(5), 0.0, FAR, True, 0.0, RULE)
    assert sweep[0] == pytest.approx(RULE.search_advance) and sweep[1] == pytest.approx(RULE.search_roll)
    assert sweep[2] == pytest.approx(1.0)  # straight tip: bend (either way) toward the search angle
    bent = math.radians(RULE.search_bend_deg)
    assert command("search", np.zeros(5), 0.0, FAR, True, bent, RULE)[2] == pytest.approx(0.0, abs=1e-6)
    assert command("search", np.zeros(5), 0.0, FAR, True, -bent - 0.5, RULE)[2] > 0  # bent down too far: back
    assert command("search", np.zeros(5), 0.0, 0.3, True, 0.0, RULE)[0] == 0.0  # the wall stop still holds
    np.testing.assert_array_equal(command("search", box(0.3, 0.2), 15.0, FAR, True, 0.0, RULE), 0.0)
    assert to_bins(sweep).tolist() == [1, 2, 2]  # 3 bins: hold insertion (0.15 is within "hold"), roll, bend


def test_wall_stop_scales_insertion():
    a, b = (r * RULE.tip_radius_mm for r in RULE.wall_stop_radii)
    free = command("lumen", box(0, 0), FAR, FAR, True, 0.0, RULE)[0]
    half = command("lumen", box(0, 0), FAR, (a + b) / 2, True, 0.0, RULE)[0]
    assert free == pytest.approx(1.0) and half == pytest.approx(0.5)
    # Retracting is never capped.
    assert command("target", box(0, 0, side=0.8), 5.0, 0.1, True, 0.0, RULE)[0] == pytest.approx(-1.0)


def test_wall_stop_scales_deflecting_further_not_straightening():
    """Bending that adds to the current bend (or starts one) is capped by the nearest wall like
    advancing; bending back toward straight is not."""
    a, b = (r * RULE.tip_radius_mm for r in RULE.bend_stop_radii)
    up = box(0.0, 0.4)  # the region above: the rule bends up (+)
    for bend in (0.0, 0.3):  # straight, or already bent up: bending up deflects further
        free = command("lumen", up, FAR, FAR, True, bend, RULE)[2]
        half = command("lumen", up, FAR, (a + b) / 2, True, bend, RULE)[2]
        touching = command("lumen", up, FAR, a, True, bend, RULE)[2]
        assert free > 0.5 and half == pytest.approx(free / 2, rel=1e-5) and touching == 0.0, bend
    # Bent down, the same command straightens the tip: never capped.
    assert command("lumen", up, FAR, a, True, -0.3, RULE)[2] == pytest.approx(
        command("lumen", up, FAR, FAR, True, -0.3, RULE)[2]
    )


@pytest.mark.parametrize("n_bins", [2, 3, 5, 7])
def test_number_of_bins_is_configurable(n_bins):
    rule = LabelRule.for_task("ercp", n_bins=n_bins)
    obbs = np.stack([box(dx, dy) for dx, dy in [(0, 0), (0.3, 0.1), (-0.2, -0.5), (0.0, 0.25)]])
    n = len(obbs)
    lab = label_frames(
        ["lumen"] * n, obbs, np.full(n, FAR), np.full(n, FAR), np.ones(n, bool), np.zeros(n), rule
    )
    assert lab.bins.min() >= 0 and lab.bins.max() < n_bins
    np.testing.assert_array_equal(lab.bins, to_bins(lab.action, n_bins))
    # A bin's centre falls back into the same bin (the discrete policy executes from_bins).
    np.testing.assert_array_equal(to_bins(from_bins(lab.bins, n_bins), n_bins), lab.bins)


def test_untracked_frames_are_invalid_and_back_off():
    obbs = np.stack([box(0.1, 0.1), np.zeros(5)])
    lab = label_frames(
        ["lumen", "none"], obbs, np.full(2, FAR), np.full(2, FAR), np.array([True, False]), np.zeros(2), RULE
    )
    np.testing.assert_array_equal(lab.valid, [[1, 1, 1], [0, 0, 0]])
    np.testing.assert_allclose(lab.action[1], LOST_COMMAND)


def test_lost_frames_are_recognised_from_the_command_alone():
    """Policies train on `action` and derive validity with is_lost: no tracked command may equal
    the recovery command, whatever the box, depth, wall distance and bend."""
    rng = np.random.default_rng(0)
    for task in ("ureteroscopy", "esophagoscopy", "ercp"):
        rule = LabelRule.for_task(task)
        for _ in range(400):
            kind = rng.choice(["lumen", "target", "branch", "search"])
            obb = box(rng.uniform(-0.9, 0.9), rng.uniform(-0.9, 0.9), side=rng.choice([0.0, 0.05, 0.3, 1.2]))
            cmd = command(
                kind, obb, rng.uniform(0, 40), rng.uniform(0, 5), True, rng.uniform(-1.2, 1.2), rule
            )
            assert not is_lost(cmd), (kind, obb, cmd)
        assert is_lost(command("none", np.zeros(5), FAR, FAR, False, 0.3, rule))
    np.testing.assert_array_equal(
        is_lost(np.array([LOST_COMMAND, [-0.5, 0.1, 0.0]], np.float32)), [True, False]
    )


def test_bad_bins_fail():
    with pytest.raises(ValueError, match="n_bins"):
        LabelRule(n_bins=1)


def test_default_bins_keep_a_wall_capped_bend():
    """5 bins (LabelRule.n_bins, which the builder and closed_loop read): near a wall, with the
    lumen above and so no advancing, the bend stop caps deflecting to about 0.3. Executed as 5
    bins that is a half bend step; 3 bins (edges +/-1/3) make it "hold" on every axis, and the
    tip stalls there until the episode times out (the ureteroscopy timeouts of the 3-bin ceiling)."""
    from dataclasses import fields

    from lerobot_endowam.endomotion.build import BuildConfig

    rule = LabelRule.for_task("ureteroscopy")
    assert rule.n_bins == 5 and {f.name: f.default for f in fields(BuildConfig)}["bins"] == rule.n_bins
    a, b = (r * rule.tip_radius_mm for r in rule.bend_stop_radii)
    cmd = command("lumen", box(0.0, 0.32), FAR, a + 0.31 * (b - a), True, 0.0, rule)
    assert cmd[0] == 0.0 and cmd[1] == 0.0 and cmd[2] == pytest.approx(0.31, abs=1e-3)
    np.testing.assert_array_equal(from_bins(to_bins(cmd, rule.n_bins), rule.n_bins), [0.0, 0.0, 0.5])
    np.testing.assert_array_equal(from_bins(to_bins(cmd, 3), 3), [0.0, 0.0, 0.0])  # 3 bins: stalled
