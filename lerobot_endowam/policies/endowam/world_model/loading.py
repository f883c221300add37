"""Building the presets' diffusers models: the Cosmos transformer and the Wan VAE, pretrained from a
local folder or Hub id or randomly initialised, the preset-vs-weights check, and LoRA. Apart from
`model.py` because where weights come from is not what the model computes; diffusers and peft are
imported only when these are called.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn


def _diffusers() -> Any:
    """diffusers, imported on first use (LeRobot's own check names the extra that installs it)."""
    from lerobot.utils.import_utils import require_package

    require_package("diffusers", extra="diffusion")
    import diffusers

    return diffusers


def _is_local(path: str) -> bool:
    return Path(path).expanduser().exists()


def load_transformer(kwargs: dict, path: str | None, revision: str | None, dtype: torch.dtype) -> nn.Module:
    """The preset's `CosmosTransformer3DModel`: pretrained from `<path>/transformer` (a local folder
    or a Hub id; nothing is downloaded unless the user set the path), else randomly initialised."""
    diffusers = _diffusers()
    cls = diffusers.CosmosTransformer3DModel
    if path is None:
        return _cast(cls(**kwargs), dtype)
    model = cls.from_pretrained(
        path, subfolder="transformer", revision=None if _is_local(path) else revision, torch_dtype=dtype
    )
    _check_pretrained_config(model.config, kwargs, f"{path}/transformer")
    return model


def load_vae(kwargs: dict, path: str | None, revision: str | None, dtype: torch.dtype) -> nn.Module:
    diffusers = _diffusers()
    cls = diffusers.AutoencoderKLWan
    if path is None:
        return _cast(cls(**kwargs), dtype)
    return cls.from_pretrained(
        path, subfolder="vae", revision=None if _is_local(path) else revision, torch_dtype=dtype
    )


def _cast(model: nn.Module, dtype: torch.dtype) -> nn.Module:
    # diffusers warns on any .to(dtype), even a no-op one.
    return model if dtype == torch.float32 else model.to(dtype)


def _check_pretrained_config(loaded: Any, expected: dict, where: str) -> None:
    """The preset's numbers must match the weights', or H and LoRA would silently mean something else."""
    bad = {}
    for key, want in expected.items():
        have = loaded.get(key) if hasattr(loaded, "get") else getattr(loaded, key, None)
        if isinstance(have, list):
            have = tuple(have)
        if isinstance(want, list):
            want = tuple(want)
        if have != want:
            bad[key] = (have, want)
    if bad:
        lines = ", ".join(f"{k}: weights {h!r} vs preset {w!r}" for k, (h, w) in bad.items())
        raise ValueError(f"The transformer in {where} does not match the EndoWAM preset ({lines}).")


def add_lora(transformer: nn.Module, rank: int, alpha: float, targets: Sequence[str]) -> None:
    """Freeze the transformer and add peft LoRA adapters on `targets` (diffusers' `add_adapter`)."""
    try:
        from peft import LoraConfig
    except ImportError as e:  # pragma: no cover
        raise ImportError("LoRA on the Cosmos transformer needs peft (pip install peft).") from e
    transformer.requires_grad_(False)
    transformer.add_adapter(
        LoraConfig(r=rank, lora_alpha=alpha, target_modules=list(targets), init_lora_weights=True)
    )
