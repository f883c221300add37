"""The rule steering on a predicted region centre (endowam-analyze rule_closed_loop --map-policy)."""

from __future__ import annotations

import dataclasses
import functools
import json

import numpy as np
import pytest
from endowam_fixtures import save_tiny_endowam

from lerobot_endowam.analysis import rule_closed_loop as cli
from lerobot_endowam.analysis.rule_closed_loop import STEERED_KINDS, MapCentre, MapRule, load_map_policy
from lerobot_endowam.endomotion.annotate import AnnotatorConfig
from lerobot_endowam.endomotion.closed_loop import annotated_command, run_episode
from lerobot_env_endoscope.env import EndoscopeEnv


class FixedCentre:
    """A stand-in for a checkpoint's map: the annotated centre itself (perfect), or a fixed point."""

    def __init__(self, point=None) -> None:
        self.point, self.rule, self.calls = point, None, 0

    def __call__(self, obs: dict, task: str) -> np.ndarray:
        self.calls += 1
        assert isinstance(task, str) and task
        return np.asarray(self.point if self.point is not None else self.rule.last.obb[:2], dtype=np.float64)


def _map_rule(centre: FixedCentre):
    def make(env, seed, rule, config):
        live = MapRule(env, seed, rule, config, centre=centre)
        centre.rule = live
        return live

    return make


def test_a_perfect_map_drives_the_rules_own_episode():
    env = EndoscopeEnv("esophagoscopy")
    centre = FixedCentre()
    try:
        alone = run_episode(env, 3001, discrete=True)
        mapped = run_episode(env, 3001, discrete=True, live_rule=_map_rule(centre))
    finally:
        env.close()
    assert (mapped["outcome"], mapped["steps"]) == (alone["outcome"], alone["steps"])
    assert centre.calls > 0 and mapped["centre_errors"] and max(mapped["centre_errors"]) == 0.0
    assert "centre_errors" not in alone


def test_the_rule_steers_to_the_maps_centre_and_records_how_far_it_was_off():
    env = EndoscopeEnv("esophagoscopy")
    corner = (0.1, 0.9)  # bottom left in image fractions
    centre = FixedCentre(corner)
    try:
        obs, _ = env.reset(seed=3001)
        live = _map_rule(centre)(env, 3001, None, AnnotatorConfig())
        cmd = live(obs)
        a = live.last
    finally:
        env.close()
    assert a.tracked and a.kind in STEERED_KINDS
    moved = dataclasses.replace(a, obb=np.concatenate([corner, a.obb[2:]]).astype(a.obb.dtype))
    np.testing.assert_allclose(cmd, annotated_command(moved, obs, live.rule))
    assert not np.allclose(cmd, annotated_command(a, obs, live.rule))  # the corner changes the command
    assert live.errors == [pytest.approx(2.0 * float(np.linalg.norm(np.asarray(corner) - a.obb[:2])))]


def test_map_policy_needs_a_region_map_and_reads_the_env_frame(tmp_path):
    plain = save_tiny_endowam(tmp_path / "plain")
    with pytest.raises(ValueError, match="has no region map .* lambda_region_map > 0"):
        load_map_policy(plain)
    with pytest.raises(SystemExit):
        cli.main(["--map-policy", str(plain), "--episodes", "1", "--tasks", "ercp"])
    mapped = save_tiny_endowam(tmp_path / "mapped", lambda_region_map=1.0, use_state=True)
    centre = MapCentre(*load_map_policy(mapped))
    env = EndoscopeEnv("ercp", image_size=64)
    try:
        obs, _ = env.reset(seed=3000)
        c = centre(obs, env.task_description)
    finally:
        env.close()
    assert c.shape == (2,) and np.all((c > 0) & (c < 1))


def test_cli_reports_the_maps_centre_error(tmp_path, capsys, monkeypatch):
    """The CLI wires --map-policy through: one episode of a tiny random map, its errors summarised."""
    mapped = save_tiny_endowam(tmp_path / "mapped", lambda_region_map=1.0, use_state=True)
    import lerobot_endowam.endomotion.closed_loop as closed_loop

    real = closed_loop.evaluate
    monkeypatch.setattr(closed_loop, "evaluate", functools.partial(real, image_size=64))
    assert (
        cli.main(
            [
                "--map-policy",
                str(mapped),
                "--episodes",
                "1",
                "--tasks",
                "ercp",
                "--seed",
                "3000",
                "--detector-noise",
                "off",
            ]
        )
        == 0
    )
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1  # stdout carries the JSON line only
    out = json.loads(lines[0])
    assert out["map_policy"] == str(mapped) and out["episodes"] == 1
    assert out["centre_error_frames"] > 0 and 0 < out["centre_error_median"] <= out["centre_error_p90"]
