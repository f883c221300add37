"""Table 4: parameters and control frequency of any LeRobot policy, measured the same way for all.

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
import functools
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..plugin import register

SEED = 1000  # first episode seed of the evaluation protocol; later episodes take SEED + 1, ...


def config_class(policy_type: str) -> type:
    """The registered PreTrainedConfig subclass of policy_type, or a ValueError naming the known ones."""
    import lerobot.policies  # noqa: F401  (registers LeRobot's own configs)
    from lerobot.configs.policies import PreTrainedConfig

    register()  # ours

    known = sorted(PreTrainedConfig.get_known_choices())
    if policy_type not in known:
        raise ValueError(f"Unknown policy type {policy_type!r}; known: {', '.join(known)}.")
    return PreTrainedConfig.get_choice_class(policy_type)


def checkpoint_dir(path: str | Path) -> Path:
    """A saved pretrained_model dir, checked early (lerobot's own error names neither)."""
    d = Path(path)
    if not d.is_dir():
        raise FileNotFoundError(f"Pretrained policy dir {d} does not exist.")
    if not (d / "config.json").is_file():
        nested = (d / "pretrained_model" / "config.json").is_file()
        hint = " (did you mean its pretrained_model/ subdir?)" if nested else ""
        raise FileNotFoundError(
            f"{d} has no config.json{hint}: pass a saved policy dir, e.g. lerobot-train's "
            "checkpoints/<step>/pretrained_model."
        )
    return d


def saved_config(path: str | Path, options: tuple[str, ...] = ()) -> Any:
    """The config of a saved pretrained_model dir, with `options` (KEY=VALUE, as lerobot-eval's
    --policy.KEY=VALUE; `policy_config`)."""
    from lerobot.configs.policies import PreTrainedConfig

    register()  # a saved config names its type: ours must be known
    d = checkpoint_dir(path)
    cfg = PreTrainedConfig.from_pretrained(d)
    return policy_config(cfg.type, d, options) if options else cfg


def load_saved_policy(path: str | Path, device: str = "cpu", options: tuple[str, ...] = ()) -> tuple[Any, Any, Any]:
    """(policy in eval mode, pre-processor, post-processor) of a saved pretrained_model dir, all on
    `device` (a GPU-trained checkpoint would otherwise load onto its training device), its config
    with `options` (`saved_config`)."""
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    d = checkpoint_dir(path)
    cfg = saved_config(d, options)
    cfg.device = device
    policy = get_policy_class(cfg.type).from_pretrained(d, config=cfg).eval()
    pre, post = make_pre_post_processors(
        cfg, pretrained_path=str(d), preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, pre, post


def env_config(task: str, image_size: int) -> Any:
    """The registered env config of ONE procedure (its own checks: task name, image size)."""
    from lerobot_env_endoscope.config import EndoscopeEnvConfig

    env_cfg = EndoscopeEnvConfig(task=task, image_size=image_size)
    if len(env_cfg.tasks) != 1:
        raise ValueError(f"One procedure per measurement; got task={task!r}.")
    return env_cfg


def policy_config(policy_type: str, pretrained_path: str | Path | None, options: tuple[str, ...] = (),
                  **fields: Any) -> Any:
    """The policy's config as lerobot-eval makes it: a saved folder's config.json, or the type's
    defaults with `fields`, and `options` (KEY=VALUE) parsed by LeRobot's own parser (draccus, what
    --policy.KEY=VALUE goes through: YAML values, the config's own checks). Raises ValueError."""
    from lerobot.configs.policies import PreTrainedConfig

    cls = config_class(policy_type)
    known = {f.name for f in dataclasses.fields(cls)}
    keys = [option.partition("=")[0] for option in options]
    for option, key in zip(options, keys, strict=True):
        if key.split(".")[0] not in known:
            raise ValueError(f"policy option {option!r}: {cls.__name__} has no field {key.split('.')[0]!r}")
        if keys.count(key) > 1:  # the parser would keep the last one silently
            raise ValueError(f"policy option {option!r}: {key} is given twice")
    path = None if pretrained_path is None else checkpoint_dir(pretrained_path)
    if path is None and not options:
        return cls(**fields)
    import draccus

    args = [f"--{option}" for option in options]
    try:
        if path is not None:
            return PreTrainedConfig.from_pretrained(path, cli_overrides=args)
        return draccus.parse(cls, args=[*(f"--{k}={v}" for k, v in fields.items()), *args])
    except (Exception, SystemExit) as e:  # draccus ends an unknown nested key in argparse's exit
        if not options:
            raise  # a saved config that does not parse: LeRobot's own error
        raise ValueError(f"policy options {list(options)}: LeRobot's parser refused them ({e})") from None


def canonical_options(pretrained_path: str | Path, options: tuple[str, ...]) -> tuple[str, ...]:
    """`options` (KEY=VALUE) for a saved policy folder, each written as its parsed config holds the
    value (JSON: `optimizer_lr=1e-3` and `optimizer_lr=.001` are both `optimizer_lr=0.001`,
    `noise_seed=07` is `noise_seed=7`), sorted by key (a key twice is refused): two ways of writing
    the same options give the same record.
    Raises ValueError as `policy_config` does."""
    cfg = saved_config(pretrained_path, options)
    out = []
    for key in sorted(option.partition("=")[0] for option in options):
        value = functools.reduce(getattr, key.split("."), cfg)
        out.append(f"{key}={value if isinstance(value, str) else json.dumps(value, default=str)}")
    return tuple(out)


def build_policy(policy_type: str, pretrained_path: str | Path | None, env_cfg: Any, device: str,
                 policy_options: tuple[str, ...] = ()):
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
        raise ValueError(f"steps must be >= 1, rounds >= 1 and warmup >= 0, got {steps=}, {rounds=}, {warmup=}.")
    config_class(policy_type)  # before the env: a typo fails in milliseconds
    if pretrained_path is not None:
        checkpoint_dir(pretrained_path)
    env_cfg = env_config(task, image_size)
    policy, pre, post = build_policy(policy_type, pretrained_path, env_cfg, device, policy_options)
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfg, policy_cfg=policy.config)
    vec = env_cfg.create_envs(n_envs=1)[env_cfg.type][0]
    try:
        windows = [timed_rollout(policy, pre, post, env_pre, env_post, vec, steps, warmup, device)
                   for _ in range(rounds)]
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
