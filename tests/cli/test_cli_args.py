"""Every entry point validates its arguments before any work: argparse's usage error, exit code 2."""

from __future__ import annotations

import pytest

from lerobot_endowam.cli import endowam_benchmark as benchmark
from lerobot_endowam.cli import endowam_env_bench as env_bench
from lerobot_endowam.cli import endowam_expert as expert


@pytest.mark.parametrize("main,argv,message", [
    (expert.main, ["--task", "ercp", "--seed", "-5"], "argument --seed: must be >= 0, got -5"),
    (expert.main, ["--task", "ercp", "--episodes", "0"], "argument --episodes: must be >= 1, got 0"),
    (expert.main, ["--task", "ercp", "--image-size", "16"], "argument --image-size: must be an image side in [32, 1024]"),
    (env_bench.main, ["--sizes", "7"], "argument --sizes: must be an image side in [32, 1024] pixels, got 7"),
    (env_bench.main, ["--steps", "0"], "argument --steps: must be >= 1, got 0"),
    (benchmark.main, ["--speed-threads", "0"], "argument --speed-threads: must be >= 1, got 0"),
])
def test_bad_argument_is_a_usage_error(main, argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing may be written; a stray output folder would show here
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_rule_closed_loop_arguments(capsys):
    from lerobot_endowam.cli import endowam_rule_closed_loop as rule_closed_loop

    for argv, message in ((["--bins", "1"], "--bins: n_bins must be an int >= 2"),
                          (["--tasks", "colonoscopy"], "invalid choice: 'colonoscopy'"),
                          (["--episodes", "0"], "must be >= 1, got 0"),
                          (["--gains", "0.5", "2"], "--gains 0.5 2.0: roll_gain and bend_gain must be in (0, 1]")):
        with pytest.raises(SystemExit) as e:
            rule_closed_loop.main(argv)
        assert e.value.code == 2 and message in capsys.readouterr().err
