"""Endoscope-v1's canonical viewpoint: the start's roll relative to the anatomy stays within its
jitter, the protocol's offsets rotate it over 360 degrees, the calyces and the papilla lie around
the patient's axes; v0 keeps its random start roll."""

from __future__ import annotations

import dataclasses
import math

import gymnasium as gym
import numpy as np
import pytest

import lerobot_env_endoscope  # noqa: F401  (registers the gym ids)
from lerobot_env_endoscope.anatomy import azimuth_of
from lerobot_env_endoscope.config import EndoscopeEnvConfig
from lerobot_env_endoscope.env import EndoscopeEnv
from lerobot_env_endoscope.expert import run_episode
from lerobot_env_endoscope.procedures import (
    ANTERIOR,
    CALYX_AZIMUTH_JITTER_DEG,
    CANONICAL_UP_JITTER_DEG,
    MEDIAL,
    PAPILLA_AZIMUTH_JITTER_DEG,
)

DEV_SEEDS = range(3000, 3032)
PROTOCOL_SEEDS = range(1000, 1032)


def roll_from_anterior_deg(env: EndoscopeEnv) -> float:
    """The camera's roll about its view axis away from the patient's front (degrees, signed)."""
    _, frame = env.scope.tip_pose()
    fwd, up = frame[:, 2], frame[:, 1]
    a = np.asarray(ANTERIOR) - float(np.dot(ANTERIOR, fwd)) * fwd
    a /= np.linalg.norm(a)
    return math.degrees(math.atan2(float(np.cross(a, up) @ fwd), float(a @ up)))


def wrap(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def test_a_canonical_start_holds_the_view_up_towards_the_front_within_its_jitter():
    env = EndoscopeEnv(task="ureteroscopy", image_size=32, viewpoint="canonical", roll_offset_deg=0.0)
    rolls = []
    for seed in DEV_SEEDS:
        env.reset(seed=seed)
        rolls.append(roll_from_anterior_deg(env))
    assert max(abs(r) for r in rolls) <= CANONICAL_UP_JITTER_DEG + 0.5
    assert max(rolls) - min(rolls) > CANONICAL_UP_JITTER_DEG  # jittered, not one fixed roll


def test_a_v0_start_is_at_any_roll():
    env = EndoscopeEnv(task="ureteroscopy", image_size=32, roll_offset_deg=0.0)
    rolls = []
    for seed in DEV_SEEDS:
        env.reset(seed=seed)
        rolls.append(roll_from_anterior_deg(env))
    assert max(rolls) - min(rolls) > 270


def test_the_protocol_offsets_rotate_the_canonical_view_over_360_degrees():
    env = EndoscopeEnv(task="esophagoscopy", image_size=32, viewpoint="canonical")
    rolls = []
    for seed in PROTOCOL_SEEDS:
        env.reset(seed=seed)
        roll = roll_from_anterior_deg(env)
        assert abs(wrap(roll + env.roll_offset_deg)) <= CANONICAL_UP_JITTER_DEG + 0.5  # the offset, jittered
        rolls.append(roll % 360.0)
    gaps = np.diff(sorted(rolls + [min(rolls) + 360.0]))
    assert len(rolls) == 32 and gaps.max() < 360.0 / 32 + 2 * CANONICAL_UP_JITTER_DEG + 1.0


def test_the_calyces_lie_around_the_patients_front_and_the_papilla_on_the_medial_wall():
    for seed in DEV_SEEDS[:8]:
        uretero = EndoscopeEnv(task="ureteroscopy", image_size=32, viewpoint="canonical")
        uretero.reset(seed=seed)
        main = uretero.lumen.main
        for name, turn in (("upper", 0.0), ("middle", 90.0), ("lower", 180.0)):
            calyx = uretero.lumen.tubes[name]
            mouth = calyx.points[min(5, len(calyx.points) - 1)] - calyx.points[0]
            i = int(np.clip(np.searchsorted(main.s, calyx.parent_s), 0, len(main.s) - 1))
            radial = mouth - float(mouth @ main.tangent[i]) * main.tangent[i]
            az = math.degrees(math.atan2(radial @ main.binormal[i], radial @ main.normal[i]))
            front = math.degrees(azimuth_of(main, calyx.parent_s, ANTERIOR))
            assert abs(wrap(az - front - turn)) <= CALYX_AZIMUTH_JITTER_DEG + 10.0, (seed, name)
        ercp = EndoscopeEnv(task="ercp", image_size=32, viewpoint="canonical")
        ercp.reset(seed=seed)
        papilla = ercp.lumen.target
        p, i = (
            papilla.position,
            int(np.argmin(np.linalg.norm(ercp.lumen.main.points - papilla.position, axis=1))),
        )
        radial = p - ercp.lumen.main.points[i]
        radial -= float(radial @ ercp.lumen.main.tangent[i]) * ercp.lumen.main.tangent[i]
        medial = (
            np.asarray(MEDIAL)
            - float(np.dot(MEDIAL, ercp.lumen.main.tangent[i])) * ercp.lumen.main.tangent[i]
        )
        angle = math.degrees(
            math.acos(float(radial @ medial) / np.linalg.norm(radial) / np.linalg.norm(medial))
        )
        assert angle <= PAPILLA_AZIMUTH_JITTER_DEG + 10.0, seed


def test_v1_is_registered_with_the_canonical_viewpoint_and_the_config_picks_it():
    env = gym.make("lerobot_env_endoscope/Endoscope-v1", task="ercp", image_size=32)
    assert env.unwrapped.viewpoint == "canonical"
    env.close()
    assert EndoscopeEnvConfig(version="v1").gym_id == "lerobot_env_endoscope/Endoscope-v1"
    assert EndoscopeEnvConfig().gym_id == "lerobot_env_endoscope/Endoscope-v0"
    with pytest.raises(ValueError, match="--env.version: v0, v1"):
        EndoscopeEnvConfig(version="v2")
    with pytest.raises(ValueError, match="viewpoint must be one of random, canonical"):
        EndoscopeEnv(viewpoint="upright")


@pytest.mark.parametrize("task", ["ureteroscopy", "esophagoscopy", "ercp"])
def test_the_expert_solves_the_canonical_env_under_the_protocol(task):
    env = gym.make("lerobot_env_endoscope/Endoscope-v1", task=task, image_size=32).unwrapped
    results = [run_episode(env, seed)["is_success"] for seed in PROTOCOL_SEEDS[:6]]
    env.close()
    assert sum(results) >= 5, results


def test_a_v1_build_records_at_the_canonical_viewpoint_and_says_so_in_its_plan(tmp_path):
    from lerobot_endowam.endomotion import build

    v0 = build.BuildConfig(root=tmp_path / "d", repo_id="local/x", episodes_per_task=1, tasks=("ercp",))
    v1 = dataclasses.replace(v0, env_version="v1")
    assert "env_version" not in v0.plan()  # a v0 build's plan, and so its resume check, are unchanged
    assert v1.plan()["env_version"] == "v1"
    assert 'env_version: (none) -> "v1"' in build.plan_changes(v0.plan(), v1.plan())
    env = build._env("ercp", 32, "v1")
    env.reset(seed=0)
    assert env.viewpoint == "canonical" and env.roll_offset_deg == 0.0
    assert abs(roll_from_anterior_deg(env)) <= CANONICAL_UP_JITTER_DEG + 0.5
    assert build._env("ercp", 32).viewpoint == "random"
    with pytest.raises(ValueError, match="--env-version must be v0 or v1"):
        build.check(dataclasses.replace(v0, env_version="v2"))
