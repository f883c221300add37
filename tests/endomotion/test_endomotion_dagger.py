"""DAgger data: a policy drives the recording, the annotator + rule label it, the base comes first."""

from __future__ import annotations

import dataclasses
import json
import pickle

import numpy as np
import pytest
from endowam_fixtures import save_biased_probe, save_tiny_endowam  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_endowam.analysis.pixel_probe import probe_driver
from lerobot_endowam.cli import endowam_build_dataset as build_dataset  # noqa: E402
from lerobot_endowam.cli.endowam_build_dataset import driver_spec
from lerobot_endowam.endomotion import schema  # noqa: E402
from lerobot_endowam.endomotion.build import BuildConfig
from lerobot_endowam.endomotion.export import BUILD_INFO  # noqa: E402
from lerobot_endowam.endomotion.fingerprint import file_digest  # noqa: E402
from lerobot_endowam.endomotion.rollouts import ActionNoise, record  # noqa: E402
from lerobot_env_endoscope.env import EndoscopeEnv
from lerobot_env_endoscope.scope import ROLL_STEP_DEG

SIZE = 64
pytestmark = pytest.mark.usefixtures("one_torch_thread")


class FixedDriver:
    """Always the same command; counts its calls and resets."""

    def __init__(self, command):
        self.command, self.calls, self.resets = np.asarray(command, dtype=np.float64), 0, 0

    def reset(self):
        self.resets += 1

    def __call__(self, obs, task):
        assert obs["pixels"].shape == (SIZE, SIZE, 3) and isinstance(task, str) and task
        self.calls += 1
        return self.command


@pytest.fixture(scope="module")
def env():
    e = EndoscopeEnv("ercp", image_size=SIZE, roll_offset_deg=0.0)
    yield e
    e.close()


def test_beta_zero_executes_only_the_driver(env):
    # Pure roll: the insertion never moves, the roll encoder turns every step.
    driver = FixedDriver([0.0, 1.0, 0.0])
    rec = record(env, seed=100, driver=driver, beta=0.0)
    assert driver.resets == 1 and driver.calls == len(rec) and rec.noisy.all()
    assert np.allclose(rec.states[:, 0], rec.states[0, 0])
    turned = np.angle(np.exp(1j * np.diff(rec.states[:, 1].astype(np.float64))))  # roll reads wrap at +/-pi
    assert np.allclose(turned, np.radians(ROLL_STEP_DEG), atol=1e-5)


def test_beta_one_is_the_noise_free_expert(env):
    driver = FixedDriver([1.0, 1.0, 1.0])
    mixed = record(env, seed=100, driver=driver, beta=1.0)
    expert = record(env, seed=100, noise=ActionNoise(burst_rate=0.0))
    assert driver.calls == 0 and not mixed.noisy.any()
    assert mixed.outcome == expert.outcome and np.array_equal(mixed.states, expert.states)


def test_beta_mixes_at_its_rate(env):
    driver = FixedDriver([0.0, 0.0, 0.0])
    rec = record(env, seed=101, driver=driver, beta=0.5)
    assert driver.calls == int(rec.noisy.sum())
    assert 0.3 < rec.noisy.mean() < 0.7, rec.noisy.mean()
    with pytest.raises(ValueError, match=r"beta .* must be in \[0, 1\]"):
        record(env, seed=101, driver=driver, beta=1.5)


def _build(argv, capsys):
    assert build_dataset.main([*argv, "--no-progress"]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_aggregate_keeps_the_base_first_and_every_on_policy_outcome(tmp_path, capsys):
    common = ["--tasks", "ercp", "--rolls", "2", "--image-size", str(SIZE), "--episodes-per-task", "1"]
    base = tmp_path / "base"
    _build(["--root", str(base), "--repo-id", "local/base", "--seed", "0", *common], capsys)
    policy = save_tiny_endowam(tmp_path / "policy", SIZE, use_state=True)
    agg = tmp_path / "agg"
    summary = _build(
        [
            "--root",
            str(agg),
            "--repo-id",
            "local/agg",
            "--seed",
            "100",
            *common,
            "--driver-policy",
            str(policy),
            "--driver-beta",
            "0.25",
            "--base-dataset",
            str(base),
            "--driver-option",
            "noise_seed=3",
        ],
        capsys,
    )
    assert summary["trajectories"] == 1 and summary["episodes"] == 2
    plan = json.loads((agg / BUILD_INFO).read_text())["plan"]
    assert plan["driver"] == {
        "weights": file_digest(policy / "model.safetensors"),
        "beta": 0.25,
        "options": ["noise_seed=3"],
    }
    assert plan["base"]["plan"] == json.loads((base / BUILD_INFO).read_text())["plan"]

    ds_base = LeRobotDataset("local/base", root=base, video_backend="pyav")
    ds = LeRobotDataset("local/agg", root=agg, video_backend="pyav")
    seeds = ds.hf_dataset.select_columns([schema.SOURCE_SEED])[schema.SOURCE_SEED]
    n_base = len(ds_base)
    assert len(ds) > n_base  # base first, then the two rolls of the policy's rollout
    assert {int(s[0] if np.ndim(s) else s) for s in seeds[:n_base]} == {0}
    assert {int(s[0] if np.ndim(s) else s) for s in seeds[n_base:]} == {100}
    # The random policy rarely succeeds: its rollout is kept anyway (an expert build would retry).
    attempts = json.loads((agg / BUILD_INFO).read_text())["parts"][0]["attempts"]
    assert [a["seed"] for a in attempts] == [100]
    labels = np.stack(ds.hf_dataset.select_columns([schema.ACTION_BINS])[schema.ACTION_BINS][n_base:])
    assert labels.min() >= 0 and labels.max() <= 4
    # A base labelled with other bins cannot be aggregated: refused before any rollout.
    with pytest.raises(SystemExit) as e:
        build_dataset.main(
            [
                "--root",
                str(tmp_path / "agg3"),
                "--repo-id",
                "local/agg3",
                "--seed",
                "100",
                *common,
                "--bins",
                "3",
                "--driver-policy",
                str(policy),
                "--base-dataset",
                str(base),
                "--no-progress",
            ]
        )
    assert e.value.code == 2 and "was built with bins=5, this build uses bins=3" in capsys.readouterr().err
    # Nor a base labelled with another detector noise (the aggregate's labels would mix two rules), other
    # gains of the rule, or a target distance read another way: each refused, nothing written.
    for k, (options, message) in enumerate(
        [
            (["--detector-noise", "realistic"], "another detector noise (off) than this build (realistic)"),
            (
                ["--gains", "0.33", "0.33"],
                "labelled ercp with another rule (bend_gain 1.0 (base) vs 0.33 (this build), "
                "roll_gain 1.0 (base) vs 0.33 (this build))",
            ),
            (
                ["--target-distance", "depth"],
                "read the target's distance as 'apparent', this build as 'depth'",
            ),
        ],
        start=4,
    ):
        root = tmp_path / f"agg{k}"
        with pytest.raises(SystemExit) as e:
            build_dataset.main(
                [
                    "--root",
                    str(root),
                    "--repo-id",
                    f"local/agg{k}",
                    "--seed",
                    "100",
                    *common,
                    *options,
                    "--driver-policy",
                    str(policy),
                    "--base-dataset",
                    str(base),
                    "--no-progress",
                ]
            )
        assert e.value.code == 2
        assert message in capsys.readouterr().err
        assert not root.exists()


def test_a_saved_pixel_probe_drives_the_recording(tmp_path):
    """--driver-policy also takes a frame CNN saved by endowam-analyze pixel_probe --save-net: its bins are
    the commands executed (full advance moves the tip in, hold keeps it), and its weights, not its
    path, are what the build's plan records."""
    env = EndoscopeEnv("ercp", image_size=SIZE, roll_offset_deg=0.0, max_episode_steps=6)
    try:
        advance = save_biased_probe(tmp_path / "advance.pt", [4, 2, 2])
        rec = record(env, seed=100, driver=probe_driver(advance, "ercp"), beta=0.0)
        assert rec.noisy.all() and (np.diff(rec.states[:, 0]) > 0).all()
        hold = record(
            env,
            seed=100,
            driver=probe_driver(save_biased_probe(tmp_path / "hold.pt", [2, 2, 2]), "ercp"),
            beta=0.0,
        )
        np.testing.assert_allclose(hold.states[:, 0], hold.states[0, 0])
    finally:
        env.close()
    cfg = BuildConfig(
        root=tmp_path / "ds",
        repo_id="local/x",
        episodes_per_task=1,
        driver=driver_spec(advance, SIZE),
        driver_beta=0.5,
    )
    assert cfg.plan()["driver"] == {"weights": file_digest(advance), "beta": 0.5}


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--base-dataset", "BASE"], "--base-dataset aggregates on-policy data: it needs --driver-policy"),
        (["--driver-policy", "MISSING"], "--driver-policy: Pretrained policy dir"),
        (["--driver-policy", "POLICY", "--driver-beta", "1.5"], "--driver-beta must be in [0, 1]"),
        (["--driver-policy", "POLICY", "--base-dataset", "POLICY"], "is not an EndoMotion dataset"),
        (
            ["--driver-policy", "PROBE64"],
            "reads 64 px frames, the build renders 128; build with --image-size 64",
        ),
        (["--driver-policy", "JUNK"], "is not a saved pixel probe"),
        (["--gains", "0.33", "0"], "--gains 0.33 0.0: roll_gain and bend_gain must be in (0, 1]"),
        (["--driver-option", "use_amp=false"], "--driver-option configures the --driver-policy: give one"),
        (["--driver-policy", "POLICY", "--driver-option", "no_such_field=1"], "has no field 'no_such_field'"),
        (["--driver-policy", "POLICY", "--driver-option", "use_amp=maybe"], "LeRobot's parser refused"),
        (["--driver-policy", "POLICY", "--driver-option", "n_bins=3"], "do not fit"),
        (
            [
                "--driver-policy",
                "POLICY",
                "--driver-option",
                "use_amp=false",
                "--driver-option",
                "use_amp=true",
            ],
            "use_amp is given twice",
        ),
        (
            ["--driver-policy", "PROBE", "--driver-option", "use_amp=false"],
            "is a pixel probe, which has no policy config",
        ),
    ],
)
def test_bad_dagger_input_fails_before_any_work(tmp_path, capsys, extra, message):
    policy = save_tiny_endowam(tmp_path / "policy", SIZE)
    junk = tmp_path / "junk.pt"
    junk.write_text("not a network")
    subst = {
        "BASE": str(tmp_path / "base"),
        "MISSING": str(tmp_path / "missing"),
        "POLICY": str(policy),
        "PROBE64": str(save_biased_probe(tmp_path / "p64.pt", [2, 2, 2], 64)),
        "JUNK": str(junk),
        "PROBE": str(save_biased_probe(tmp_path / "p.pt", [2, 2, 2])),
    }
    root = tmp_path / "ds"
    with pytest.raises(SystemExit) as e:
        build_dataset.main(
            [
                "--root",
                str(root),
                "--repo-id",
                "local/x",
                "--episodes-per-task",
                "1",
                *[subst.get(x, x) for x in extra],
                "--no-progress",
            ]
        )
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not root.exists() and not root.with_name("ds.partial").exists()


def test_driver_options_reach_the_driver_and_the_plan(tmp_path):
    """--driver-option KEY=VALUE: the driver policy loads its saved config with them (LeRobot's parser,
    as lerobot-eval's --policy.KEY=VALUE), and the build's plan records them (they change the rollouts);
    without options the plan is what it was before the flag existed."""
    from lerobot_endowam.policies.loading import PolicyDriver

    policy = save_tiny_endowam(tmp_path / "policy", SIZE)
    saved = json.loads((policy / "config.json").read_text())
    assert saved["use_amp"] is False and saved["noise_seed"] != 7
    driver = PolicyDriver(policy, options=("use_amp=true", "noise_seed=7"))
    assert driver.policy.config.use_amp is True and driver.policy.config.noise_seed == 7
    assert PolicyDriver(policy).policy.config.noise_seed == saved["noise_seed"]
    # The build's own driver cache (what each slot drives with) gets them too.
    from lerobot_endowam.endomotion import build

    assert build._driver(driver_spec(policy, SIZE, ("noise_seed=5",)), "ercp").policy.config.noise_seed == 5
    assert build._driver(driver_spec(policy, SIZE), "ercp").policy.config.noise_seed == saved["noise_seed"]
    # A build's worker processes receive the driver's factory pickled (spawn): it arrives whole.
    spec = pickle.loads(pickle.dumps(driver_spec(policy, SIZE, ("noise_seed=6",))))
    assert spec.make("ercp").policy.config.noise_seed == 6
    cfg = BuildConfig(
        root=tmp_path / "ds",
        repo_id="local/x",
        episodes_per_task=1,
        driver=driver_spec(policy, SIZE, ("use_amp=false",)),
    )
    weights = file_digest(policy / "model.safetensors")
    assert cfg.plan()["driver"] == {"weights": weights, "beta": 0.5, "options": ["use_amp=false"]}
    # The plan records each value as the parsed config holds it: another spelling of the same
    # config resumes the same build, another value does not.
    respelt = dataclasses.replace(
        cfg, driver=driver_spec(policy, SIZE, ("use_amp=false", "optimizer_lr=1e-3", "noise_seed=07"))
    )
    assert respelt.plan()["driver"]["options"] == ["noise_seed=7", "optimizer_lr=0.001", "use_amp=false"]
    reordered = dataclasses.replace(
        cfg, driver=driver_spec(policy, SIZE, ("noise_seed=7", "use_amp=false", "optimizer_lr=.001"))
    )
    assert reordered.plan() == respelt.plan()
    assert dataclasses.replace(cfg, driver=driver_spec(policy, SIZE, ("use_amp=true",))).plan() != cfg.plan()
    plain = BuildConfig(
        root=tmp_path / "ds", repo_id="local/x", episodes_per_task=1, driver=driver_spec(policy, SIZE)
    )
    assert plain.plan()["driver"] == {"weights": weights, "beta": 0.5}
