"""`--env.type=endoscope`: the EnvConfig, LeRobot's make_env / preprocess_observation, the CLIs."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")

from lerobot.configs import FeatureType  # noqa: E402
from lerobot.envs.configs import EnvConfig  # noqa: E402
from lerobot.envs.factory import make_env, make_env_config  # noqa: E402
from lerobot.envs.utils import NEW_ROLLOUT_OPTION, env_to_policy_features, preprocess_observation  # noqa: E402

import lerobot_policy_endowam  # noqa: E402,F401  (the plugin entry module LeRobot imports)
from lerobot_env_endoscope.config import IMAGE_KEY, EndoscopeEnvConfig  # noqa: E402
from lerobot_env_endoscope.env import EndoscopeEnv  # noqa: E402
from lerobot_env_endoscope.procedures import PROCEDURES, SHIFTS, SPECS, TARGET_CHOICES  # noqa: E402

BIN = Path(sys.executable).parent
CLI_ENV = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}


def _cli(*args: str, timeout: int = 240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BIN / args[0]), *args[1:]],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=CLI_ENV,
        cwd="/tmp",
    )


# ----------------------------------------------------------------------------- the config alone
def test_registered_with_lerobot():
    assert EnvConfig.get_choice_class("endoscope") is EndoscopeEnvConfig
    cfg = make_env_config("endoscope")
    assert cfg.type == "endoscope"
    assert (cfg.task, cfg.fps, cfg.image_size, cfg.shift, cfg.roll_offset_deg) == (
        "ureteroscopy",
        10,
        128,
        None,
        None,
    )
    assert cfg.gym_id == "lerobot_env_endoscope/Endoscope-v0"


def test_policy_features_from_env_config():
    cfg = make_env_config("endoscope", task="ercp", image_size=64)
    feats = env_to_policy_features(cfg)
    assert set(feats) == {IMAGE_KEY, "observation.state", "action"}
    assert IMAGE_KEY == "observation.images.endoscope"
    assert feats[IMAGE_KEY].type is FeatureType.VISUAL and feats[IMAGE_KEY].shape == (3, 64, 64)
    assert feats["observation.state"].type is FeatureType.STATE and feats["observation.state"].shape == (3,)
    assert feats["action"].type is FeatureType.ACTION and feats["action"].shape == (3,)
    # No "/" in any key (LeRobot's --eval.recording writes the env feature keys as dataset keys).
    assert not any("/" in k for k in cfg.features)


@pytest.mark.parametrize("task", PROCEDURES)
def test_episode_length_and_gym_kwargs(task):
    cfg = EndoscopeEnvConfig(task=task)
    assert cfg.max_episode_steps == SPECS[task].max_steps
    assert cfg.gym_kwargs["max_episode_steps"] == SPECS[task].max_steps
    cfg = EndoscopeEnvConfig(task=task, episode_length=42, shift=SHIFTS[0], roll_offset_deg=10.0)
    assert cfg.gym_kwargs == {
        "task": task,
        "image_size": 128,
        "shift": SHIFTS[0],
        "max_episode_steps": 42,
        "roll_offset_deg": 10.0,
        "render_mode": "rgb_array",
        "instruction_target": None,
    }


def test_instruction_target_must_be_a_target_of_every_procedure():
    assert (
        EndoscopeEnvConfig(task="ureteroscopy", instruction_target="upper").gym_kwargs["instruction_target"]
        == "upper"
    )
    assert EndoscopeEnvConfig(task="ureteroscopy", instruction_target="none").instruction_target is None
    with pytest.raises(
        ValueError,
        match=r"--env.instruction_target 'distal' is not a target of ureteroscopy.*upper, middle, lower",
    ):
        EndoscopeEnvConfig(task="ureteroscopy", instruction_target="distal")
    with pytest.raises(ValueError, match=r"not a target of ercp.*major"):
        EndoscopeEnvConfig(task="ureteroscopy,ercp", instruction_target="lower")


def test_unknown_task_and_shift_are_rejected_early():
    with pytest.raises(
        ValueError, match=r"Unknown endoscope task 'colonoscopy'.*ureteroscopy, esophagoscopy, ercp"
    ):
        EndoscopeEnvConfig(task="colonoscopy")
    with pytest.raises(ValueError, match=r"Unknown zero-shot shift 'fog'.*reflectance"):
        EndoscopeEnvConfig(shift="fog")
    with pytest.raises(ValueError, match="10 Hz"):
        EndoscopeEnvConfig(fps=30)
    assert EndoscopeEnvConfig(shift="none").shift is None


# ----------------------------------------------------------------------------- through make_env
def _check_batch(cfg: EndoscopeEnvConfig, vec, n: int) -> None:
    obs, info = vec.reset(seed=list(range(1000, 1000 + n)), options={NEW_ROLLOUT_OPTION: True})
    batch = preprocess_observation(obs)
    feats = env_to_policy_features(cfg)
    expected = {k: ft for k, ft in feats.items() if ft.type is not FeatureType.ACTION}
    assert set(batch) == set(expected)
    for key, ft in expected.items():
        assert tuple(batch[key].shape) == (n, *ft.shape), key
        assert batch[key].dtype == torch.float32
    img = batch[IMAGE_KEY]
    assert float(img.min()) >= 0.0 and float(img.max()) <= 1.0 and float(img.max()) > 0.05
    tasks = list(vec.call("task_description"))
    assert len(tasks) == n and all(isinstance(t, str) and len(t) > 10 for t in tasks)
    assert vec.call("_max_episode_steps")[0] == cfg.max_episode_steps
    assert vec.metadata["render_fps"] == cfg.fps
    obs, reward, terminated, truncated, info = vec.step(np.zeros((n, 3), np.float32))
    assert preprocess_observation(obs)[IMAGE_KEY].shape == img.shape
    frames = vec.call("render")
    assert frames[0].shape == (cfg.image_size, cfg.image_size, 3) and frames[0].dtype == np.uint8


def test_make_env_sync_through_preprocess_observation():
    cfg = make_env_config("endoscope", task="esophagoscopy", image_size=64)
    envs = make_env(cfg, n_envs=2, use_async_envs=False)
    assert list(envs) == ["endoscope"] and list(envs["endoscope"]) == [0]
    vec = envs["endoscope"][0]
    try:
        _check_batch(cfg, vec, 2)
    finally:
        vec.close()


def test_make_env_async_forkserver():
    import gymnasium as gym

    cfg = make_env_config("endoscope", task="ercp", image_size=64, episode_length=50)
    vec = make_env(cfg, n_envs=2, use_async_envs=True)["endoscope"][0]
    try:
        assert isinstance(vec, gym.vector.AsyncVectorEnv)
        _check_batch(cfg, vec, 2)
    finally:
        vec.close()


def test_async_workers_fork_from_a_server_that_preloads_their_imports():
    """While an AsyncVectorEnv starts, the forkserver's preload list holds what every worker
    imports (so a server started then imports it once); afterwards the process's list is as it was."""
    import multiprocessing.forkserver as forkserver

    from lerobot_env_endoscope.config import WORKER_IMPORTS, _forkserver_preloading

    before = list(forkserver._forkserver._preload_modules)
    with _forkserver_preloading(WORKER_IMPORTS):
        during = list(forkserver._forkserver._preload_modules)
    assert during[: len(before)] == before and set(WORKER_IMPORTS) <= set(during)
    assert forkserver._forkserver._preload_modules == before
    with pytest.raises(RuntimeError), _forkserver_preloading(WORKER_IMPORTS):  # restored on errors too
        raise RuntimeError("the vector env failed to start")
    assert forkserver._forkserver._preload_modules == before


def test_seeded_reset_is_reproducible():
    cfg = make_env_config("endoscope", task="ureteroscopy", image_size=64)
    vec = make_env(cfg, n_envs=1)["endoscope"][0]
    try:
        a, _ = vec.reset(seed=[1003], options={NEW_ROLLOUT_OPTION: True})
        b, _ = vec.reset(seed=[1003], options={NEW_ROLLOUT_OPTION: True})
        np.testing.assert_array_equal(a["pixels"]["endoscope"], b["pixels"]["endoscope"])
        np.testing.assert_array_equal(a["agent_pos"], b["agent_pos"])
    finally:
        vec.close()


# ----------------------------------------------------------------------------- LeRobot's CLIs
# The two parse checks run LeRobot's own entry functions in this process (the installed scripts
# call the same ones; their start-up, ~15 s of imports, is covered by the lerobot-eval run below).
def _lerobot(script: str, entry: str, monkeypatch, *args: str) -> BaseException:
    import importlib

    monkeypatch.setattr(sys, "argv", [script, *args])
    with pytest.raises(BaseException) as e:  # noqa: B017  (the parse ends in SystemExit or an error)
        getattr(importlib.import_module(f"lerobot.scripts.{script.replace('-', '_')}"), entry)()
    return e.value


def test_cli_help_lists_endoscope(monkeypatch, capsys):
    # lerobot-train's; lerobot-eval reads the same registered EnvConfig (every lerobot-eval run here
    # passes --env.type=endoscope, and the unknown-task test below reads its error).
    ended = _lerobot("lerobot-train", "main", monkeypatch, "--env.type=endoscope", "--help")
    assert isinstance(ended, SystemExit) and ended.code == 0
    out = capsys.readouterr().out
    assert "endoscope" in out and "--env.task" in out and "--env.shift" in out and "--env.image_size" in out
    for task in PROCEDURES:
        assert task in out


def test_cli_unknown_task_fails_clearly(monkeypatch):
    # eval_main is what lerobot-eval's main calls after setting up logging (not done here: it is global).
    ended = _lerobot(
        "lerobot-eval",
        "eval_main",
        monkeypatch,
        "--env.type=endoscope",
        "--env.task=colonoscopy",
        "--policy.type=lumen_servo",
    )
    chain, err = [], ended
    while err is not None:  # draccus wraps the config's own ValueError
        chain.append(str(err))
        err = err.__cause__ or err.__context__
    message = "\n".join(chain)
    assert not isinstance(ended, SystemExit) or ended.code != 0
    assert "Unknown endoscope task 'colonoscopy'" in message
    assert "ureteroscopy, esophagoscopy, ercp" in message


def test_lerobot_eval_several_procedures_with_outcome_log_and_video(tmp_path):
    """--env.task=a,b runs both procedures in one lerobot-eval call (task id i = i-th procedure,
    each from --seed), --env.outcome_log records every episode's outcome, which is what the
    failure breakdown of the benchmark tables is read from, and LeRobot's own eval_info.json and
    rollout videos are written. The installed lerobot-eval finds the env and the servo policy by
    LeRobot's plugin discovery: the one such run CI keeps (the others are `slow`)."""
    out, log = tmp_path / "eval", tmp_path / "outcomes.jsonl"
    res = _cli(
        "lerobot-eval",
        "--policy.type=lumen_servo",
        "--policy.device=cpu",
        "--env.type=endoscope",
        "--env.task=ureteroscopy,ercp",
        "--env.episode_length=15",
        f"--env.outcome_log={log}",
        "--eval.n_episodes=2",
        "--eval.batch_size=1",
        "--seed=1000",
        f"--output_dir={out}",
    )
    assert res.returncode == 0, res.stderr[-4000:]
    info = json.loads((out / "eval_info.json").read_text())
    overall = info["overall"]
    assert overall["n_episodes"] == 4 and info["per_group"]["endoscope"]["n_episodes"] == 4
    per_task = {t["task_id"]: t["metrics"]["successes"] for t in info["per_task"]}
    assert sorted(per_task) == [0, 1] and all(len(s) == 2 for s in per_task.values())
    # The headline rate is the episodes' own successes, not any number in range.
    assert overall["pc_success"] == pytest.approx(100.0 * sum(per_task[0] + per_task[1]) / 4)
    # lerobot-eval renders up to 10 episodes to <output_dir>/videos/<suite>_<task_id>/eval_episode_<i>.mp4
    for task_id in (0, 1):
        video = out / "videos" / f"endoscope_{task_id}" / "eval_episode_0.mp4"
        assert video.is_file() and video.stat().st_size > 1000 and str(video) in overall["video_paths"]
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert [(r["task"], r["seed"]) for r in records] == [
        ("ureteroscopy", 1000),
        ("ureteroscopy", 1001),
        ("ercp", 1000),
        ("ercp", 1001),
    ]
    for r, success in zip(records, per_task[0] + per_task[1], strict=True):
        assert r["is_success"] == success and (r["outcome"] == "success") == success
        assert (
            r["outcome"] in ("success", "lumen_loss", "wall_impaction", "timeout") and 1 <= r["steps"] <= 15
        )
        assert r["phase"] in ("entrance", "traversal", "localization")  # where the episode ended
    # The instructed target of each episode: what the env draws from that seed.
    for r in records:
        env = EndoscopeEnv(r["task"])
        env.reset(seed=r["seed"])
        assert r["target"] == env.lumen.target_choice and r["target"] in TARGET_CHOICES[r["task"]]
        assert r["instruction_target"] == r["target"]  # no counterfactual instruction asked for
        assert r["tubes"][0] == "main" and set(r["tubes"]) <= set(env.lumen.tubes)
        env.close()


def test_task_list_validation():
    cfg = EndoscopeEnvConfig(task="ureteroscopy, ercp")
    assert cfg.tasks == ["ureteroscopy", "ercp"]
    assert cfg.gym_kwargs_for("ercp")["max_episode_steps"] == SPECS["ercp"].max_steps
    with pytest.raises(ValueError, match="several procedures"):
        _ = cfg.gym_kwargs
    with pytest.raises(ValueError, match="twice"):
        EndoscopeEnvConfig(task="ercp,ercp")
    with pytest.raises(ValueError, match="Unknown endoscope task"):
        EndoscopeEnvConfig(task="ercp,colon")


def test_outcome_log_of_an_earlier_run_is_refused_not_appended_to(tmp_path):
    log = tmp_path / "logs" / "outcomes.jsonl"
    cfg = EndoscopeEnvConfig(task="ercp", image_size=32, episode_length=3, outcome_log=str(log))
    envs = cfg.create_envs(n_envs=1)  # a new path: its folder is made, the run may log
    try:
        vec = envs["endoscope"][0]
        vec.reset(seed=[5])
        for _ in range(3):
            vec.step(np.zeros((1, 3), np.float32))
    finally:
        vec.close()
    lines = log.read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["seed"] == 5
    with pytest.raises(ValueError, match=r"already holds 1 episode\(s\) of an earlier run"):
        cfg.create_envs(n_envs=1)
    assert log.read_text().splitlines() == lines  # untouched
    with pytest.raises(ValueError, match="is a folder"):
        dataclasses.replace(cfg, outcome_log=str(tmp_path)).create_envs(n_envs=1)


@pytest.mark.parametrize(
    "kw,message",
    [
        ({"image_size": 16}, r"--env.image_size must be an int in \[32, 1024\] pixels, got 16"),
        ({"image_size": 2048}, r"--env.image_size must be an int in \[32, 1024\] pixels, got 2048"),
        ({"roll_offset_deg": float("nan")}, r"--env.roll_offset_deg must be a finite angle"),
        ({"roll_offset_deg": float("inf")}, r"--env.roll_offset_deg must be a finite angle"),
        ({"episode_length": 0}, r"--env.episode_length must be >= 1 or None, got 0"),
    ],
)
def test_config_refuses_what_the_env_refuses(kw, message):
    with pytest.raises(ValueError, match=message):
        EndoscopeEnvConfig(task="ercp", **kw)
    env_kw = (
        {"image_size": kw["image_size"]}
        if "image_size" in kw
        else {"roll_offset_deg": kw["roll_offset_deg"]}
        if "roll_offset_deg" in kw
        else {"max_episode_steps": 0}
    )
    with pytest.raises(
        ValueError, match=r"image_size must be an int|roll_offset_deg must be a finite|max_episode_steps"
    ):
        EndoscopeEnv("ercp", **env_kw)
