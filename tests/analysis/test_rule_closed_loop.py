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


class FadingDetector:
    """A pixel detector that finds the lumen in the middle of the first `seen` frames, then nothing."""

    name = "fading"
    needs_renders = False

    def __init__(self, seen: int) -> None:
        self.seen, self.frames = seen, 0

    def plan(self) -> dict:
        return {"name": self.name}

    def detect(self, view, branch):
        from lerobot_endowam.endomotion.detect import Detection, FrameDetections

        assert view.frames.shape[0] == 1 and view.seg is None and view.depth is None  # pixels only
        self.frames += 1
        lumen = Detection(np.array([0.5, 0.5, 0.2, 0.2, 0.0]), 0.0, 0) if self.frames <= self.seen else None
        return [FrameDetections(None, lumen)]


def test_a_detector_that_finds_nothing_makes_the_tracks_coast_then_lose_and_the_episode_ends():
    """One detection, then none: the lumen track coasts its max_coast frames, then is lost for good (the
    rule has nothing to steer by, never a guess), and the episode runs to its end without a crash."""
    from lerobot_endowam.analysis.rule_closed_loop import DetectorRule
    from lerobot_endowam.endomotion.kalman import TrackerConfig

    seen = []

    class Recorded(DetectorRule):
        def __call__(self, obs):
            cmd = super().__call__(obs)
            seen.append((self.last.tracked, self.last.detected, self.last.kind))
            return cmd

    env = EndoscopeEnv("ercp", image_size=64)
    try:
        r = run_episode(
            env, 3000, discrete=True, live_rule=functools.partial(Recorded, detector=FadingDetector(1))
        )
    finally:
        env.close()
    coast = TrackerConfig().max_coast
    assert r["outcome"] != "running" and r["steps"] == len(seen) > 1 + coast
    assert seen[0] == (True, True, "lumen")
    assert seen[1 : 1 + coast] == [(True, False, "lumen")] * coast
    assert set(seen[1 + coast :]) == {(False, False, "none")}
    assert (r["coasting_steps"], r["lost_steps"]) == (coast, len(seen) - 1 - coast)


def test_bad_detector_options_are_refused_before_any_episode(tmp_path, monkeypatch, capsys):
    import lerobot_endowam.endomotion.closed_loop as closed_loop

    notes = tmp_path / "notes.json"
    notes.write_text("mine")

    def never(*a, **k):
        raise AssertionError("an episode ran")

    monkeypatch.setattr(closed_loop, "evaluate", never)
    for argv, says in (
        (["--detector", "no-such"], "invalid choice"),
        (["--detector", "simulator"], "invalid choice"),  # reads the renders: not a pixel detector
        (["--detector", "lumen-pixel", "--detector-noise", "off"], "--detector-noise is the privileged"),
        (["--detector", "lumen-pixel", "--detector-model", "x"], "not read by the lumen-pixel"),
        (["--detector", "perception-net"], "needs --detector-model FILE"),
        (["--detector-model", "x"], "read by --detector grounding-dino or perception-net"),
        (["--out", str(tmp_path / "runs.txt")], "a .json file"),
        (["--out", str(notes)], "is not a JSON file of runs"),
    ):
        with pytest.raises(SystemExit) as e:
            cli.main([*argv, "--episodes", "1", "--tasks", "ercp"])
        assert e.value.code == 2 and says in capsys.readouterr().err, argv
    assert notes.read_text() == "mine"


def test_out_collects_the_runs_and_their_generated_table(tmp_path, capsys, monkeypatch):
    """--out: the privileged run and a lumen-pixel run of the same seed side by side, the table from the JSON."""
    import lerobot_endowam.endomotion.closed_loop as closed_loop
    from lerobot_endowam.endomotion.compare import closed_loop_table

    monkeypatch.setattr(closed_loop, "evaluate", functools.partial(closed_loop.evaluate, image_size=64))
    out = tmp_path / "closed_loop.json"
    common = ["--episodes", "1", "--tasks", "ercp", "--seed", "3000", "--out", str(out)]
    assert cli.main(["--detector", "lumen-pixel", *common]) == 0
    assert cli.main(common) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert json.loads(lines[0])["detector"] == "lumen-pixel" and len(lines) == 2
    runs = json.loads(out.read_text())
    assert list(runs) == ["lumen-pixel", "privileged"]
    assert runs["lumen-pixel"]["steered_by"]["name"] == "lumen-pixel" and runs["lumen-pixel"]["seeds"] == [
        3000,
        1,
    ]
    assert runs["privileged"]["steered_by"] == {"name": "privileged", "noise": "realistic"}
    ercp = runs["lumen-pixel"]["procedures"]["ercp"]
    assert ercp["episodes"] == 1 and sum(ercp["outcomes"].values()) == 1
    assert out.with_suffix(".md").read_text() == closed_loop_table(runs) + "\n"
    assert "| lumen-pixel | ercp | 3000-3000 |" in out.with_suffix(".md").read_text()
