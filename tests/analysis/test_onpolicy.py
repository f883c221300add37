"""endowam-analyze onpolicy: a policy's own rollouts, labelled by the annotator + rule that observe them."""

from __future__ import annotations

import json
import os
from types import SimpleNamespace

import numpy as np
import pytest
from endowam_fixtures import REPO

from lerobot_endowam.analysis import onpolicy
from lerobot_endowam.analysis import onpolicy as cli
from lerobot_endowam.endomotion.closed_loop import LiveRule, run_episode
from lerobot_env_endoscope.env import EndoscopeEnv
from lerobot_env_endoscope.steering import from_bins, to_bins


class RuleDriver:
    """The rule as the policy: its own annotator on the same frames, seeded like the observer's."""

    def __init__(self, env: EndoscopeEnv, seed: int) -> None:
        self.env, self.seed, self.live = env, seed, None

    def reset(self) -> None:
        self.live = None

    def __call__(self, obs: dict, task: str) -> np.ndarray:
        if self.live is None:
            self.live = LiveRule(self.env, self.seed)
        return from_bins(to_bins(self.live(obs), 5), 5)


def test_the_rule_as_the_policy_agrees_with_its_observer_and_is_not_perturbed():
    env = EndoscopeEnv("esophagoscopy")
    seed = 3001
    try:
        r = onpolicy.rollout(env, seed, RuleDriver(env, seed), 5)
        alone = run_episode(env, seed, discrete=True)
    finally:
        env.close()
    # The observer labels exactly the frames the driver saw, and observing changes nothing.
    assert (r.rule_bins == r.policy_bins).all()
    assert (r.outcome, len(r.phases)) == (alone["outcome"], alone["steps"])
    assert r.outcome == "success"
    # A success is Rules.hold_steps consecutive steps within reach and centred, the last one ending it.
    assert r.approach["longest_centred_run"] >= env.rules.hold_steps - 1
    assert r.approach["closest_mm"] < env.rules.reach_distance
    assert r.phases[-1] == 2 and r.phases[0] == 0


def test_oracle_axes_execute_the_rules_bins_and_still_record_the_policys():
    """A policy that only ever holds still, with the rule driving every axis, runs the rule's own
    episode; its recorded bins stay its own (hold), so the agreement shows what it would have done."""
    env = EndoscopeEnv("esophagoscopy")
    seed = 3001
    hold = lambda obs, task: np.zeros(3, dtype=np.float32)  # noqa: E731
    try:
        r = onpolicy.rollout(env, seed, hold, 5, oracle_axes=("insertion", "roll", "bending"))
        alone = run_episode(env, seed, discrete=True)
    finally:
        env.close()
    short = EndoscopeEnv("esophagoscopy", max_episode_steps=30)
    try:
        stuck = onpolicy.rollout(short, seed, hold, 5, oracle_axes=("roll", "bending"))
    finally:
        short.close()
    assert (r.outcome, len(r.phases)) == (alone["outcome"], alone["steps"]) == ("success", alone["steps"])
    assert (r.policy_bins == 2).all() and (r.rule_bins[:, 0] == 4).any()
    # Without the rule's insertion the tip never advances: it sees the entrance until the time runs out.
    assert stuck.outcome != "success" and (stuck.phases == 0).all()


@pytest.mark.parametrize("axes", [("yaw",), ("roll", "roll")])
def test_oracle_axes_are_named_once_from_the_three(axes):
    with pytest.raises(ValueError, match="at most once"):
        onpolicy.drive(lambda task: None, "x", 5, ("ercp",), 1, 3000, oracle_axes=axes)


def test_agreement_counts_exact_within_one_and_the_wrong_side_of_hold():
    rule = np.array([[2, 0, 4], [3, 2, 2]])
    policy = np.array([[2, 4, 3], [1, 2, 2]])
    a = onpolicy.agreement(rule, policy, 5)
    assert a["frames"] == 2
    assert a["insertion"] == {
        "exact": 0.5,
        "within_one": 0.5,
        "opposite": 0.5,
    }  # advance half vs retract half
    assert a["roll"] == {"exact": 0.5, "within_one": 0.5, "opposite": 0.5}  # full one way vs full the other
    assert a["bending"] == {"exact": 0.5, "within_one": 1.0, "opposite": 0.0}


def test_confusion_counts_each_step_at_the_rules_row_and_the_policys_column():
    rule = np.array([[2, 0, 4], [3, 2, 2], [2, 0, 4]])
    policy = np.array([[2, 4, 3], [1, 2, 2], [2, 4, 0]])
    c = onpolicy.confusion(rule, policy, 5)
    bend = np.array(c["bending"])
    assert bend.sum() == 3 and bend[4, 3] == 1 and bend[2, 2] == 1 and bend[4, 0] == 1
    assert np.array(c["roll"])[0, 4] == 2 and np.array(c["insertion"])[3, 1] == 1
    assert onpolicy.confusion(rule[:0], policy[:0], 5)["insertion"] == [[0] * 5] * 5
    with pytest.raises(ValueError, match=r"policy bins outside 0..4: \[0, 2, 3, 4, 5\]"):
        onpolicy.confusion(rule, np.where(policy == 1, 5, policy), 5)


def test_closest_approach_counts_reached_and_centred_steps():
    env = EndoscopeEnv("ercp")
    rules = env.rules
    env.close()
    d = np.array([30.0, 7.0, 3.0, 5.0, 6.0, 4.0, 9.0])
    off = np.array([0.1, 0.5, 0.2, 0.0, 0.1, 0.2, 0.0])  # step 3: behind the camera, not centred
    got = onpolicy.closest_approach(d, off, np.array([True, True, True, False, True, True, True]), rules)
    assert got == {
        "closest_mm": 3.0,
        "offset_at_closest": 0.2,
        "in_view_at_closest": True,
        "steps_reached": 5,
        "steps_centred": 3,
        "longest_centred_run": 2,
    }
    assert onpolicy.closest_approach(d[3:4], off[3:4], np.array([False]), rules)["offset_at_closest"] is None


@pytest.mark.parametrize("seed, episodes", [(1000, 8), (995, 10), (1999, 1)])
def test_protocol_seeds_are_refused(seed, episodes, tmp_path):
    with pytest.raises(ValueError, match="protocol"):
        onpolicy.check_dev_seeds(seed, episodes)
    with pytest.raises(SystemExit):
        cli.main(
            [
                "--checkpoint",
                str(REPO / "checkpoints/endowam_small"),
                "--out",
                str(tmp_path / "r.json"),
                "--seed",
                str(seed),
                "--episodes",
                str(episodes),
            ]
        )
    onpolicy.check_dev_seeds(995, 5)  # 995..999 are not the protocol's


def test_cli_reports_the_shipped_checkpoint(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)
    out = tmp_path / "report.json"
    assert (
        cli.main(
            [
                "--checkpoint",
                "checkpoints/endowam_small",
                "--out",
                str(out),
                "--tasks",
                "esophagoscopy",
                "--episodes",
                "1",
                "--seed",
                "3000",
                "--max-episode-steps",
                "25",
                "--no-progress",
            ]
        )
        == 0
    )
    rep = json.loads(out.read_text())
    assert (
        rep["checkpoint"] == "checkpoints/endowam_small" and rep["bins"] == 5 and rep["seeds"] == [3000, 3000]
    )
    assert rep["max_episode_steps"] == 25
    t = rep["per_task"]["esophagoscopy"]
    (ep,) = t["episodes_detail"]
    assert ep["steps"] <= 25 and (ep["steps"] == 25) == (ep["outcome"] == "timeout")
    assert (
        t["agreement"]["frames"] == ep["steps"] == sum(a["frames"] for a in t["agreement_by_phase"].values())
    )
    assert sum(t["outcomes"].values()) == 1 and t["outcomes"][ep["outcome"]] == 1
    conf = t["confusion_by_phase"]
    assert conf.keys() == t["agreement_by_phase"].keys()
    assert sum(sum(map(sum, c["bending"])) for c in conf.values()) == ep["steps"]
    md = out.with_suffix(".md").read_text()
    assert f"| esophagoscopy | 3000 | {ep['outcome']} |" in md
    assert "| esophagoscopy | entrance | 2 |" in md  # the bending confusion's hold row


def test_cli_reports_a_saved_pixel_probe(tmp_path):
    """A frame CNN saved by endowam-analyze pixel_probe --save-net is reported like a policy: one biased to
    full advance comes closer to the target in 6 steps than one biased to hold; a file that is no
    saved probe is a usage error."""
    from endowam_fixtures import save_biased_probe

    closest = {}
    for name, bins in (("advance", [4, 2, 2]), ("hold", [2, 2, 2])):
        probe = save_biased_probe(tmp_path / f"{name}.pt", bins, image_size=128)
        out = tmp_path / f"{name}.json"
        assert (
            cli.main(
                [
                    "--checkpoint",
                    str(probe),
                    "--out",
                    str(out),
                    "--tasks",
                    "ercp",
                    "--episodes",
                    "1",
                    "--max-episode-steps",
                    "6",
                    "--no-progress",
                ]
            )
            == 0
        )
        rep = json.loads(out.read_text())
        assert (
            os.path.samefile(rep["checkpoint"], probe) and rep["bins"] == 5
        )  # relative to here: no machine paths
        (ep,) = rep["per_task"]["ercp"]["episodes_detail"]
        assert ep["steps"] == 6
        closest[name] = ep["closest_mm"]
    assert closest["advance"] < closest["hold"] - 1.0, closest
    junk = tmp_path / "junk.pt"
    junk.write_text("no network")
    with pytest.raises(SystemExit):
        cli.main(["--checkpoint", str(junk), "--out", str(tmp_path / "j.json")])


def test_cli_refuses_a_folder_without_weights(tmp_path):
    with pytest.raises(SystemExit):
        cli.main(["--checkpoint", str(tmp_path), "--out", str(tmp_path / "r.json")])
    with pytest.raises(SystemExit):
        cli.main(["--checkpoint", str(REPO / "checkpoints/endowam_small"), "--out", str(tmp_path / "r.txt")])


def test_the_oracle_axes_and_the_rule_options_reach_the_rollouts_of_a_probe_and_of_a_policy(
    tmp_path, monkeypatch
):
    """The CLI hands --oracle-axes and the rule's options (--gains, --no-wall-stop) to `drive` for a
    saved probe and for a pretrained_model alike, and the report records them."""
    from endowam_fixtures import save_biased_probe

    from lerobot_endowam.policies import loading

    seen = []

    def drive(
        make_act, name, n_bins, tasks, episodes, seed, config, image_size, max_steps, progress, axes, options
    ):
        seen.append((axes, options))
        return {
            "checkpoint": name,
            "seeds": [seed, seed + episodes - 1],
            "per_task": {},
            "oracle_axes": list(axes),
        }

    class StandIn:  # a loaded pretrained_model: only its bins are read before driving
        def __init__(self, path):
            self.policy = SimpleNamespace(config=SimpleNamespace(n_bins=5))

    monkeypatch.setattr(onpolicy, "drive", drive)
    monkeypatch.setattr(loading, "PolicyDriver", StandIn)
    probe = save_biased_probe(tmp_path / "p.pt", [2, 2, 2], image_size=128)
    weights = tmp_path / "policy"
    weights.mkdir()
    (weights / "model.safetensors").write_bytes(b"stand-in")
    for ckpt in (probe, weights):
        assert (
            cli.main(
                [
                    "--checkpoint",
                    str(ckpt),
                    "--out",
                    str(tmp_path / "r.json"),
                    "--oracle-axes",
                    "roll",
                    "bending",
                    "--gains",
                    "0.5",
                    "0.25",
                    "--no-wall-stop",
                    "--no-progress",
                ]
            )
            == 0
        )
        assert seen[-1] == (("roll", "bending"), {"roll_gain": 0.5, "bend_gain": 0.25, "wall_stop": False})
    assert len(seen) == 2


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--gains", "0", "1"], "roll_gain and bend_gain must be in (0, 1]"),
        (["--oracle-axes", "roll", "roll"], "at most once"),
    ],
)
def test_bad_oracle_axes_and_gains_are_usage_errors_before_any_rollout(argv, message, tmp_path, capsys):
    from endowam_fixtures import save_biased_probe

    probe = save_biased_probe(tmp_path / "p.pt", [2, 2, 2], image_size=128)
    with pytest.raises(SystemExit) as e:
        cli.main(["--checkpoint", str(probe), "--out", str(tmp_path / "r.json"), *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()
