"""The `lerobot-train --config_path` files of EndoWAM, `endowam-speed` (smoke runs) and the push's Hub checks."""

from __future__ import annotations

import json
import shlex

import draccus
import pytest
import torch
from endowam_fixtures import REPO
from lerobot.configs.train import TrainPipelineConfig

import lerobot_policy_endowam  # noqa: F401  (registers the endowam policy and endoscope env configs)
from lerobot_endowam.cli import endowam_speed as speed
from lerobot_endowam.policies.endowam.configuration_endowam import EndoWAMConfig

CONFIGS = REPO / "configs"


@pytest.mark.parametrize(
    "name, preset, block",
    [("endowam_small.json", "small", 3), ("endowam_cosmos2b.json", "cosmos-predict2.5-2b", 17)]
    + [(f"endowam_{v}.json", "small", 3) for v in ("cg", "fg_gen", "eg", "none", "noaug")],
)
def test_config_files_parse_as_lerobot_train_configs(name, preset, block):
    cfg = draccus.parse(
        TrainPipelineConfig,
        config_path=str(CONFIGS / name),
        args=["--dataset.root=/nowhere", "--policy.device=cpu"],
    )
    assert isinstance(cfg.policy, EndoWAMConfig) and cfg.policy.type == "endowam"
    assert (cfg.policy.preset, cfg.policy.feature_block, cfg.env.type) == (preset, block, "endoscope")
    assert cfg.policy.push_to_hub is False and cfg.env.image_size == cfg.policy.image_size


def test_speed_cli_reports_single_pass_and_iterative(tmp_path, capsys):
    n = torch.get_num_threads()
    out = tmp_path / "speed.json"
    try:
        speed.main(
            [
                "--image-size",
                "64",
                "--iters",
                "4",
                "--warmup",
                "1",
                "--denoise-steps",
                "4",
                "--threads",
                "1",
                "--skip-diffusion",
                "--json",
                str(out),
            ]
        )
    finally:
        torch.set_num_threads(n)
    result = json.loads(out.read_text())
    e = result["endowam"]
    assert e["params_total"] > e["params_inference"] > 0  # the Grounding DiT is training-only
    assert e["chunks_per_s"] > 0 and e["actions_per_s"] == pytest.approx(
        e["chunks_per_s"] * e["n_action_steps"]
    )
    # The work, not the wall clock (a loaded machine can invert a timing): the single pass runs
    # blocks 0..k once; 4 denoising steps run every block 4 times, then the same feature pass.
    assert e["blocks_single"] == e["feature_block"] + 1
    assert e["blocks_iterative"] == 4 * e["num_blocks"] + e["blocks_single"]
    assert e["single_vs_iterative"] > 0
    assert "single / iterative" in capsys.readouterr().out


def test_the_optimizer_preset_is_lerobots_adamw_with_torchs_fused_kernel():
    from lerobot.optim import OptimizerConfig

    preset = EndoWAMConfig(device="cpu").get_optimizer_preset()
    assert preset.type == "endowam_adamw" and preset.fused is True
    # A train config stores it by its registered name and reads it back (resume).
    back = draccus.decode(OptimizerConfig, draccus.encode(preset, OptimizerConfig))
    assert type(back) is type(preset) and back == preset
    params = {}
    for fused in (True, False):
        torch.manual_seed(0)
        w = torch.nn.Parameter(torch.randn(64, 32))
        cfg = EndoWAMConfig(device="cpu", optimizer_fused=fused).get_optimizer_preset()
        opt = cfg.build([w])
        assert isinstance(opt, torch.optim.AdamW) and bool(opt.defaults["fused"]) is fused
        for _ in range(3):
            w.grad = torch.sin(w.detach() * 3.0)
            opt.step()
        params[fused] = w.detach()
    torch.testing.assert_close(params[True], params[False], rtol=1e-5, atol=1e-6)  # the same update
    assert not torch.equal(params[True], torch.randn(64, 32, generator=torch.Generator().manual_seed(0)))


def test_speed_env_measures_the_env_and_writes_its_numbers(tmp_path, capsys):
    out = tmp_path / "env.json"
    assert (
        speed.main(["--env", "--sizes", "64", "--env-steps", "5", "--tasks", "ercp", "--json", str(out)]) == 0
    )
    result = json.loads(out.read_text())
    assert list(result["steps_per_s"]) == ["ercp@64"] and result["steps_per_s"]["ercp@64"] > 0
    assert result["reset_ms"]["ercp@64"] > 0 and "ercp@64" in capsys.readouterr().out


def _pushable(tmp_path):
    for name in ("config.json", "model.safetensors", "train_config.json"):
        (tmp_path / name).write_text("{}")
    return tmp_path


@pytest.mark.parametrize(
    "offline,token,says",
    [
        (True, "hf_x", ["HF_HUB_OFFLINE is set", "unset HF_HUB_OFFLINE"]),
        (False, None, ["no Hugging Face token", "hf auth login", "HF_TOKEN"]),
        (True, None, ["unset HF_HUB_OFFLINE", "hf auth login"]),
    ],
)
def test_push_checkpoint_says_what_to_do_when_it_cannot_reach_the_hub(
    tmp_path, monkeypatch, capsys, offline, token, says
):
    """Offline mode and a missing token are checked first: one message with what to do, exit 2, and
    nothing is loaded or uploaded (no traceback of LeRobot's or the Hub's)."""
    import huggingface_hub.constants

    from lerobot_endowam.cli import endowam_push_checkpoint as push_checkpoint

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", offline)
    monkeypatch.setattr(huggingface_hub.constants, "HF_TOKEN_PATH", str(tmp_path / "no_token"))
    for key in ("HF_HUB_OFFLINE", "HF_TOKEN", "HUGGING_FACE_HUB_TOKEN"):
        monkeypatch.delenv(key, raising=False)
    if offline:
        monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    if token:
        monkeypatch.setenv("HF_TOKEN", token)
    monkeypatch.setattr(push_checkpoint, "push", lambda *a, **k: pytest.fail("pushed despite no Hub"))
    with pytest.raises(SystemExit) as e:
        push_checkpoint.main(["--checkpoint", str(_pushable(tmp_path)), "--repo-id", "someone/x"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert all(s in err for s in says), err


def _build_argv(root, *extra):
    return [
        "--root",
        str(root),
        "--repo-id",
        "local/d",
        "--episodes-per-task",
        "1",
        "--tasks",
        "ercp",
        "--image-size",
        "64",
        "--no-progress",
        *extra,
    ]


@pytest.mark.parametrize("finished", [True, False])
def test_build_dataset_names_each_setting_a_root_was_built_with_otherwise(tmp_path, capsys, finished):
    """A --root holding a build (finished, or unfinished in <root>.partial) with other settings is
    refused before any work, naming each setting that differs as old -> new."""
    from lerobot_endowam.cli import endowam_build_dataset as build_dataset
    from lerobot_endowam.endomotion.build import BuildConfig
    from lerobot_endowam.endomotion.export import BUILD_INFO

    root = tmp_path / "d"
    old = BuildConfig(
        root=root, repo_id="local/d", episodes_per_task=1, tasks=("ercp",), image_size=64, rolls=8
    )
    if finished:  # what a finished build leaves: a dataset whose build record holds its plan
        (root / "meta").mkdir(parents=True)
        (root / "meta" / "info.json").write_text("{}")
        (root / BUILD_INFO).write_text(json.dumps({"plan": old.plan()}))
    else:
        old.work.mkdir()
        (old.work / "plan.json").write_text(json.dumps(old.plan()))
    with pytest.raises(SystemExit) as e:
        build_dataset.main(_build_argv(root, "--seed", "3", "--rolls", "2", "--gains", "0.5", "1"))
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert "seed: 0 -> 3" in err and "rolls: 8 -> 2" in err and "labels.ercp.roll_gain: 1.0 -> 0.5" in err, (
        err
    )
    assert "episodes_per_task" not in err and "bend_gain" not in err  # only what differs
    assert not (tmp_path / "d.partial" / "parts").exists()


def test_build_dataset_ctrl_c_says_how_to_resume(tmp_path, capsys, monkeypatch):
    """Ctrl-C during a build: no traceback, one line saying the build is resumable and the command that
    resumes it (the same command), exit status 130."""
    from lerobot_endowam.cli import endowam_build_dataset as build_dataset
    from lerobot_endowam.endomotion import build as build_module

    def interrupted(config, progress):
        raise KeyboardInterrupt

    monkeypatch.setattr(build_module, "build", interrupted)
    argv = _build_argv(tmp_path / "my data")
    assert build_dataset.main(argv) == 130
    got = capsys.readouterr()
    lines = got.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in got.err and got.out == ""
    assert "resumable" in lines[0] and lines[0].endswith("endowam-build-dataset " + shlex.join(argv))
