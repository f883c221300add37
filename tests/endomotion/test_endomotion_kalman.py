"""OBB Kalman tracking: less error and jitter than the raw detections, gaps bridged, outliers gated."""

import math

import numpy as np

from lerobot_endowam.endomotion import obb as obb_ops
from lerobot_endowam.endomotion.kalman import OBBTracker, TrackerConfig, track


def _truth(n: int = 200) -> np.ndarray:
    """A smoothly moving, growing, turning box (image fractions)."""
    t = np.arange(n)
    return np.stack(
        [
            0.5 + 0.25 * np.sin(t / 25.0),
            0.5 + 0.2 * np.cos(t / 35.0),
            0.12 + 0.04 * np.sin(t / 50.0),
            0.07 + 0.02 * np.cos(t / 40.0),
            0.8 * np.sin(t / 60.0),
        ],
        axis=1,
    )


def _noisy(truth: np.ndarray, rng: np.random.Generator, miss: float = 0.15) -> list:
    out = []
    for b in truth:
        if rng.random() < miss:
            out.append(None)
            continue
        d = b.copy()
        side = math.sqrt(b[2] * b[3])
        d[:2] += rng.normal(0, 0.05 * side + 0.004, 2)
        d[2:4] *= np.exp(rng.normal(0, 0.08, 2))
        d[4] = obb_ops.wrap_angle(d[4] + rng.normal(0, math.radians(6)))
        out.append(d)
    return out


def _centre_err(boxes, truth, mask):
    sq = [np.sum((b[:2] - t[:2]) ** 2) for b, t, m in zip(boxes, truth, mask, strict=True) if m]
    return float(np.sqrt(np.mean(sq)))


def _jitter(centres: np.ndarray) -> float:
    """Mean squared second difference of the centre track: what a steering rule turns into dithering."""
    return float(np.mean(np.sum(np.diff(centres, n=2, axis=0) ** 2, axis=1)))


def test_kalman_is_more_accurate_and_smoother_than_raw_detections():
    """Measured on this track: centre RMS error raw 0.0121, filter 0.0116, smoother 0.0099; jitter
    raw 9.3e-4, filter 7.5e-4, smoother 4.1e-4. The causal filter is tuned for little lag (a
    controller on lagged boxes oscillates); the dataset's boxes come from the smoother."""
    truth = _truth()
    dets = _noisy(truth, np.random.default_rng(0), miss=0.0)
    raw = np.stack(dets)
    mask = np.ones(len(truth), bool)
    mask[:10] = False  # the filter's start-up
    filt = np.stack([s.obb for s in track(dets)])
    smoothed = np.stack([s.obb for s in track(dets, smooth=True)])
    err_raw, err_f, err_s = (_centre_err(b, truth, mask) for b in (raw, filt, smoothed))
    jit_raw, jit_f, jit_s = (_jitter(b[10:, :2]) for b in (raw, filt, smoothed))
    assert err_s < err_f < err_raw and err_s < 0.85 * err_raw, (err_raw, err_f, err_s)
    assert jit_s < jit_f < jit_raw and jit_s < 0.5 * jit_raw, (jit_raw, jit_f, jit_s)


def test_gaps_are_bridged_then_the_track_is_dropped():
    truth = _truth(60)
    dets = _noisy(truth, np.random.default_rng(1), miss=0.0)
    cfg = TrackerConfig(max_coast=5)
    gap = dets[:30] + [None] * 3 + dets[33:45] + [None] * 10 + dets[55:]
    steps = track(gap, cfg, smooth=True)
    assert all(s.tracked and not s.detected for s in steps[30:33])
    assert np.hypot(*(steps[31].obb[:2] - truth[31, :2])) < 0.03  # the smoothed gap follows the truth
    assert all(s.tracked for s in steps[45:50]) and not any(s.tracked for s in steps[50:55])
    assert steps[55].tracked and steps[55].track_id != steps[44].track_id  # a new track after the loss


def test_outliers_are_gated_and_a_wrong_track_is_replaced():
    truth = _truth(80)
    dets = _noisy(truth, np.random.default_rng(2), miss=0.0)
    far = np.array([0.1, 0.9, 0.05, 0.05, 0.0])
    dets[40] = far
    steps = track(dets)
    assert not steps[40].detected and steps[40].tracked
    assert np.hypot(*(steps[40].obb[:2] - truth[40, :2])) < 0.05
    # A track started on an outlier gives way to the real object after `reinit_after` frames.
    tr = OBBTracker(TrackerConfig(reinit_after=3))
    tr.step(far)
    out = [tr.step(d) for d in dets[1:8]]
    assert np.hypot(*(out[-1].obb[:2] - truth[7, :2])) < 0.05


def test_box_angle_is_continuous_across_the_half_turn():
    """A box turning steadily through +-90 degrees (where the stored angle wraps) is tracked smoothly."""
    n = 60
    ang = np.linspace(1.2, 2.0, n)  # crosses pi/2
    dets = [np.array([0.5, 0.5, 0.2, 0.08, obb_ops.wrap_angle(a)]) for a in ang]
    steps = track(dets)
    err = [abs(float(obb_ops.wrap_angle(s.obb[4] - a))) for s, a in zip(steps, ang, strict=True)]
    assert max(err) < math.radians(5)
    # Sides stay (long, short): no spurious swap at the wrap.
    assert all(s.obb[2] > s.obb[3] for s in steps)


def test_obb_from_pixels_matches_an_ellipse():
    size = 128
    rows, cols = np.mgrid[0:size, 0:size]
    a, b, theta = 20.0, 8.0, math.radians(30)
    x, y = cols + 0.5 - 64.0, -(rows + 0.5 - 64.0)  # y up for the counter-clockwise angle
    u = x * math.cos(theta) + y * math.sin(theta)
    v = -x * math.sin(theta) + y * math.cos(theta)
    mask = (u / a) ** 2 + (v / b) ** 2 <= 1
    box = obb_ops.from_pixels(rows[mask], cols[mask], size)
    np.testing.assert_allclose(box[:2], [0.5, 0.5], atol=1e-3)
    np.testing.assert_allclose(box[2:4] * size, [2 * a, 2 * b], rtol=0.05)
    assert abs(box[4] - theta) < math.radians(1)


def test_hits_count_the_detections_a_track_has_taken():
    """A track's `hits` grow with its detections only (a coasting frame adds none): the annotator
    waits for a few before it trusts a new target track (annotate.AnnotatorConfig.confirm_hits)."""
    box = np.array([0.5, 0.5, 0.1, 0.1, 0.0])
    steps = track([box, box, None, box, None, None])
    assert [s.hits for s in steps] == [1, 2, 2, 3, 3, 3]
