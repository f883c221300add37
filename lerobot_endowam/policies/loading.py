"""Loading a saved LeRobot policy with its config options, as lerobot-eval loads it.

`load_saved_policy` gives the policy and its own pre- and post-processors from a `pretrained_model`
folder, its config with KEY=VALUE options parsed by LeRobot's own parser (what lerobot-eval's
`--policy.KEY=VALUE` goes through). `PolicyDriver` feeds such a policy the env's observations exactly
as lerobot-eval does, as a `endomotion.rollouts.Driver`: what a DAgger build or an on-policy report
drives the env with. The benchmark, the analysis tools and the commands load policies through here.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Any

import numpy as np

from ..plugin import register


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


def load_saved_policy(
    path: str | Path, device: str = "cpu", options: tuple[str, ...] = ()
) -> tuple[Any, Any, Any]:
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


def policy_config(
    policy_type: str, pretrained_path: str | Path | None, options: tuple[str, ...] = (), **fields: Any
) -> Any:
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


def env_batch(obs: dict, task: str) -> dict:
    """One env observation as lerobot-eval hands it to a policy's pre-processor: the registered env's
    layout (config.NestPixels: one named camera), `preprocess_observation`, a batch of one, the
    instruction as `task`."""
    from lerobot.envs.utils import preprocess_observation

    from lerobot_env_endoscope.config import CAMERA

    batch = preprocess_observation(
        {"pixels": {CAMERA: obs["pixels"][None]}, "agent_pos": obs["agent_pos"][None]}
    )
    batch["task"] = [task]
    return batch


class PolicyDriver:
    """A saved LeRobot policy (EndoWAM or any other) as a `rollouts.Driver`, fed exactly as
    lerobot-eval feeds it: the vector env's observation layout, `preprocess_observation`, the task
    string, the checkpoint's own pre- and post-processors, `select_action`."""

    def __init__(self, path: str | Path, device: str = "cpu", options: tuple[str, ...] = ()) -> None:
        import torch

        self.policy, self.pre, self.post = load_saved_policy(path, device, options)
        self._torch = torch

    def reset(self) -> None:
        self.policy.reset()

    def __call__(self, obs: dict, task: str) -> np.ndarray:
        with self._torch.inference_mode():
            action = self.post(self.policy.select_action(self.pre(env_batch(obs, task))))
        return np.asarray(action[0].cpu().numpy(), dtype=np.float64)


def policy_driver(path: str | Path, options: tuple[str, ...], task: str) -> PolicyDriver:
    """`PolicyDriver(path, options=options)` for any procedure (a policy reads the env's instruction):
    a module-level factory, so that a build's worker processes can receive it."""
    del task
    return PolicyDriver(path, options=options)
