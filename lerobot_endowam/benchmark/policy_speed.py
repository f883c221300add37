"""Table 4: parameters and control frequency of any LeRobot policy, timed the same way for all.

The policy drives the real endoscope env (the registered `endoscope` config's vector env, as in
lerobot-eval) and its actions are fed back; only the policy side of each step is timed, in
lerobot-eval's `rollout()` order: preprocess_observation -> env preprocessor -> policy
preprocessor -> select_action (inference mode) -> postprocessor -> env postprocessor -> numpy.
Env stepping, resets and reading the task string are not timed. Policies are built the way
lerobot-eval builds them: `make_policy(cfg, env_cfg=...)` and `make_pre_post_processors`.

Chunked policies run a model only on some select_action calls (an empty action queue); those are
found by counting `predict_action_chunk` calls (every LeRobot policy's select_action goes through
it) and give `inference_ms`. The timed window starts at a chunk boundary (the policy is reset
after the warmup), so `steps` a multiple of the policy's n_action_steps gives whole chunks.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..policies.loading import checkpoint_dir, config_class, policy_config

SEED = 1000  # first episode seed of the evaluation protocol; later episodes take SEED + 1, ...


def env_config(task: str, image_size: int) -> Any:
    """The registered env config of ONE procedure (its own checks: task name, image size)."""
    from lerobot_env_endoscope.config import EndoscopeEnvConfig

    env_cfg = EndoscopeEnvConfig(task=task, image_size=image_size)
    if len(env_cfg.tasks) != 1:
        raise ValueError(f"One procedure per measurement; got task={task!r}.")
    return env_cfg


def build_policy(
    policy_type: str,
    pretrained_path: str | Path | None,
    env_cfg: Any,
    device: str,
    policy_options: tuple[str, ...] = (),
):
    """(policy in eval mode, preprocessor, postprocessor), as lerobot-eval builds them (with its
    --policy.KEY=VALUE options, `policy_config`)."""
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    cls = config_class(policy_type)
    if pretrained_path is None:
        kwargs: dict[str, Any] = {"device": device}
        if "image_size" in {f.name for f in dataclasses.fields(cls)}:
            kwargs["image_size"] = env_cfg.image_size  # e.g. EndoWAM sizes its latent grid by it
        cfg = policy_config(policy_type, None, policy_options, **kwargs)
        path = None
    else:
        path = checkpoint_dir(pretrained_path)
        cfg = policy_config(policy_type, path, policy_options)
        if cfg.type != policy_type:
            raise ValueError(f"{path} holds a {cfg.type!r} policy, not {policy_type!r}.")
        cfg.pretrained_path, cfg.device = path, device
        check_image_size(cfg, env_cfg.image_size)
    policy = make_policy(cfg, env_cfg=env_cfg).eval()
    overrides = {"device_processor": {"device": device}, "rename_observations_processor": {"rename_map": {}}}
    if path is None:
        pre, post = make_pre_post_processors(cfg)
    else:
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(path), preprocessor_overrides=overrides)
    return policy, pre, post


def check_image_size(cfg: Any, image_size: int) -> None:
    """A policy trained on another camera size would fail deep inside its model: fail here."""
    from lerobot.configs import FeatureType

    for key, ft in (cfg.input_features or {}).items():
        if ft.type is FeatureType.VISUAL and tuple(ft.shape[-2:]) != (image_size, image_size):
            raise ValueError(
                f"The policy takes {key} of shape {tuple(ft.shape)}; the env renders {image_size}x{image_size}. "
                f"Pass image_size={ft.shape[-1]}."
            )


class _InferenceCounter:
    """Counts the policy's predict_action_chunk calls (one per model inference) on the instance."""

    def __init__(self, policy: Any) -> None:
        self.n, self._policy, self._inner = 0, policy, policy.predict_action_chunk
        policy.predict_action_chunk = self

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        self.n += 1
        return self._inner(*args, **kwargs)

    def remove(self) -> None:
        del self._policy.predict_action_chunk  # back to the class's method


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timed_rollout(policy, pre, post, env_pre, env_post, vec, n: int, warmup: int, device: str) -> dict:
    """Run warmup + n env steps; per timed step: policy-side seconds, select_action seconds and
    whether it ran an inference."""
    from lerobot.envs.utils import NEW_ROLLOUT_OPTION, preprocess_observation
    from lerobot.utils.constants import ACTION

    seed = SEED
    obs, _ = vec.reset(seed=[seed], options={NEW_ROLLOUT_OPTION: True})
    policy.reset()
    counter = _InferenceCounter(policy)
    total, select, inferred = [], [], []
    try:
        for i in range(warmup + n):
            if i == warmup:
                policy.reset()  # the timed window starts with an inference
            task = list(vec.call("task_description"))
            before = counter.n
            _sync(device)
            t0 = time.perf_counter()
            batch = preprocess_observation(obs)
            batch["task"] = task
            batch = pre(env_pre(batch))
            _sync(device)
            t1 = time.perf_counter()
            with torch.inference_mode():
                action = policy.select_action(batch)
            _sync(device)
            t2 = time.perf_counter()
            action = env_post({ACTION: post(action)})[ACTION].to("cpu").numpy()
            t3 = time.perf_counter()
            if i >= warmup:
                total.append(t3 - t0)
                select.append(t2 - t1)
                inferred.append(counter.n > before)
            obs, _, term, trunc, _ = vec.step(action)
            if term[0] or trunc[0]:  # a new episode, as lerobot-eval's next rollout would start it
                seed += 1
                obs, _ = vec.reset(seed=[seed], options={NEW_ROLLOUT_OPTION: True})
                policy.reset()
    finally:
        counter.remove()
    return {"total": np.array(total), "select": np.array(select), "inferred": np.array(inferred, dtype=bool)}


def _params(policy: torch.nn.Module) -> tuple[int, int]:
    params = list(policy.parameters())
    return sum(p.numel() for p in params), sum(p.numel() for p in params if p.requires_grad)


def _device_name(device: str) -> str:
    if device.startswith("cuda"):
        return torch.cuda.get_device_name(torch.device(device))
    return f"CPU, {torch.get_num_threads()} torch threads"


def policy_speed(
    policy_type: str,
    pretrained_path: str | Path | None,
    task: str = "ureteroscopy",
    steps: int = 60,
    warmup: int = 8,
    image_size: int = 128,
    device: str = "cpu",
    rounds: int = 1,
    policy_options: tuple[str, ...] = (),
) -> dict:
    """Parameters and control rate of one policy in the endoscope env (see the module docstring).

    rounds > 1 times that many windows of `steps` on the same policy and env and reports the
    fastest (other work on the machine only ever slows a window down); `rounds_actions_per_s`
    lists every window's rate.

    -> {params, trainable_params, actions_per_s, inference_ms, device, threads} plus device_name,
    steps, inferences (model inferences in the timed steps), policy_ms (mean policy-side time of a
    step) and image_size. inference_ms: mean select_action time of the calls that ran a model."""
    from lerobot.envs.factory import make_env_pre_post_processors

    if steps < 1 or warmup < 0 or rounds < 1:
        raise ValueError(
            f"steps must be >= 1, rounds >= 1 and warmup >= 0, got {steps=}, {rounds=}, {warmup=}."
        )
    config_class(policy_type)  # before the env: a typo fails in milliseconds
    if pretrained_path is not None:
        checkpoint_dir(pretrained_path)
    env_cfg = env_config(task, image_size)
    policy, pre, post = build_policy(policy_type, pretrained_path, env_cfg, device, policy_options)
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    vec = env_cfg.create_envs(n_envs=1)[env_cfg.type][0]
    try:
        windows = [
            timed_rollout(policy, pre, post, env_pre, env_post, vec, steps, warmup, device)
            for _ in range(rounds)
        ]
    finally:
        vec.close()
    t = min(windows, key=lambda w: float(w["total"].sum()))
    params, trainable = _params(policy)
    inferences = int(t["inferred"].sum())
    return {
        "params": params,
        "trainable_params": trainable,
        "actions_per_s": steps / float(t["total"].sum()),
        "inference_ms": 1e3 * float(t["select"][t["inferred"]].mean()) if inferences else math.nan,
        "device": device,
        "threads": torch.get_num_threads(),
        "device_name": _device_name(device),
        "steps": steps,
        "inferences": inferences,
        "policy_ms": 1e3 * float(t["total"].mean()),
        "image_size": image_size,
        "rounds_actions_per_s": [round(steps / float(w["total"].sum()), 1) for w in windows],
        **({"policy_options": list(policy_options)} if policy_options else {}),
    }
