"""Importing the plugin changes no process-wide setting; the env's rendering defaults stay scoped."""

from __future__ import annotations

import json
import os
import subprocess
import sys

# Run in a fresh interpreter: this process has long imported everything.
# With the argument "env-only" it imports the env alone: enough to count the renderer's threads.
PROBE = r"""
import json, os, sys
full = sys.argv[1:] != ["env-only"]
# Third-party libraries first: what they set on import (torch, gymnasium) is theirs, not ours.
import gymnasium
if full:
    import torch, lerobot.configs.policies, lerobot.envs.configs, lerobot.policies.pretrained
before = dict(os.environ)
if full:
    import lerobot_policy_endowam  # the plugin entry module LeRobot discovers
    import lerobot_endowam.policies.endowam.modeling_endowam, lerobot_endowam.cli.endowam_benchmark, lerobot_endowam.cli.endowam_build_dataset
    import lerobot_endowam.cli.endowam_speed, lerobot_endowam.endomotion.closed_loop
from lerobot_env_endoscope.env import EndoscopeEnv
after_import = dict(os.environ)
env = EndoscopeEnv("ercp", image_size=64)
env.reset(seed=0)
frame = env.render()
after_render = dict(os.environ)
env.close()
def diff(a, b):
    # PYOPENGL_PLATFORM is MuJoCo's own: mujoco.egl sets it when it loads (not ours to undo).
    keys = (set(a) | set(b)) - {"PYOPENGL_PLATFORM"}
    return sorted(k for k in keys if a.get(k) != b.get(k))
print(json.dumps({"import": diff(before, after_import), "render": diff(before, after_render),
                  "threads": len(os.listdir("/proc/self/task")), "mean": float(frame.mean())}))
"""


def probe(*argv: str, **extra: str) -> dict:
    clean = {
        k: v
        for k, v in os.environ.items()
        if k not in ("MUJOCO_GL", "LP_NUM_THREADS", "HF_HUB_OFFLINE", "PYOPENGL_PLATFORM")
    }
    res = subprocess.run(
        [sys.executable, "-c", PROBE, *argv],
        env={**clean, **extra},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_import_and_render_leave_the_environment_unchanged():
    got = probe()  # a fresh interpreter without any of our variables set
    assert got["import"] == [] and got["render"] == []
    assert got["mean"] > 5.0  # the frame was rendered (headless EGL chosen without MUJOCO_GL set)


def test_the_scoped_llvmpipe_default_reaches_mesa_and_a_user_value_wins():
    # LP_NUM_THREADS=0: llvmpipe rasterises in the calling thread; a user's 2 adds its worker threads.
    # The env alone is imported (torch's own threads would only add the same count to both).
    default, user = probe("env-only"), probe("env-only", LP_NUM_THREADS="2")
    assert user["render"] == [] and default["render"] == []
    assert user["threads"] >= default["threads"] + 2, (default["threads"], user["threads"])


def test_the_env_only_commands_import_no_lerobot():
    """`lerobot_endowam` registers nothing on import (`lerobot_endowam.plugin.register` does, run by the
    entry module LeRobot discovers), so the expert's command starts without LeRobot's imports."""
    code = (
        "import sys, lerobot_endowam.cli.endowam_expert, lerobot_endowam.cli.endowam_speed, "
        "lerobot_endowam.benchmark.env_speed, lerobot_endowam.analysis.env_grid, lerobot_endowam.cli.endowam_analyze; "
        "print([m for m in sys.modules if m.split('.')[0] in ('lerobot', 'torch', 'draccus')])"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip() == "[]"
