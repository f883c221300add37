"""EndoWAM through LeRobot's own CLIs: lerobot-train (with periodic env eval) -> lerobot-eval on the
checkpoint -> lerobot-train --resume, and a 2-process CPU (gloo) DDP run under accelerate launch."""

from __future__ import annotations

import json
import re
import socket
import sys
from pathlib import Path

import pytest
from endowam_fixtures import run_cli  # noqa: E402

pytestmark = pytest.mark.slow  # subprocess end-to-end runs

SIZE = 64


@pytest.fixture(scope="module")
def root(mini_endomotion) -> Path:
    return mini_endomotion  # 64 px = SIZE


def _train_args(root: Path, out: Path, steps: int, batch_size: int) -> list[str]:
    return [
        "--policy.type=endowam",
        f"--policy.image_size={SIZE}",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--policy.optimizer_lr=1e-3",
        "--dataset.repo_id=local/mini_endomotion",
        f"--dataset.root={root}",
        "--dataset.video_backend=pyav",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        "--log_freq=1",
        "--num_workers=0",
        "--seed=0",
        f"--output_dir={out}",
        "--wandb.enable=false",
    ]


def _logged(output: str, name: str) -> list[float]:
    return [float(v) for v in re.findall(rf"\b{name}:([0-9.]+)", output)]


def _fail_message(r) -> str:
    return f"rc={r.returncode}\nstdout tail:\n{r.stdout[-3000:]}\nstderr tail:\n{r.stderr[-4000:]}"


def test_lerobot_train_eval_resume(root, tmp_path):
    out = tmp_path / "train"
    env = [
        "--env.type=endoscope",
        "--env.task=ureteroscopy",
        f"--env.image_size={SIZE}",
        "--env.episode_length=12",
    ]
    # One episode (36 frames) so that 30 steps of batch 12 are ~10 epochs: long enough to see the fall.
    r = run_cli(
        "lerobot-train",
        *_train_args(root, out, steps=30, batch_size=12),
        "--dataset.episodes=[0]",
        *env,
        "--env_eval_freq=30",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
    )
    assert r.returncode == 0, _fail_message(r)
    log = r.stdout + r.stderr
    action = _logged(log, "action_loss")
    assert len(action) == 30 and _logged(log, "video_loss") and _logged(log, "ground_loss")
    assert sum(action[-8:]) / 8 < 0.9 * sum(action[:8]) / 8, action  # the action loss falls
    assert "pc_success" in log  # the periodic env eval ran
    ckpt = out / "checkpoints" / "last" / "pretrained_model"
    assert (ckpt / "model.safetensors").exists() and (ckpt / "policy_preprocessor.json").exists()

    ev = tmp_path / "eval"
    r = run_cli(
        "lerobot-eval",
        f"--policy.path={ckpt}",
        *env[:3],
        "--env.episode_length=20",
        "--eval.n_episodes=2",
        "--eval.batch_size=1",
        "--policy.device=cpu",
        f"--output_dir={ev}",
    )
    assert r.returncode == 0, _fail_message(r)
    info = json.loads((ev / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
    assert list(ev.glob("videos/**/*.mp4"))

    # As endowam-benchmark extends a run: --steps and --save_freq over the checkpoint's train config.
    r = run_cli(
        "lerobot-train",
        f"--config_path={ckpt / 'train_config.json'}",
        "--resume=true",
        "--steps=34",
        "--save_freq=17",
    )
    assert r.returncode == 0, _fail_message(r)
    assert (out / "checkpoints" / "000034" / "pretrained_model" / "model.safetensors").exists()
    assert _logged(r.stdout + r.stderr, "action_loss")
    _assert_continued(out / "checkpoints" / "000034" / "training_state", step=34)


def _assert_continued(state_dir: Path, step: int) -> None:
    """LeRobot continued the run rather than restarting it: the step counter, AdamW's own step count
    and the scheduler all stand at `step` (a fresh run of the 4 extra steps would read 4)."""
    from safetensors.torch import load_file

    assert json.loads((state_dir / "training_step.json").read_text())["step"] == step
    optimizer = load_file(str(state_dir / "optimizer_state.safetensors"))
    counts = {float(v) for k, v in optimizer.items() if k.endswith("/step")}
    assert counts == {float(step)}, counts
    assert json.loads((state_dir / "scheduler_state.json").read_text())["last_epoch"] == step


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_accelerate_launch_two_cpu_processes(root, tmp_path):
    """LeRobot's accelerate path with 2 processes on the CPU: DDP over gloo (torchrun launcher)."""
    out = tmp_path / "ddp"
    r = run_cli(
        "accelerate",
        "launch",
        "--multi_gpu",
        "--num_processes=2",
        "--num_machines=1",
        "--mixed_precision=no",
        "--dynamo_backend=no",
        f"--main_process_port={_free_port()}",
        str(Path(sys.executable).parent / "lerobot-train"),
        *_train_args(root, out, steps=3, batch_size=2),
    )
    assert r.returncode == 0, _fail_message(r)
    log = r.stdout + r.stderr
    assert "Effective batch size: 2 x 2 = 4" in log
    assert len(_logged(log, "action_loss")) == 3
    ckpt = out / "checkpoints" / "000003"
    assert json.loads((ckpt / "training_state" / "training_step.json").read_text())["num_processes"] == 2
    assert (ckpt / "pretrained_model" / "model.safetensors").exists()
