"""EndoWAM as a LeRobot policy: `forward` (the three losses), `predict_action_chunk`, `select_action`.

One code path for H (`_features`): encode the current frame (plus the EG crop), embed the task
string, run the world model's single pass. Training adds, on top of the same H, the video
co-training loss (a second, full pass at a random flow time) and the grounding loss; inference adds
only the action expert and the bin-centre lookup. Nothing at inference decodes frames or touches the
grounding branch (`tests/policies/endowam/test_endowam_policy.py` counts the calls).

Checkpoints: `model.safetensors` holds the trainable weights plus anything that cannot be rebuilt
(random-init world models), with the architecture (`EndoWAMConfig.architecture`) in its metadata.
Frozen weights loaded from `world_model_path` (the Wan VAE; the Cosmos transformer under LoRA) are
left out and reloaded from that path. Loading checks architecture, keys and shapes and fails with
a clear error, because LeRobot's `from_pretrained` loads non-strictly.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE
from torch import Tensor

from lerobot_endowam.endomotion.labels import LOST_COMMAND
from lerobot_endowam.endomotion.schema import ACTION, PHASE, TARGET_OBB, TARGET_VALID

from .action_expert import AXES, ActionExpert, action_loss, axis_accuracy
from .configuration_endowam import EndoWAMConfig
from .grounding import GroundingDiT, OBBHead, crop_obb, detector_boxes
from .world_model import (
    BlockDCTEncoder,
    CosmosBackbone,
    CosmosPromptEmbedder,
    Features,
    HashedTextEmbedder,
    WanVAEEncoder,
    WorldModel,
    add_lora,
    load_transformer,
    load_vae,
)

ARCH_PREFIX = "endowam."
# Version of the checkpoint layout (state-dict keys and what the weights were trained to read).
# 2: labels from the action chunk, 5 bins by default, state input; written as endowam.format.
CHECKPOINT_FORMAT = "2"
CLASS_WEIGHT_RANGE = (0.25, 4.0)


def build_world_model(cfg: EndoWAMConfig) -> WorldModel:
    """The preset's world model; pretrained parts from `cfg.world_model_path` when it is set."""
    dtype = getattr(torch, cfg.dtype)
    path, rev = cfg.world_model_path, cfg.world_model_revision
    transformer = load_transformer(cfg.transformer_kwargs, path, rev, dtype)
    if cfg.lora_rank > 0:
        add_lora(transformer, cfg.lora_rank, cfg.lora_alpha, cfg.lora_targets)
    backbone = CosmosBackbone(transformer, fps=cfg.rope_fps, gradient_checkpointing=cfg.gradient_checkpointing)
    encoder = BlockDCTEncoder() if cfg.encoder == "dct" else WanVAEEncoder(load_vae(cfg.vae, path, rev, dtype))
    if encoder.z_dim + 1 != int(cfg.transformer_kwargs["in_channels"]):
        raise ValueError(
            f"The transformer takes {cfg.transformer_kwargs['in_channels']} input channels but the {cfg.encoder} "
            f"encoder gives {encoder.z_dim} latent channels (+1 condition mask)."
        )
    if cfg.text_encoder == "hashed":
        text = HashedTextEmbedder(cfg.text_dim, cfg.text_max_tokens)
    else:
        if path is None:
            raise ValueError(
                "text_encoder='cosmos' embeds instructions with Cosmos' Qwen2.5-VL, which needs "
                "--policy.world_model_path (a local folder or a Hub id); or use --policy.text_encoder=hashed."
            )
        text = CosmosPromptEmbedder(path, rev, cfg.text_max_tokens, dtype)
    return WorldModel(encoder, backbone, text, cfg.feature_block, cfg.tau_v, cfg.cond_timestep)


def action_labels(action: Tensor, n_bins: int) -> tuple[Tensor, Tensor]:
    """Continuous commands (..., 3) -> per-axis bin indices (..., 3) long and validity (..., 3) float.

    The same numbers as EndoMotion's stored `observation.action_bins` / `action_valid`
    (`steering.to_bins`, `labels.is_lost`), computed from the `action` chunk so that training needs
    no label feature at every chunk index."""
    from lerobot_env_endoscope.steering import bin_edges

    # In float64 like np.digitize: a float32 command at an edge (-1/3) then lands where to_bins put it.
    edges = torch.as_tensor(bin_edges(n_bins), dtype=torch.float64, device=action.device)
    bins = torch.bucketize(action.double().contiguous(), edges, right=True)
    lost = (action == torch.as_tensor(LOST_COMMAND, dtype=action.dtype, device=action.device)).all(-1)
    return bins, (~lost)[..., None].expand_as(bins).float()


def chunk_labels(batch: dict[str, Any], n_bins: int) -> tuple[Tensor, Tensor]:
    """`action_labels` of a batch's action chunk, masked where the chunk runs past the episode."""
    labels, valid = action_labels(batch[ACTION].float(), n_bins)
    pad = batch.get(f"{ACTION}_is_pad")
    if pad is not None:
        valid = valid * (~pad.bool())[..., None].float()
    return labels, valid


def check_dataset_bins(dataset_meta: Any, n_bins: int) -> None:
    """An EndoMotion build records its n_bins (meta/endomotion_build.json); the labelling rule was
    measured executed at that many bins, so training another n_bins on it is refused."""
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
    """Grounded World-Action Model: video-DiT features from one denoising pass -> action chunk."""

    config_class = EndoWAMConfig
    name = "endowam"
    # Blocks that FSDP shards as units; accelerate's transformer auto-wrap reads `_no_split_modules`.
    _no_split_modules = ["CosmosTransformerBlock", "TransformerDecoderLayer"]
    _fsdp_wrap_modules = _no_split_modules

    def __init__(self, config: EndoWAMConfig, dataset_stats: Any = None, dataset_meta: Any = None, **kwargs: Any):
        # make_policy passes dataset_stats= and dataset_meta=; the stats live in the processor.
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.world_model = build_world_model(config)
        state_dim = config.input_features[OBS_STATE].shape[0] if config.use_state else None
        self.action_expert = ActionExpert(
            self.world_model.dim, config.chunk_size, config.n_bins, config.expert_dim, config.expert_layers,
            config.expert_heads, config.expert_dropout, state_dim,
        )  # fmt: skip
        self.grounding = self._build_grounding()
        # Training only, like the grounding branch: the current task region's box regressed from H.
        self.box_head = OBBHead(self.world_model.dim, 1) if config.lambda_box > 0 else None
        if dataset_meta is not None:
            check_dataset_bins(dataset_meta, config.n_bins)
        if config.action_class_weights is None and config.balance_action_classes and dataset_meta is not None:
            config.action_class_weights = balanced_class_weights(dataset_meta, config.n_bins)
        weights = config.action_class_weights or [[1.0] * config.n_bins for _ in AXES]
        self.register_buffer("class_weights", torch.tensor(weights, dtype=torch.float32), persistent=False)
        from lerobot_env_endoscope.steering import bin_centres

        centres = torch.from_numpy(bin_centres(config.n_bins).astype(np.float32))
        self.register_buffer("bin_centres", centres, persistent=False)
        self._delta = config.observation_delta_indices
        self._frozen_keys = self._pretrained_frozen_keys()
        self.reset()

    def _build_grounding(self) -> torch.nn.Module | None:
        cfg = self.config
        if cfg.variant == "fg":
            kw = {**cfg.grounding_dit_kwargs}
            kw["in_channels"] = kw["out_channels"] = self.world_model.encoder.z_dim
            return GroundingDiT(self.world_model.dim, kw, cfg.grounding_tokens, cfg.grounding_steps)
        if cfg.variant == "cg":
            return OBBHead(self.world_model.dim, cfg.n_future_latents)
        return None

    def _pretrained_frozen_keys(self) -> frozenset[str]:
        """State-dict keys reloaded from world_model_path, hence kept out of model.safetensors."""
        if self.config.world_model_path is None:
            return frozenset()
        prefixes = []
        if isinstance(self.world_model.encoder, WanVAEEncoder):
            prefixes.append("world_model.encoder.vae.")
        if self.config.lora_rank > 0:
            prefixes.append("world_model.backbone.transformer.")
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
            return logits.softmax(-1) @ self.bin_centres
        return self.bin_centres[logits.argmax(-1)]

    @torch.no_grad()
    def predict_logits(self, batch: dict[str, Any]) -> Tensor:
        """The inference path up to the bins: (B, chunk_size, 3, n_bins) logits of a (preprocessed) batch."""
        return self.action_expert(*self.features(batch))

    def actions(self, feats: Features, state: Tensor | None = None) -> Tensor:
        """Action expert on H -> (B, chunk_size, 3) continuous commands (`decode`)."""
        return self.decode(self.action_expert(feats, state))

    @torch.no_grad()
    def select_action(self, batch: dict[str, Any], **kwargs: Any) -> Tensor:
        if len(self._action_queue) == 0:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()

    def forward(self, batch: dict[str, Any], reduction: str = "mean") -> tuple[Tensor, dict[str, float]]:
        """L = L_action + lambda_v L_video + lambda_r L_ground, each logged on its own."""
        if reduction != "mean":
            raise NotImplementedError(
                "EndoWAM's losses are masked means over the batch; reduction='none' is not supported."
            )
        cfg = self.config
        frames = self._camera(batch)
        if frames.ndim != 5:
            raise ValueError(
                f"Training needs {cfg.image_key} at the config's observation_delta_indices ({self._delta}), i.e. "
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
        pad = self._pad_mask(batch, frames)
        feats, conditioning = self._features(batch, training=True)

        labels, mask = chunk_labels(batch, cfg.n_bins)
        logits = self.action_expert(feats, self._state(batch))
        phase_w = self._phase_weights(batch)  # (B,): how much each sample counts in the supervised losses
        loss_action = action_loss(logits, labels, mask * phase_w[:, None, None], self.class_weights)

        targets = self._future_targets(batch, frames, pad) if cfg.uses_target_annotations else None
        zero = loss_action.new_zeros(())
        loss_video, loss_ground = zero, zero
        if cfg.lambda_video > 0 or cfg.variant == "fg_gen":
            loss_video, loss_ground = self._video_loss(frames, pad, conditioning, targets)  # fg_gen: crop part
        loss = loss_action + cfg.lambda_video * loss_video
        if cfg.variant in ("fg", "cg"):
            loss_ground = self._grounding_loss(feats, targets)
            loss = loss + cfg.lambda_ground * loss_ground
        loss_box = zero
        if self.box_head is not None:
            seen = (self._flag(batch, TARGET_VALID)[:, :1] > 0.5) & ~pad[:, :1]
            loss_box = self.box_head(feats, batch[TARGET_OBB][:, :1].float(), seen.float() * phase_w[:, None])
            loss = loss + cfg.lambda_box * loss_box
        info = {
            "action_loss": float(loss_action.detach()),
            "video_loss": float(loss_video.detach()),
            "ground_loss": float(loss_ground.detach()),
            "box_loss": float(loss_box.detach()),
            **axis_accuracy(logits.detach(), labels, mask),
        }
        return loss, info

    # --- the shared path -----------------------------------------------------------------------
    def conditioning(self, batch: dict[str, Any], training: bool = False) -> tuple[Tensor, Tensor, Tensor | None]:
        """Clean conditioning latents (B, C, n_cond, h, w) and the text context of the batch."""
        cfg, wm = self.config, self.world_model
        frames = self._camera(batch)
        current = frames[:, 0] if frames.ndim == 5 else frames
        cond = wm.encoder.encode_images(current)[:, :, None]
        if cfg.variant == "eg":
            crop = crop_obb(current, self._eg_boxes(batch, current, training), cfg.image_size)
            cond = torch.cat([wm.encoder.encode_images(crop)[:, :, None], cond], dim=2)
        context, context_mask = wm.text_context(self._tasks(batch, current.shape[0]), current.device)
        return cond, context, context_mask

    def features(self, batch: dict[str, Any]) -> tuple[Features, Tensor | None]:
        """The inference pass's H (fixed noise seed) and the normalised state the action expert
        reads with it (None without `use_state`), for a preprocessed batch: what attention maps
        and probes read. `predict_logits` is the action expert on exactly these."""
        feats, _ = self._features(batch, training=False)
        return feats, self._state(batch)

    def _features(self, batch: dict[str, Any], training: bool) -> tuple[Features, tuple]:
        """H from the single pass, identical in training and inference except for the noise:
        inference draws it from a fixed seed (reproducible actions), training fresh each step."""
        cond, context, context_mask = conditioning = self.conditioning(batch, training)
        generator = None
        if not training and self.config.noise_seed is not None:
            generator = torch.Generator().manual_seed(self.config.noise_seed)
        feats = self.world_model.features(cond, self.n_generated, context, context_mask, generator=generator)
        return feats, conditioning

    @property
    def n_generated(self) -> int:
        """Latent frames the world model generates: the future frames (+ their crops for fg_gen)."""
        n = self.config.n_future_latents
        return 2 * n if self.config.variant == "fg_gen" else n

    def _eg_boxes(self, batch: dict[str, Any], current: Tensor, training: bool) -> Tensor:
        boxes = detector_boxes(current)
        if training and self.config.eg_source == "annotation":
            obb, ok = batch[TARGET_OBB][:, 0], self._flag(batch, TARGET_VALID)[:, 0] > 0.5
            boxes = torch.where(ok[:, None], obb.to(boxes), boxes)
        return boxes

    def _future_targets(self, batch: dict[str, Any], frames: Tensor, pad: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Grounding supervision at the target offsets: frames (B, n, 3, H, W), boxes (B, n, 5) and
        u_n (B, n) = target detected in that frame and the frame inside the episode."""
        idx = [self._delta.index(o) for o in self.config.target_offsets]
        u = (self._flag(batch, TARGET_VALID)[:, idx] > 0.5) & ~pad[:, idx]
        return frames[:, idx], batch[TARGET_OBB][:, idx].float(), u.float()

    def _video_loss(
        self, frames: Tensor, pad: Tensor, conditioning: tuple, targets: tuple | None
    ) -> tuple[Tensor, Tensor]:
        """L_video over the generated latents, and its part on the target crops (fg_gen's grounding).

        Estimated on the first ceil(video_batch_fraction * B) samples (a random subset: the loader
        shuffles): the full pass through every block is the most expensive part of a step."""
        cfg = self.config
        n = math.ceil(cfg.video_batch_fraction * frames.shape[0])
        if n < frames.shape[0]:
            frames, pad = frames[:n], pad[:n]
            conditioning = tuple(None if c is None else c[:n] for c in conditioning)
            targets = None if targets is None else tuple(t[:n] for t in targets)
        frame_idx = [self._delta.index(o) for o in cfg.frame_offsets]
        with torch.no_grad():
            x0 = self.world_model.encoder.encode_future(frames[:, 0], frames[:, frame_idx])
        # A latent is supervised only if every frame it encodes lies inside the episode.
        per_latent = len(frame_idx) // cfg.n_future_latents
        weight = (~pad[:, frame_idx]).view(-1, cfg.n_future_latents, per_latent).all(-1).float()
        if cfg.variant == "fg_gen":
            target_frames, obb, u = targets
            with torch.no_grad():
                x0 = torch.cat([x0, self._encode_crops(target_frames, obb, cfg.image_size)], dim=2)
            weight = torch.cat([weight, u], dim=1)
        per_latent_err = self._velocity_error(x0, *conditioning)  # (B, n_generated)
        loss = (per_latent_err * weight).sum() / weight.sum().clamp_min(1.0)
        n = cfg.n_future_latents
        crops = (per_latent_err[:, n:] * weight[:, n:]).sum() / weight[:, n:].sum().clamp_min(1.0)
        return loss, crops

    def _grounding_loss(self, feats: Features, targets: tuple) -> Tensor:
        """fg: the Grounding DiT on the future target-crop latents; cg: the future-box regression."""
        target_frames, obb, u = targets
        if self.config.variant == "cg":
            return self.grounding(feats, obb, u)
        with torch.no_grad():
            z_target = self._encode_crops(target_frames, obb, self.config.crop_size)
        return self.grounding(feats, z_target, u)

    def _velocity_error(self, x0: Tensor, cond: Tensor, context: Tensor, context_mask: Tensor | None) -> Tensor:
        """Rectified flow: x_tau = (1 - tau) x0 + tau eps, target velocity eps - x0; per-latent MSE."""
        b = x0.shape[0]
        if self.config.video_tau_sampling == "logit_normal":
            tau = torch.sigmoid(torch.randn(b, device=x0.device))
        else:
            tau = torch.rand(b, device=x0.device)
        eps = torch.randn_like(x0)
        t = tau.view(b, 1, 1, 1, 1)
        v = self.world_model.velocity(cond, (1 - t) * x0 + t * eps, tau, context, context_mask)
        return (v - (eps - x0)).pow(2).mean(dim=(1, 3, 4))

    def _encode_crops(self, frames: Tensor, obb: Tensor, size: int) -> Tensor:
        """(B, n, 3, H, W) frames + (B, n, 5) boxes -> crop latents (B, C, n, h, w)."""
        b, n = frames.shape[:2]
        crops = crop_obb(frames.flatten(0, 1), obb.flatten(0, 1), size)
        return self.world_model.encoder.encode_images(crops).unflatten(0, (b, n)).transpose(1, 2)

    # --- batch checks ------------------------------------------------------------------------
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
        tasks = [task] * b if isinstance(task, str) else [str(t) for t in task]
        if len(tasks) != b or not all(t.strip() for t in tasks):
            raise ValueError(f"EndoWAM needs one non-empty instruction per sample ({b}); got {tasks!r}.")
        return tasks

    def _state(self, batch: dict[str, Any]) -> Tensor | None:
        if not self.config.use_state:
            return None
        self._require(batch, [OBS_STATE])
        state = batch[OBS_STATE]
        return (state[:, 0] if state.ndim == 3 else state).float()

    def _phase_weights(self, batch: dict[str, Any]) -> Tensor:
        """(B,) weight of each sample's action loss from the phase of its current frame (1 without
        `phase_loss_weights`)."""
        weights = self.config.phase_loss_weights
        if weights is None:
            return batch[ACTION].new_ones(batch[ACTION].shape[0]).float()
        self._require(batch, [PHASE])
        phase = batch[PHASE].float()
        phase = phase[:, 0, 0] if phase.ndim == 3 else phase.reshape(phase.shape[0], -1)[:, 0]
        index = phase.round().long()
        if bool(((index < 0) | (index >= len(weights)) | (phase != index)).any()):
            raise ValueError(
                f"{PHASE} must hold phase indices 0..{len(weights) - 1} (entrance, traversal, localization); "
                f"got values {sorted(set(phase.tolist()))[:8]}. Rebuild the dataset with endowam-build-dataset."
            )
        return torch.as_tensor(weights, dtype=torch.float32, device=phase.device)[index]

    def _pad_mask(self, batch: dict[str, Any], frames: Tensor) -> Tensor:
        """(B, T) True where the delta index lies past the episode (all observation keys share it)."""
        for key in (f"{self.config.image_key}_is_pad", f"{TARGET_VALID}_is_pad"):
            if key in batch:
                return batch[key].bool()
        return torch.zeros(frames.shape[:2], dtype=torch.bool, device=frames.device)

    @staticmethod
    def _flag(batch: dict[str, Any], key: str) -> Tensor:
        """A 1-wide per-frame feature as (B, T): LeRobot squeezes shape-(1,) features to (B, T)."""
        value = batch[key]
        return value.reshape(value.shape[0], -1)

    @staticmethod
    def _require(batch: dict[str, Any], keys: list[str]) -> None:
        missing = [k for k in keys if k not in batch]
        if missing:
            raise ValueError(f"EndoWAM training batch lacks {missing}: train on an EndoMotion dataset (schema.py).")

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
        """Strict in every case: architecture, key set (less the frozen pretrained keys) and shapes."""
        from safetensors import safe_open
        from safetensors.torch import load_file

        with safe_open(model_file, framework="pt") as f:
            metadata = f.metadata() or {}
        model._check_architecture(metadata, model_file)
        state = load_file(model_file, device="cpu")
        expected = {k: v for k, v in model.state_dict().items() if k not in model._frozen_keys}
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        shapes = sorted(k for k in set(expected) & set(state) if tuple(expected[k].shape) != tuple(state[k].shape))
        if missing or unexpected or shapes:
            raise RuntimeError(
                f"{model_file} does not fit this EndoWAM model: {len(missing)} missing keys {missing[:5]}, "
                f"{len(unexpected)} unexpected {unexpected[:5]}, {len(shapes)} with other shapes {shapes[:5]}."
            )
        model.load_state_dict(state, strict=False)
        return model

    def _check_architecture(self, metadata: dict[str, str], model_file: str) -> None:
        saved = {k[len(ARCH_PREFIX) :]: v for k, v in metadata.items() if k.startswith(ARCH_PREFIX)}
        if not saved:
            raise RuntimeError(f"{model_file} is not an EndoWAM checkpoint (no {ARCH_PREFIX}* metadata).")
        fmt = saved.pop("format", "1")
        if fmt != CHECKPOINT_FORMAT:
            raise RuntimeError(
                f"{model_file} was saved by an older lerobot-endowam (checkpoint format {fmt}, this version reads "
                f"{CHECKPOINT_FORMAT}); its weights cannot be converted (other labels and inputs). Retrain it with "
                "scripts/train_endowam.sh, or use the shipped checkpoints/endowam_small."
            )
        ours = self.config.architecture()
        diff = [name for name in sorted(set(saved) | set(ours)) if saved.get(name) != ours.get(name)]
        if diff:
            lines = "; ".join(f"{n}: checkpoint {_short(saved.get(n))} vs config {_short(ours.get(n))}" for n in diff)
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
