"""`lumen_servo`: the detector (`policies/lumen_detector.py`) and steering signs on synthetic images, and
LeRobot's policy plumbing."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot.configs import PreTrainedConfig  # noqa: E402
from lerobot.envs.factory import make_env, make_env_config  # noqa: E402
from lerobot.envs.utils import NEW_ROLLOUT_OPTION, preprocess_observation  # noqa: E402
from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors  # noqa: E402

import lerobot_policy_endowam  # noqa: E402,F401
from lerobot_endowam.policies.lumen_detector import detect  # noqa: E402
from lerobot_endowam.policies.lumen_servo.configuration_lumen_servo import LumenServoConfig  # noqa: E402
from lerobot_endowam.policies.lumen_servo.modeling_lumen_servo import LumenServoPolicy  # noqa: E402
from lerobot_env_endoscope.optics import fov_mask  # noqa: E402

SIZE = 128
MUCOSA = (0.80, 0.47, 0.42)  # pink
STONE = (0.82, 0.70, 0.32)  # yellowish
BUBBLE = (0.92, 0.90, 0.90)  # near-white


def synthetic(
    blobs: list[tuple[float, float, float, tuple[float, float, float]]], seed: int = 0
) -> torch.Tensor:
    """(1, 3, H, W) image in [0, 1]: textured pink mucosa with disc `blobs` (dx, dy, radius, rgb) in
    normalised coordinates (x right, y up, half image height = 1), through the env's FOV mask."""
    rng = np.random.default_rng(seed)
    c = (SIZE - 1) / 2.0
    yy, xx = np.mgrid[0:SIZE, 0:SIZE]
    nx, ny = (xx - c) / (SIZE / 2), -(yy - c) / (SIZE / 2)
    img = np.array(MUCOSA)[None, None, :] * (1.0 + 0.05 * rng.standard_normal((SIZE, SIZE, 1)))
    for dx, dy, rad, rgb in blobs:
        inside = (nx - dx) ** 2 + (ny - dy) ** 2 <= rad**2
        img[inside] = rgb
    img = np.clip(img, 0, 1) * fov_mask(SIZE)
    return torch.from_numpy(img.astype(np.float32)).permute(2, 0, 1)[None]


def dark(dx: float, dy: float, rad: float = 0.12) -> tuple:
    return (dx, dy, rad, (0.04, 0.02, 0.02))


@pytest.fixture(scope="module")
def policy() -> LumenServoPolicy:
    cfg = make_env_config("endoscope", image_size=SIZE)
    pcfg = LumenServoConfig(device="cpu")
    pol = make_policy(pcfg, env_cfg=cfg)
    assert isinstance(pol, LumenServoPolicy)
    return pol


def act(policy: LumenServoPolicy, img: torch.Tensor) -> np.ndarray:
    return policy.select_action({"observation.images.endoscope": img}).numpy()


# Expected signs from steering.py's conventions: roll = -alpha / step, alpha = the offset's
# clockwise angle from "up" folded into [-90, 90] (the bending axis either way), so a region
# upper-right (alpha in (0, 90)) or lower-left needs negative roll, upper-left or lower-right
# positive roll; bending follows dy (positive bending tilts the view up).
@pytest.mark.parametrize(
    "dx,dy,roll_sign,bend_sign",
    [
        (0.35, 0.30, -1, +1),  # upper right
        (-0.35, 0.30, +1, +1),  # upper left
        (0.35, -0.30, +1, -1),  # lower right
        (-0.35, -0.30, -1, -1),  # lower left
        (0.0, 0.45, 0, +1),  # straight up: on the bending axis already
        (0.0, -0.45, 0, -1),  # straight down
    ],
)
def test_dark_blob_steering_signs(policy, dx, dy, roll_sign, bend_sign):
    img = synthetic([dark(dx, dy)])
    det = detect(img, policy.config)
    assert bool(det.lumen_visible[0]) and not bool(det.target_visible[0])
    np.testing.assert_allclose(det.lumen_xy[0].numpy(), [dx, dy], atol=0.04)
    ins, roll, bend = act(policy, img)[0]
    if roll_sign == 0:
        assert abs(roll) < 0.1
    else:
        assert np.sign(roll) == roll_sign and abs(roll) > 0.5
    assert np.sign(bend) == bend_sign
    assert ins == pytest.approx(0.0)  # off-centre (r > 0.3): turn before advancing


def test_centred_lumen_advances(policy):
    ins, roll, bend = act(policy, synthetic([dark(0.0, 0.0)]))[0]
    assert ins > 0.8 and abs(roll) < 1e-6 and abs(bend) < 0.2


def test_target_blob_wins_over_lumen_and_bubbles_are_ignored(policy):
    # Lumen lower-left, a yellowish stone upper-right, a white bubble on the left.
    img = synthetic([dark(-0.4, -0.3), (0.35, 0.3, 0.12, STONE), (-0.4, 0.35, 0.15, BUBBLE)])
    det = detect(img, policy.config)
    assert bool(det.target_visible[0])
    np.testing.assert_allclose(det.target_xy[0].numpy(), [0.35, 0.3], atol=0.06)
    ins, roll, bend = act(policy, img)[0]
    assert roll < 0 and bend > 0  # toward the stone (upper right), not the lumen (lower left)
    # The bubble alone is not a target.
    det = detect(synthetic([dark(-0.4, -0.3), (-0.4, 0.35, 0.15, BUBBLE)]), policy.config)
    assert not bool(det.target_visible[0])


def test_close_target_holds_or_retracts(policy):
    big = synthetic([(0.0, 0.0, 0.4, STONE)])
    ins, _, _ = act(policy, big)[0]
    assert ins == 0.0  # apparent radius >= target_hold_radius: keep centred, stop advancing
    huge = synthetic([(0.0, 0.0, 0.65, STONE)])
    ins, _, _ = act(policy, huge)[0]
    assert ins == -1.0  # bigger than close_radius: back off


def test_no_lumen_no_target_retracts(policy):
    ins, roll, bend = act(policy, synthetic([]))[0]
    assert ins == pytest.approx(-policy.config.lost_retract) and roll == 0.0 and bend == 0.0


def test_batched_and_deterministic(policy):
    imgs = torch.cat([synthetic([dark(0.3, 0.2)]), synthetic([dark(-0.2, -0.4)], seed=1), synthetic([])])
    a = act(policy, imgs)
    b = act(policy, imgs.clone())
    np.testing.assert_array_equal(a, b)
    for i in range(3):
        np.testing.assert_array_equal(a[i], act(policy, imgs[i : i + 1])[0])
    assert a.shape == (3, 3) and a.dtype == np.float32 and np.all(np.abs(a) <= 1.0)


# ----------------------------------------------------------------------------- LeRobot plumbing
def test_registered_and_resolved_by_name():
    assert PreTrainedConfig.get_choice_class("lumen_servo") is LumenServoConfig
    assert get_policy_class("lumen_servo") is LumenServoPolicy
    assert LumenServoPolicy.name == "lumen_servo"


def test_make_policy_without_checkpoint_or_dataset_runs_on_env_batch(policy):
    assert policy.config.output_features["action"].shape == (3,)
    assert "observation.images.endoscope" in policy.config.input_features
    assert sum(p.numel() for p in policy.parameters()) == 0
    pre, post = make_pre_post_processors(policy.config)
    cfg = make_env_config("endoscope", task="esophagoscopy", image_size=SIZE)
    vec = make_env(cfg, n_envs=2)["endoscope"][0]
    try:
        obs, _ = vec.reset(seed=[1000, 1001], options={NEW_ROLLOUT_OPTION: True})
        batch = preprocess_observation(obs)
        batch["task"] = list(vec.call("task_description"))
        policy.reset()
        action = post(policy.select_action(pre(batch)))
        assert tuple(action.shape) == (2, 3) and bool((action.abs() <= 1).all())
        vec.step(action.numpy())
        chunk = policy.predict_action_chunk(pre(batch))
        assert tuple(chunk.shape) == (2, 1, 3)
        # The diagnostic loss is the L1 gap to the given actions: 0 to its own, the offset to shifted ones.
        loss, out = policy.forward({**pre(batch), "action": chunk[:, 0]})
        assert loss.ndim == 0 and float(loss) == 0.0 and out["l1_to_actions"] == 0.0
        loss, out = policy.forward({**pre(batch), "action": chunk[:, 0] + 0.5})
        assert float(loss) == pytest.approx(0.5) and out["l1_to_actions"] == pytest.approx(0.5)
    finally:
        vec.close()


def test_save_and_load_round_trip(policy, tmp_path):
    policy.config.target_chroma_dist = 0.09
    try:
        policy.save_pretrained(tmp_path)
        loaded = LumenServoPolicy.from_pretrained(tmp_path)
    finally:
        policy.config.target_chroma_dist = 0.07
    assert isinstance(loaded, LumenServoPolicy)
    assert loaded.config.target_chroma_dist == pytest.approx(0.09)
    assert loaded.config.input_features.keys() == policy.config.input_features.keys()
    img = synthetic([dark(0.3, -0.2)])
    np.testing.assert_allclose(act(loaded, img), act(policy, img))


def test_config_validation():
    with pytest.raises(ValueError, match="dark_quantile"):
        LumenServoConfig(device="cpu", dark_quantile=0.7)
    with pytest.raises(ValueError, match="IDENTITY"):
        LumenServoConfig(device="cpu", normalization_mapping={"VISUAL": "MEAN_STD"})
    assert math.isclose(LumenServoConfig(device="cpu").get_optimizer_preset().lr, 0.0)


def test_not_trainable_says_so(policy):
    with pytest.raises(ValueError, match="no learnable weights"):
        policy.get_optim_params()
