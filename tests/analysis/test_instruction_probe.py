"""endowam-analyze instruction_probe: the counterfactual-instruction table and its guards."""

import pytest

from lerobot_endowam.analysis import instruction_probe as ip
from lerobot_endowam.analysis.instruction_probe import main
from lerobot_endowam.benchmark.catalog import PolicySpec


def _rec(seed, target, told, tubes, success=False):
    return {
        "task": "ureteroscopy",
        "seed": seed,
        "target": target,
        "instruction_target": told,
        "tubes": tubes,
        "is_success": success,
        "outcome": "success" if success else "lumen_loss",
    }


def _policy_that_goes_to(choose):
    """Outcome-log records of a policy on seeds 3000-3002 (stone in lower, middle, upper) that enters
    `choose(told, target)` (None: no calyx)."""
    targets = {3000: "lower", 3001: "middle", 3002: "upper"}
    out = {}
    for told in ip.CALYCES:
        rows = []
        for seed, target in targets.items():
            calyx = choose(told, target)
            rows.append(_rec(seed, target, told, ["main"] + ([calyx] if calyx else []), calyx == target))
        out[told] = rows
    return out


def test_a_policy_that_follows_its_instruction_scores_every_episode():
    res = ip.tabulate(_policy_that_goes_to(lambda told, target: told))
    assert res["followed_all"] == res["episodes_all"] == 9
    for told, row in res["told"].items():
        assert row["followed"] == 3 and row["entered"][told] == 3 and row["entered_stone_calyx"] == 1
        assert row["successes"] == 1  # only where it was told the stone's calyx
    assert res["lumens"]["only_the_told_calyx"] == 3 and sum(res["lumens"].values()) == 3


def test_a_policy_that_ignores_its_instruction_is_caught():
    res = ip.tabulate(_policy_that_goes_to(lambda told, target: target))  # always the stone's calyx
    assert res["followed_all"] == 3  # only where the told calyx happens to be the stone's
    assert all(row["entered_stone_calyx"] == 3 for row in res["told"].values())
    assert res["lumens"]["same_calyx_whatever_told"] == 3 and sum(res["lumens"].values()) == 3
    assert ip.tabulate(_policy_that_goes_to(lambda told, target: None))["lumens"]["no_calyx_ever"] == 3
    assert res["by_drawn_target"]["lower"]["upper"] == {"upper": 0, "middle": 0, "lower": 1, "none": 0}


def test_lumens_that_enter_one_calyx_under_two_instructions_are_told_from_followers():
    """Entering only the told calyx (no calyx otherwise) is following; the same calyx under two
    instructions is not, even if it never enters a calyx under the third."""

    def choose(told, target):  # seed 3000 (stone lower): told upper -> none, others -> lower; 3001: told only
        if target == "lower":
            return None if told == "upper" else "lower"
        if target == "middle":
            return told if told != "lower" else None
        return {"upper": "middle", "middle": "lower", "lower": "upper"}[told]  # stone upper: each wrong

    res = ip.tabulate(_policy_that_goes_to(choose))
    assert res["lumens"] == {
        "same_calyx_whatever_told": 0,
        "one_calyx_under_two_instructions": 1,
        "only_the_told_calyx": 1,
        "other": 1,
        "no_calyx_ever": 0,
    }
    assert "1 enter one calyx under two of the instructions" in ip.markdown(res, "t")


def test_the_last_calyx_entered_counts_and_no_calyx_is_its_own_column():
    assert ip.entered(_rec(1, "lower", "lower", ["main", "middle", "main", "lower"])) == "lower"
    assert ip.entered(_rec(1, "lower", "lower", ["main"])) == ip.NONE
    res = ip.tabulate(_policy_that_goes_to(lambda told, target: None))
    assert all(row["entered"][ip.NONE] == 3 and row["followed"] == 0 for row in res["told"].values())
    md = ip.markdown(res, "t")
    assert "| upper | 0 | 0 | 0 | 3 | **0** of 3 |" in md


def test_mixed_runs_are_refused():
    runs = _policy_that_goes_to(lambda told, target: told)
    runs["lower"][0]["instruction_target"] = "upper"  # an episode of another run
    with pytest.raises(ValueError, match="told something else"):
        ip.tabulate(runs)
    runs = _policy_that_goes_to(lambda told, target: told)
    runs["middle"] = runs["middle"][:2]
    with pytest.raises(ValueError, match="different seeds"):
        ip.tabulate(runs)


def test_runs_of_other_lumens_or_seeds_are_refused():
    runs = _policy_that_goes_to(lambda told, target: told)
    runs["upper"][0]["target"] = "middle"  # seed 3000 drew lower in the other runs
    with pytest.raises(ValueError, match="not the same lumens"):
        ip.tabulate(runs)
    runs = _policy_that_goes_to(lambda told, target: told)
    with pytest.raises(ValueError, match="different seeds"):
        ip.tabulate(runs, seeds=[3000, 3001, 3002, 3003])
    runs["lower"][1]["seed"] = None
    with pytest.raises(ValueError, match="without a seed"):
        ip.tabulate(runs)


def test_a_work_folder_serves_one_probe(tmp_path):
    stamp = {"policy": "a", "episodes": 4, "seed": 3000, "batch_size": 2}
    ip.claim_work_dir(tmp_path / "w", stamp)
    ip.claim_work_dir(tmp_path / "w", stamp)  # the same probe resumes there
    with pytest.raises(ValueError, match="holds the runs of another probe"):
        ip.claim_work_dir(tmp_path / "w", {**stamp, "policy": "b"})


def test_each_run_tells_its_calyx_to_lerobot_eval_on_dev_seeds(tmp_path):
    runs = ip.probe_runs(tmp_path, episodes=4, seed=3000, batch_size=2)
    jobs = ip.probe_jobs(
        runs, PolicySpec("probe", "servo", None, "lumen_servo", "baseline"), None, "cpu", tmp_path
    )
    for calyx, job in zip(ip.CALYCES, jobs, strict=True):
        assert f"--env.instruction_target={calyx}" in job.cmd and "--seed=3000" in job.cmd
        assert "--env.task=ureteroscopy" in job.cmd and "--eval.n_episodes=4" in job.cmd
    assert len({job.log for job in jobs}) == 3  # one log each, none overwritten
    with pytest.raises(ValueError, match="evaluation protocol"):
        ip.probe_runs(tmp_path, episodes=4, seed=1000, batch_size=2)


def test_cli_refuses_protocol_seeds_before_running_anything(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(
            [
                "--policy-type",
                "lumen_servo",
                "--seed",
                "1990",
                "--episodes",
                "20",
                "--out",
                str(tmp_path / "x.json"),
                "--work-dir",
                str(tmp_path / "w"),
            ]
        )
    assert "evaluation protocol" in capsys.readouterr().err
    assert not (tmp_path / "w").exists() and not (tmp_path / "x.json").exists()
    with pytest.raises(SystemExit):
        main(["--checkpoint", str(tmp_path), "--out", str(tmp_path / "x.json")])
    assert "no model.safetensors" in capsys.readouterr().err


def test_policy_options_reach_every_run_and_only_it(tmp_path):
    spec = PolicySpec("probe", "servo", None, "lumen_servo", "baseline")
    runs = ip.probe_runs(tmp_path, episodes=4, seed=3000, batch_size=2, policy_options=("use_amp=false",))
    for job in ip.probe_jobs(runs, spec, None, "cpu", tmp_path):
        assert job.cmd.count("--policy.use_amp=false") == 1
    plain = ip.probe_jobs(
        ip.probe_runs(tmp_path, episodes=4, seed=3000, batch_size=2), spec, None, "cpu", tmp_path
    )
    assert not any(a.startswith("--policy.use_amp") for job in plain for a in job.cmd)


def test_cli_refuses_a_malformed_or_reserved_policy_option_before_running_anything(tmp_path, capsys):
    for bad, says in (
        ("use_amp", "KEY=VALUE"),
        ("=false", "KEY=VALUE"),
        ("use_amp=", "KEY=VALUE"),
        ("device=cuda", "set by this command"),
    ):
        with pytest.raises(SystemExit):
            main(
                [
                    "--policy-type",
                    "lumen_servo",
                    "--policy-option",
                    bad,
                    "--out",
                    str(tmp_path / "x.json"),
                    "--work-dir",
                    str(tmp_path / "w"),
                ]
            )
        assert says in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_a_probe_with_other_policy_options_does_not_reuse_the_folder(tmp_path, capsys):
    work = tmp_path / "w"
    ip.claim_work_dir(work, {"policy": "lumen_servo", "episodes": 32, "seed": 3000, "batch_size": 8})
    with pytest.raises(SystemExit):
        main(
            [
                "--policy-type",
                "lumen_servo",
                "--policy-option",
                "use_amp=false",
                "--out",
                str(tmp_path / "x.json"),
                "--work-dir",
                str(work),
            ]
        )
    assert "holds the runs of another probe" in capsys.readouterr().err


def test_the_record_says_whether_this_cpu_emulates_bfloat16(monkeypatch):
    """Outcomes of the same seeds differ between CPUs (their kernels round differently), and
    bfloat16 autocast is emulated on some: the probe's record names which kind of CPU it ran on."""
    from lerobot_endowam.benchmark import runner
    from lerobot_endowam.policies.endowam import modeling_endowam

    for native, says in ((True, "CPU capability"), (False, "no bfloat16 arithmetic (torch emulates it)")):
        monkeypatch.setattr(modeling_endowam, "cpu_has_bfloat16", lambda native=native: native)
        text = runner.cpu_description()
        assert says in text and runner.cpu_name() in text and "torch CPU capability" in text
        assert ("no bfloat16" in text) != native
    result = ip.tabulate({c: [] for c in ip.CALYCES}, seeds=None)
    result.update(
        seeds=[3000, 3031],
        drawn_targets={},
        machine="AMD EPYC, 2 CPU cores",
        policy_options=["use_amp=false"],
    )
    md = ip.markdown(result, "t")
    assert md.count("Run on AMD EPYC, 2 CPU cores.") == 1 and "run with use_amp=false" in md
