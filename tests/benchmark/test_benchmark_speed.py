"""Table 4's measurement: parameters and control rate of a policy driving the real endoscope env,
the same code for a weightless baseline built from its config and a saved EndoWAM checkpoint."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from endowam_fixtures import small_config  # noqa: E402
from lerobot.policies.factory import make_pre_post_processors  # noqa: E402

from lerobot_endowam.benchmark.policy_speed import policy_speed  # noqa: E402
from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy  # noqa: E402

SIZE = 64
KEYS = {"params", "trainable_params", "actions_per_s", "inference_ms", "device", "threads"}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def endowam_dir(tmp_path_factory) -> tuple[Path, int]:
    """A random-weight small EndoWAM saved as lerobot-train saves it, and its parameter count."""
    out = tmp_path_factory.mktemp("endowam_speed")
    cfg = small_config(SIZE)
    policy = EndoWAMPolicy(cfg)
    policy.save_pretrained(out)
    for processor in make_pre_post_processors(cfg):
        processor.save_pretrained(out)
    return out, sum(p.numel() for p in policy.parameters())


def _check_rates(r: dict, steps: int) -> None:
    assert set(r) >= KEYS
    assert r["device"] == "cpu" and r["threads"] == torch.get_num_threads() == 1
    assert math.isfinite(r["actions_per_s"]) and r["actions_per_s"] > 0
    assert math.isfinite(r["inference_ms"]) and r["inference_ms"] > 0
    assert r["steps"] == steps and 1 <= r["inferences"] <= steps


def test_lumen_servo_from_its_config():
    r = policy_speed("lumen_servo", None, steps=12, warmup=2, image_size=SIZE)
    _check_rates(r, 12)
    assert r["params"] == r["trainable_params"] == 0
    assert r["inferences"] == 12  # no chunks: every call computes its action


def test_rounds_report_the_fastest_window():
    r = policy_speed("lumen_servo", None, steps=12, warmup=2, image_size=SIZE, rounds=3)
    _check_rates(r, 12)
    assert len(r["rounds_actions_per_s"]) == 3
    assert round(r["actions_per_s"], 1) == max(r["rounds_actions_per_s"])


def test_saved_endowam(endowam_dir):
    path, n_params = endowam_dir
    r = policy_speed("endowam", path, task="ercp", steps=16, warmup=4, image_size=SIZE)
    _check_rates(r, 16)
    assert r["params"] == n_params > 0 and r["trainable_params"] == n_params
    # Chunks of n_action_steps=4 from a chunk boundary; an episode end would add a chunk.
    assert r["inferences"] >= 16 // 4
    # The rate is of executed actions: more than one per inference-time.
    assert r["actions_per_s"] > 1e3 / r["inference_ms"]


def test_bad_input_fails_clearly(endowam_dir, tmp_path):
    path, _ = endowam_dir
    with pytest.raises(ValueError, match="Unknown policy type 'endowan'.*endowam"):
        policy_speed("endowan", None)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        policy_speed("endowam", tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="no config.json"):
        policy_speed("endowam", tmp_path)
    with pytest.raises(ValueError, match="holds a 'endowam' policy, not 'lumen_servo'"):
        policy_speed("lumen_servo", path, image_size=SIZE)
    with pytest.raises(ValueError, match="Pass image_size=64"):
        policy_speed("endowam", path, image_size=128)
    with pytest.raises(ValueError, match="One procedure per measurement"):
        policy_speed("lumen_servo", None, task="ercp,ureteroscopy")
    with pytest.raises(ValueError, match="steps must be >= 1"):
        policy_speed("lumen_servo", None, steps=0)
