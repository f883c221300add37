"""Every entry point validates its arguments before any work: argparse's usage error, exit code 2."""

from __future__ import annotations

import pytest

from lerobot_endowam.cli import endowam_benchmark as benchmark
from lerobot_endowam.cli import endowam_expert as expert
from lerobot_endowam.cli import endowam_speed as speed


@pytest.mark.parametrize(
    "main,argv,message",
    [
        (expert.main, ["--task", "ercp", "--seed", "-5"], "argument --seed: must be >= 0, got -5"),
        (expert.main, ["--task", "ercp", "--episodes", "0"], "argument --episodes: must be >= 1, got 0"),
        (
            expert.main,
            ["--task", "ercp", "--image-size", "16"],
            "argument --image-size: must be an image side in [32, 1024]",
        ),
        (
            speed.main,
            ["--env", "--sizes", "7"],
            "argument --sizes: must be an image side in [32, 1024] pixels, got 7",
        ),
        (speed.main, ["--env", "--env-steps", "0"], "argument --env-steps: must be >= 1, got 0"),
        (speed.main, ["--env", "--tasks", "colonoscopy"], "--tasks: unknown procedures ['colonoscopy']"),
        (speed.main, ["--env", "--train"], "--env and --train measure different things"),
        (benchmark.main, ["--speed-threads", "0"], "argument --speed-threads: must be >= 1, got 0"),
        # Refused before any job runs (a run with no trials or no job slot would record them as its protocol).
        (benchmark.main, ["--trials", "0"], "argument --trials: must be >= 1, got 0"),
        (benchmark.main, ["--zero-shot-trials", "-1"], "argument --zero-shot-trials: must be >= 1, got -1"),
        (benchmark.main, ["--jobs", "0"], "argument --jobs: must be >= 1, got 0"),
        (benchmark.main, ["--steps", "-3"], "argument --steps: must be >= 1, got -3"),
        (benchmark.main, ["--eval-batch-size", "0"], "argument --eval-batch-size: must be >= 1, got 0"),
    ],
)
def test_bad_argument_is_a_usage_error(main, argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may be written; a stray output folder would show here
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_rule_closed_loop_arguments(capsys):
    from lerobot_endowam.analysis import rule_closed_loop

    for argv, message in (
        (["--bins", "1"], "--bins: n_bins must be an int >= 2"),
        (["--tasks", "colonoscopy"], "invalid choice: 'colonoscopy'"),
        (["--episodes", "0"], "must be >= 1, got 0"),
        (["--gains", "0.5", "2"], "--gains 0.5 2.0: roll_gain and bend_gain must be in (0, 1]"),
    ):
        with pytest.raises(SystemExit) as e:
            rule_closed_loop.main(argv)
        assert e.value.code == 2 and message in capsys.readouterr().err


def test_expert_help_lists_the_real_shift_choices(capsys):
    """--shift's choices are the env's shifts and `none`; leaving it out is the nominal env, and the
    help says so (no `None` among the choices)."""
    from lerobot_env_endoscope.procedures import SHIFTS

    with pytest.raises(SystemExit) as e:
        expert.main(["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0
    assert "None" not in out
    assert "{" + ",".join(["none", *SHIFTS]) + "}" in out
    assert "default: none, the nominal env" in " ".join(out.split())
    with pytest.raises(SystemExit) as e:
        expert.main(["--task", "ercp", "--shift", "None"])
    assert e.value.code == 2 and "invalid choice: 'None'" in capsys.readouterr().err


def test_the_public_surface_is_a_few_commands_and_the_analysis_tools_behind_one():
    """[project.scripts] holds at most 8 commands, each an importable main; every analysis tool runs
    through `endowam-analyze NAME` and as `python -m lerobot_endowam.analysis.NAME` (a main of its own)."""
    import importlib
    import tomllib

    from endowam_fixtures import REPO

    from lerobot_endowam.cli import endowam_analyze

    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert len(scripts) <= 8 and "endowam-analyze" in scripts, sorted(scripts)
    for target in scripts.values():
        module, _, func = target.partition(":")
        assert callable(getattr(importlib.import_module(module), func)), target
    tools = sorted(
        p.stem for p in (REPO / "lerobot_endowam" / "analysis").glob("*.py") if p.stem != "__init__"
    )
    assert sorted(endowam_analyze.TOOLS) == tools
    for name in tools:
        source = (REPO / "lerobot_endowam" / "analysis" / f"{name}.py").read_text()
        assert 'if __name__ == "__main__":' in source and callable(
            importlib.import_module(f"lerobot_endowam.analysis.{name}").main
        ), name


def test_endowam_analyze_lists_its_tools_and_refuses_an_unknown_one(capsys):
    from lerobot_endowam.cli import endowam_analyze

    assert endowam_analyze.main([]) == 0
    listed = capsys.readouterr().out
    assert all(f"  {name} " in listed for name in endowam_analyze.TOOLS)
    assert endowam_analyze.main(["pixel-probes"]) == 2
    assert "unknown tool 'pixel-probes'" in capsys.readouterr().err
    # A tool's own usage error, through the dispatcher (hyphens read as underscores).
    with pytest.raises(SystemExit) as e:
        endowam_analyze.main(["rule-closed-loop", "--episodes", "0"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "endowam-analyze rule_closed_loop" in err and "must be >= 1, got 0" in err
