"""EndoWAM as a LeRobot policy: `EndoWAMPolicy` around the plain module `core.EndoWAM`.

Like LeRobot's `ACTPolicy` around `ACT`, the policy holds the model as `self.model` and keeps
LeRobot's side: the config and what it learns from the dataset (its n_bins check, the balanced
class weights), the action queue (`select_action`, `predict_action_chunk`, `reset`), the bins back
to commands (`decode`), the batch checks with their messages, the optimiser's parameters and
checkpoints. The world model, the action expert, the grounding branch, H and the losses are the
model's (core.py).

Checkpoints: `model.safetensors` holds the trainable weights plus anything that cannot be rebuilt
(random-init world models), with the architecture (`EndoWAMConfig.architecture`) in its metadata.
Frozen weights loaded from `world_model_path` (the Wan VAE; the Cosmos transformer under LoRA) are
left out and reloaded from that path. Loading checks the file, its format (CHECKPOINT_FORMAT), the
architecture, keys and shapes and fails with a clear error, because LeRobot's `from_pretrained`
loads non-strictly.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE
from torch import Tensor

from lerobot_endowam.endomotion.schema import ACTION, TARGET_OBB, TARGET_VALID
from lerobot_endowam.precision import cpu_has_bfloat16  # read from here by the tests and the benchmark

from .action_expert import AXES
from .configuration_endowam import EndoWAMConfig
from .core import EndoWAM, action_labels, build_world_model, chunk_labels, task_list
from .world_model import Features, WanVAEEncoder

ARCH_PREFIX = "endowam."
# Version of the checkpoint layout (state-dict keys and what the weights were trained to read),
# written as endowam.format: the core module `EndoWAM`'s weights under the policy's `model.`.
CHECKPOINT_FORMAT = "3"
# The state-dict prefix of the core module in the policy.
MODEL_PREFIX = "model."
CLASS_WEIGHT_RANGE = (0.25, 4.0)


def check_dataset_bins(dataset_meta: Any, n_bins: int) -> None:
    """An EndoMotion build records its n_bins (meta/endomotion_build.json); its labels are that
    many bins per axis, so training another n_bins on it is refused."""
    root = getattr(dataset_meta, "root", None)
    build = Path(root) / "meta" / "endomotion_build.json" if root else None
    if build is None or not build.is_file():
        return
    built = json.loads(build.read_text()).get("plan", {}).get("bins")
    if built is not None and int(built) != n_bins:
        raise ValueError(
            f"This EndoMotion dataset ({root}) was built with {built} action bins per axis but the policy has "
            f"n_bins={n_bins}. Train with --policy.n_bins={built}, or rebuild the dataset with "
            f"endowam-build-dataset --bins {n_bins}."
        )


def balanced_class_weights(dataset_meta: Any, n_bins: int) -> list[list[float]] | None:
    """Inverse bin frequencies per axis over the valid labels of a LeRobotDataset's parquet files,
    normalised so that the average label weighs 1, clipped to CLASS_WEIGHT_RANGE."""
    root = getattr(dataset_meta, "root", None)
    files = sorted((Path(root) / "data").glob("**/*.parquet")) if root else []
    if not files:
        return None
    import pyarrow.parquet as pq

    counts = np.zeros((len(AXES), n_bins))
    for f in files:
        column = pq.read_table(f, columns=[ACTION]).column(ACTION).combine_chunks()
        action = torch.from_numpy(column.flatten().to_numpy().reshape(-1, len(AXES)).astype(np.float32))
        bins, valid = (t.numpy() for t in action_labels(action, n_bins))
        for a in range(len(AXES)):
            counts[a] += np.bincount(bins[valid[:, a] > 0.5, a], minlength=n_bins)[:n_bins]
    total = counts.sum(axis=1, keepdims=True)
    weights = total / (n_bins * np.maximum(counts, 1.0))
    return np.clip(weights, *CLASS_WEIGHT_RANGE).round(4).tolist()


class EndoWAMPolicy(PreTrainedPolicy):
    """Grounded World-Action Model as a LeRobot policy; the model itself is `self.model` (`EndoWAM`)."""

    config_class = EndoWAMConfig
    name = "endowam"
    # Blocks that FSDP shards as units; accelerate's transformer auto-wrap reads `_no_split_modules`.
    _no_split_modules = ["CosmosTransformerBlock", "TransformerDecoderLayer"]
    _fsdp_wrap_modules = _no_split_modules

    def __init__(
        self, config: EndoWAMConfig, dataset_stats: Any = None, dataset_meta: Any = None, **kwargs: Any
    ):
        # make_policy passes dataset_stats= and dataset_meta=; the stats live in the processor.
        super().__init__(config)
        config.validate_features()
        self.config = config
        if dataset_meta is not None:
            check_dataset_bins(dataset_meta, config.n_bins)
        if config.action_class_weights is None and config.balance_action_classes and dataset_meta is not None:
            config.action_class_weights = balanced_class_weights(dataset_meta, config.n_bins)
        self.model = EndoWAM(config)  # reads config.action_class_weights
        if config.use_amp and torch.device(config.device or "cpu").type == "cpu" and not cpu_has_bfloat16():
            logging.warning(
                "EndoWAM use_amp on a CPU without bfloat16 arithmetic (no AVX512-BF16/AMX; this one: %s): torch "
                "emulates bfloat16 here, which makes training and evaluation several times slower than float32. "
                "Set --policy.use_amp=false on this machine.",
                torch.backends.cpu.get_cpu_capability(),
            )
        if config.compile_model:
            self.model.compile_blocks(config.compile_mode)
        from lerobot_env_endoscope.steering import bin_centres

        centres = torch.from_numpy(bin_centres(config.n_bins).astype(np.float32))
        self.register_buffer("bin_centres", centres, persistent=False)
        self._frozen_keys = self._pretrained_frozen_keys()
        self.reset()

    def _pretrained_frozen_keys(self) -> frozenset[str]:
        """State-dict keys reloaded from world_model_path, hence kept out of model.safetensors."""
        if self.config.world_model_path is None:
            return frozenset()
        prefixes = []
        if isinstance(self.model.world_model.encoder, WanVAEEncoder):
            prefixes.append(MODEL_PREFIX + "world_model.encoder.vae.")
        if self.config.lora_rank > 0:
            prefixes.append(MODEL_PREFIX + "world_model.backbone.transformer.")
        return frozenset(k for k in self.state_dict() if k.startswith(tuple(prefixes)) and ".lora_" not in k)

    # --- PreTrainedPolicy interface ----------------------------------------------------------
    def get_optim_params(self) -> list[Tensor]:
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        self._action_queue: deque[Tensor] = deque([], maxlen=self.config.n_action_steps)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        """(B, chunk_size, 3) continuous commands, decoded from the bins (`decode`)."""
        return self.decode(self.predict_logits(batch))

    def decode(self, logits: Tensor) -> Tensor:
        """(..., n_bins) logits -> (...) commands: the argmax bin's centre, or with
        `action_decoding="expectation"` the probability-weighted mean of the bin centres."""
        if self.config.action_decoding == "expectation":
            # In float32 also inside lerobot-eval's autocast (use_amp): a bfloat16 matrix product
            # here would hand lerobot-eval a bfloat16 action, which numpy cannot take.
            with torch.autocast(self.bin_centres.device.type, enabled=False):
                return logits.float().softmax(-1) @ self.bin_centres
        return self.bin_centres[logits.argmax(-1)]

    @torch.no_grad()
    def predict_logits(self, batch: dict[str, Any]) -> Tensor:
        """The inference path up to the bins: (B, chunk_size, 3, n_bins) float32 logits of a
        (preprocessed) batch."""
        with self.precision():  # features() enters it too: nested, the same
            return self.model.action_logits(*self.features(batch)).float()

    def actions(self, feats: Features, state: Tensor | None = None) -> Tensor:
        """Action expert on H -> (B, chunk_size, 3) continuous commands (`decode`)."""
        with self.precision():
            return self.decode(self.model.action_logits(feats, state).float())

    def precision(self) -> contextlib.AbstractContextManager:
        """What every pass of the model runs under: with `use_amp` bfloat16 autocast (float32
        weights), on a CPU also torch's math SDPA kernel (the bfloat16 flash kernel's backward is
        slow there); without it nothing. Nested inside lerobot-eval's own autocast it is the same."""
        if not self.config.use_amp:
            return contextlib.nullcontext()
        device = self.bin_centres.device.type
        stack = contextlib.ExitStack()
        stack.enter_context(torch.autocast(device, dtype=torch.bfloat16))
        if device == "cpu":
            from torch.nn.attention import SDPBackend, sdpa_kernel

            stack.enter_context(sdpa_kernel([SDPBackend.MATH]))
        return stack

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        if len(self._action_queue) == 0:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()

    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        """L = L_action + lambda_v L_video + lambda_r L_ground, each logged on its own (`EndoWAM.forward`)."""
        if reduction != "mean":
            raise NotImplementedError(
                "EndoWAM's losses are masked means over the batch; reduction='none' is not supported."
            )
        self._check_training_batch(batch)
        with self.precision():
            return self.model(batch)

    def features(self, batch: dict[str, Any]) -> tuple[Features, Tensor | None]:
        """The inference pass's H (fixed noise seed) and the normalised state the action expert
        reads with it (None without `use_state`), for a preprocessed batch: what attention maps
        and probes read. `predict_logits` is the action expert on exactly these."""
        self._check_observation(batch)
        with self.precision():
            return self.model.features(batch)

    def conditioning(
        self, batch: dict[str, Any], training: bool = False
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """Clean conditioning latents (B, C, n_cond, h, w) and the text context of the batch."""
        self._check_observation(batch, state=self.config.state_in_world_model)  # the DiT reads it then
        with self.precision():
            return self.model.conditioning(batch, training)

    @property
    def n_generated(self) -> int:
        """Latent frames the world model generates: the future frames (+ their crops for fg_gen)."""
        return self.model.n_generated

    # --- batch checks ------------------------------------------------------------------------
    def _check_observation(self, batch: dict[str, Any], state: bool = True) -> Tensor:
        """What every pass reads: the camera, one instruction per sample, the state (`use_state`)."""
        frames = self._camera(batch)
        self._tasks(batch, frames.shape[0])
        if state and self.config.use_state:
            self._require(batch, [OBS_STATE])
        return frames

    def _check_training_batch(self, batch: dict[str, Any]) -> None:
        """What `EndoWAM.forward` reads on top of the observation: the frames at the delta indices,
        the action chunk and the target annotations when the config trains on them."""
        cfg = self.config
        frames = self._camera(batch)
        if frames.ndim != 5:
            delta = cfg.observation_delta_indices
            raise ValueError(
                f"Training needs {cfg.image_key} at the config's observation_delta_indices ({delta}), i.e. "
                "a (B, T, 3, H, W) batch from a LeRobotDataset loaded with the policy's delta timestamps "
                "(lerobot-train does this)."
            )
        self._require(batch, [ACTION] + ([TARGET_OBB, TARGET_VALID] if cfg.uses_target_annotations else []))
        action = batch[ACTION]
        if action.ndim != 3 or tuple(action.shape[1:]) != (cfg.chunk_size, 3):
            raise ValueError(
                f"Training needs the action chunk {ACTION} as (B, chunk_size={cfg.chunk_size}, 3), loaded at "
                f"action_delta_indices; got shape {tuple(action.shape)}."
            )
        self._check_observation(batch)

    def _camera(self, batch: dict[str, Any]) -> Tensor:
        key, s = self.config.image_key, self.config.image_size
        if key not in batch:
            cams = sorted(k for k in batch if k.startswith("observation.image") and not k.endswith("_is_pad"))
            raise ValueError(f"EndoWAM needs the camera {key!r} in the batch; got cameras {cams or 'none'}.")
        img = batch[key]
        if img.ndim not in (4, 5) or tuple(img.shape[-3:]) != (3, s, s):
            raise ValueError(
                f"EndoWAM expects {key} as (B, 3, {s}, {s}) or (B, T, 3, {s}, {s}) images in [0, 1]; got shape "
                f"{tuple(img.shape)}. Match --policy.image_size to the camera (e.g. --env.image_size={s})."
            )
        return img

    @staticmethod
    def _tasks(batch: dict[str, Any], b: int) -> list[str]:
        task = batch.get("task")
        if task is None:
            raise ValueError(
                "EndoWAM follows a language instruction: the batch needs 'task' (LeRobotDataset frames and "
                "lerobot-eval's env observations carry it)."
            )
        tasks = task_list(batch, b)
        if len(tasks) != b or not all(t.strip() for t in tasks):
            raise ValueError(f"EndoWAM needs one non-empty instruction per sample ({b}); got {tasks!r}.")
        return tasks

    @staticmethod
    def _require(batch: dict[str, Any], keys: list[str]) -> None:
        missing = [k for k in keys if k not in batch]
        if missing:
            raise ValueError(
                f"EndoWAM training batch lacks {missing}: train on an EndoMotion dataset (schema.py)."
            )

    # --- checkpoints ---------------------------------------------------------------------------
    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        from huggingface_hub import save_torch_state_dict

        self.config._save_pretrained(save_directory)
        model = self.module if hasattr(self, "module") else self
        state = state_dict if state_dict is not None else model.state_dict()
        state = {k: v for k, v in state.items() if k not in self._frozen_keys}
        metadata = {ARCH_PREFIX + k: v for k, v in self.config.architecture().items()}
        metadata[ARCH_PREFIX + "format"] = CHECKPOINT_FORMAT
        total = sum(t.numel() * t.element_size() for t in state.values())
        save_torch_state_dict(state, str(save_directory), metadata=metadata, max_shard_size=max(total, 1))

    @classmethod
    def _load_as_safetensor(
        cls, model: EndoWAMPolicy, model_file: str, map_location: str, strict: bool
    ) -> EndoWAMPolicy:
        """Strict in every case: a readable file, architecture, format, key set (less the frozen
        pretrained keys) and shapes."""
        from safetensors import SafetensorError, safe_open
        from safetensors.torch import load_file

        try:
            with safe_open(model_file, framework="pt") as f:
                metadata = f.metadata() or {}
            model._check_architecture(metadata, model_file)
            state = load_file(model_file, device="cpu")
        except SafetensorError as e:
            raise RuntimeError(
                f"{model_file} is damaged: it is truncated or not a safetensors file ({e}). Get it again: "
                "re-download the checkpoint (hf download <repo_id> --local-dir <dir>) or re-clone "
                "the repository with git (git lfs pull where it uses Git LFS), or retrain it."
            ) from e
        expected = {k: v for k, v in model.state_dict().items() if k not in model._frozen_keys}
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        shapes = sorted(
            k for k in set(expected) & set(state) if tuple(expected[k].shape) != tuple(state[k].shape)
        )
        if missing or unexpected or shapes:
            raise RuntimeError(
                f"{model_file} does not fit this EndoWAM model: {len(missing)} missing keys {missing[:5]}, "
                f"{len(unexpected)} unexpected {unexpected[:5]}, {len(shapes)} with other shapes {shapes[:5]}."
            )
        model.load_state_dict(state, strict=False)
        return model

    def _check_architecture(self, metadata: dict[str, str], model_file: str) -> None:
        """Refuses a checkpoint of another architecture or of another format than CHECKPOINT_FORMAT."""
        saved = {k[len(ARCH_PREFIX) :]: v for k, v in metadata.items() if k.startswith(ARCH_PREFIX)}
        if not saved:
            raise RuntimeError(f"{model_file} is not an EndoWAM checkpoint (no {ARCH_PREFIX}* metadata).")
        fmt = saved.pop("format", "1")
        if fmt != CHECKPOINT_FORMAT:
            if fmt.isdigit() and int(fmt) > int(CHECKPOINT_FORMAT):
                raise RuntimeError(
                    f"{model_file} is in EndoWAM checkpoint format {fmt}, newer than the format "
                    f"{CHECKPOINT_FORMAT} this lerobot-endowam reads: update lerobot-endowam to load it."
                )
            raise RuntimeError(
                f"{model_file} is in EndoWAM checkpoint format {fmt}, an older or unknown one; this "
                f"lerobot-endowam reads format {CHECKPOINT_FORMAT} only. Download the checkpoint again "
                "(the shipped checkpoints/ and their Hub copies are in the current format) or retrain it "
                "with this version."
            )
        ours = self.config.architecture()
        diff = [name for name in sorted(set(saved) | set(ours)) if saved.get(name) != ours.get(name)]
        if diff:
            lines = "; ".join(
                f"{n}: checkpoint {_short(saved.get(n))} vs config {_short(ours.get(n))}" for n in diff
            )
            raise RuntimeError(
                f"The checkpoint {model_file} was trained with another EndoWAM architecture ({lines}). "
                "Load it with its own config (--policy.path=<checkpoint>/pretrained_model, or "
                "EndoWAMPolicy.from_pretrained(<dir>) without config=), or train this config from scratch."
            )


def _short(value: str | None, limit: int = 120) -> str:
    if value is None:
        return "<absent>"
    with contextlib.suppress(ValueError):  # not JSON: shown as it is
        value = json.dumps(json.loads(value))
    return value if len(value) <= limit else value[: limit - 3] + "..."


# Importable from here as before the core module (core.py) held them.
__all__ = [
    "CHECKPOINT_FORMAT",
    "EndoWAM",
    "EndoWAMPolicy",
    "action_labels",
    "balanced_class_weights",
    "build_world_model",
    "check_dataset_bins",
    "chunk_labels",
]
