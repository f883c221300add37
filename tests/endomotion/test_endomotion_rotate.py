"""Viewpoint augmentation: exact round trips, and a rotated frame is what a rolled camera sees."""

import math

import numpy as np
import pytest

from lerobot_endowam.endomotion import obb as obb_ops
from lerobot_endowam.endomotion.annotate import Annotator, AnnotatorConfig, procedure_args
from lerobot_endowam.endomotion.detect import DetectorNoise
from lerobot_endowam.endomotion.labels import LabelRule, command, label_frames
from lerobot_endowam.endomotion.rotate import roll_angles, rotate_frames, rotate_obbs
from lerobot_env_endoscope.env import EndoscopeEnv

ANGLES = roll_angles(8)


def random_obbs(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return np.stack(
        [
            rng.uniform(0.2, 0.8, n),
            rng.uniform(0.2, 0.8, n),
            rng.uniform(0.02, 0.4, n),
            rng.uniform(0.02, 0.4, n),
            rng.uniform(-math.pi / 2, math.pi / 2, n),
        ],
        axis=1,
    )


def same_box(a, b, atol=1e-12):
    np.testing.assert_allclose(a[..., :4], b[..., :4], atol=atol)
    np.testing.assert_allclose(obb_ops.wrap_angle(a[..., 4] - b[..., 4] + 1e-9) - 1e-9, 0.0, atol=atol)


@pytest.mark.parametrize("angle", ANGLES)
def test_obb_and_label_round_trip_is_exact(angle):
    obbs = random_obbs()
    back = rotate_obbs(rotate_obbs(obbs, angle), -angle)
    same_box(back, obbs)
    # Labels re-derived from the boxes rotated there and back are the original labels.
    n = len(obbs)
    rule = LabelRule.for_task("ureteroscopy")
    args = (np.full(n, 50.0), np.full(n, 50.0), np.ones(n, bool), np.zeros(n))
    orig = label_frames(["target"] * n, obbs, *args, rule)
    again = label_frames(["target"] * n, back, *args, rule)
    np.testing.assert_array_equal(orig.bins, again.bins)
    np.testing.assert_allclose(orig.action, again.action, atol=1e-6)


def test_rotation_composes_and_keeps_the_box_size():
    obbs = random_obbs()
    same_box(rotate_obbs(rotate_obbs(obbs, 45.0), 90.0), rotate_obbs(obbs, 135.0), atol=1e-12)
    same_box(rotate_obbs(obbs, 360.0), obbs)
    assert np.allclose(rotate_obbs(obbs, 45.0)[:, 2:4], obbs[:, 2:4])


def test_frame_rotation_by_quarter_turns_is_exact_and_clockwise():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 16, 16, 3), dtype=np.uint8)
    np.testing.assert_array_equal(rotate_frames(rotate_frames(frames, 90.0), 270.0), frames)
    # Clockwise: the top-left pixel goes to the top-right.
    marked = np.zeros((1, 16, 16, 3), np.uint8)
    marked[0, 0, 0] = 255
    assert rotate_frames(marked, 90.0)[0, 0, 15, 0] == 255
    # 45-degree steps resample: two of them equal a quarter turn except for interpolation blur.
    smooth = np.repeat(np.repeat(rng.integers(0, 256, (1, 4, 4, 3), dtype=np.uint8), 8, axis=1), 8, axis=2)
    twice = rotate_frames(rotate_frames(smooth, 45.0), 45.0).astype(int)
    inside = np.hypot(*np.mgrid[-15.5:16:1, -15.5:16:1]) < 12
    assert np.mean(np.abs(twice - rotate_frames(smooth, 90.0).astype(int))[0][inside]) < 12


def _labels(env, ann, bend):
    return command(
        ann.kind, ann.obb, ann.depth_mm, ann.near_mm, ann.tracked, bend, LabelRule.for_task(env.task)
    )


@pytest.mark.parametrize("task,seed", [("ureteroscopy", 3), ("esophagoscopy", 4), ("ercp", 5)])
def test_rotated_frame_labels_equal_the_labels_of_the_rolled_env(task, seed):
    """Annotate the env at roll 0, rotate by k*45 and re-derive the labels; compare with annotating
    the env whose camera is rolled by the same angle (same seed: same lumen and pose), along a
    straight insertion (bending 0, so rolling the shaft only rolls the camera)."""
    noise_free = AnnotatorConfig(noise=DetectorNoise.off())
    envs = {a: EndoscopeEnv(task, image_size=96, roll_offset_deg=a) for a in (0.0, 45.0, 90.0, 135.0, 270.0)}
    size = procedure_args(task)["target_size_mm"]  # no branch track: the test compares target and lumen boxes
    anns = {a: Annotator(96, np.random.default_rng(0), noise_free, target_size_mm=size) for a in envs}
    frames = {}
    for env in envs.values():
        env.reset(seed=seed)
    compared = 0
    for step in range(12):
        out = {}
        for a, env in envs.items():
            seg, depth = env.scene.render_annotations()
            out[a] = anns[a].update(seg, depth)
            frames[a] = env.render().copy()
        base = out[0.0]
        for a in envs:
            if a == 0.0:
                continue
            rolled = out[a]
            assert rolled.kind == base.kind
            rotated_box = rotate_obbs(base.obb, a)
            # The box of the rolled view is the rotated box (up to the pixel grid).
            assert np.hypot(*(rotated_box[:2] - rolled.obb[:2])) < 0.02, (step, a)
            mine = command(
                base.kind,
                rotated_box,
                base.depth_mm,
                base.near_mm,
                base.tracked,
                0.0,
                LabelRule.for_task(task),
            )
            theirs = _labels(envs[a], rolled, 0.0)
            np.testing.assert_allclose(mine, theirs, atol=0.15)
            compared += 1
            # And the pixels: the rotated frame is the rolled camera's frame (lens debris and smear,
            # which live in image space, aside), clockwise as steering.py says.
            diff = np.abs(rotate_frames(frames[0.0][None], a)[0].astype(int) - frames[a].astype(int)).mean()
            wrong = np.abs(rotate_frames(frames[0.0][None], -a)[0].astype(int) - frames[a].astype(int)).mean()
            assert diff < 6 and diff < wrong, (step, a, diff, wrong)
        ended = [env.step(np.array([0.5, 0.0, 0.0], np.float32))[2] for env in envs.values()]
        if any(ended):  # straight insertion meets the wall in a curved lumen
            assert all(ended)  # ... in every roll alike
            break
    for env in envs.values():
        env.close()
    assert compared >= 6 * 4
