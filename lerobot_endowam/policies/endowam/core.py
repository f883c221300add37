"""EndoWAM's model as a plain `nn.Module` (`EndoWAM`): the world model, the action expert, the
grounding branch and the box head, H, the action logits and the three losses.

`EndoWAMPolicy` (modeling_endowam.py) holds it as `self.model`, the way LeRobot's `ACTPolicy` holds
`ACT`, and keeps LeRobot's side: config and dataset handling, the action queue, decoding the bins,
the batch checks and checkpoints. `EndoWAM` reads batches that the policy has checked (the camera's
shape, one instruction per sample, the supervision keys); it raises no input errors of its own.

One code path for H (`features`): encode the current frame (plus the EG crop), embed the task
string, run the world model's single pass. Training (`forward`) adds, on top of the same H, the
video co-training loss (a second, full pass at a random flow time) and the grounding loss;
inference adds only the action expert (`action_logits`; with `map_conditioning`, the region map
it reads). Nothing at inference decodes frames or touches the grounding branch
(`tests/policies/endowam/test_endowam_policy.py` counts the calls).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from lerobot.utils.constants import OBS_STATE
from torch import Tensor, nn

from lerobot_endowam.endomotion.labels import LOST_COMMAND
from lerobot_endowam.endomotion.schema import ACTION, TARGET_OBB, TARGET_VALID

from .action_expert import AXES, ActionExpert, action_loss, axis_accuracy
from .configuration_endowam import EndoWAMConfig
from .grounding import (
    MAP_SUMMARY,
    GroundingDiT,
    OBBHead,
    RegionMapHead,
    crop_obb,
    detector_boxes,
    map_summary,
    with_annotated_region,
)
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


def build_world_model(cfg: EndoWAMConfig) -> WorldModel:
    """The preset's world model; pretrained parts from `cfg.world_model_path` when it is set."""
    dtype = getattr(torch, cfg.dtype)
    path, rev = cfg.world_model_path, cfg.world_model_revision
    transformer = load_transformer(cfg.transformer_kwargs, path, rev, dtype)
    if cfg.lora_rank > 0:
        add_lora(transformer, cfg.lora_rank, cfg.lora_alpha, cfg.lora_targets)
    backbone = CosmosBackbone(
        transformer,
        fps=cfg.rope_fps,
        gradient_checkpointing=cfg.gradient_checkpointing,
        frame_modulation=cfg.frame_modulation,
    )
    encoder = (
        BlockDCTEncoder() if cfg.encoder == "dct" else WanVAEEncoder(load_vae(cfg.vae, path, rev, dtype))
    )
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


def per_frame(batch: dict[str, Any], key: str) -> Tensor:
    """A 1-wide per-frame feature as (B, T): LeRobot squeezes shape-(1,) features to (B, T)."""
    value = batch[key]
    return value.reshape(value.shape[0], -1)


def task_list(batch: dict[str, Any], b: int) -> list[str]:
    """The batch's instructions, one per sample: a single string (one env's) is repeated b times."""
    task = batch["task"]
    return [task] * b if isinstance(task, str) else [str(t) for t in task]


class EndoWAM(nn.Module):
    """Grounded World-Action Model: video-DiT features from one denoising pass -> action logits,
    plus the training losses (action, video co-training, grounding, box)."""

    def __init__(self, config: EndoWAMConfig) -> None:
        super().__init__()
        self.config = config
        self.world_model = build_world_model(config)
        state_dim = config.input_features[OBS_STATE].shape[0] if config.use_state else None
        latent_dim = self.world_model.encoder.z_dim if config.fine_tokens else None
        self.action_expert = ActionExpert(
            self.world_model.dim,
            config.chunk_size,
            config.n_bins,
            config.expert_dim,
            config.expert_layers,
            config.expert_heads,
            config.expert_dropout,
            state_dim,
            latent_dim,
            len(MAP_SUMMARY) if config.map_conditioning else None,
        )
        # With `state_in_world_model`: the state as one more token of the DiT's text context.
        text_width = int(config.transformer_kwargs["text_embed_dim"])
        self.state_context = nn.Linear(state_dim, text_width) if config.state_in_world_model else None
        self.grounding = self._build_grounding()
        # Training only, like the grounding branch: the current task region's box regressed from
        # what the action expert reads (H, and the fine tokens with `fine_tokens`).
        self.box_head = (
            OBBHead(self.world_model.dim, 1, latent_dim=latent_dim) if config.lambda_box > 0 else None
        )
        # The same region as a dense map on H's current-frame tokens: training only, unless the
        # action expert reads it (`map_conditioning`).
        patch = int(config.transformer_kwargs["patch_size"][1])
        self.region_map_head = (
            RegionMapHead(self.world_model.dim, patch) if config.lambda_region_map > 0 else None
        )
        weights = config.action_class_weights or [[1.0] * config.n_bins for _ in AXES]
        self.register_buffer("class_weights", torch.tensor(weights, dtype=torch.float32), persistent=False)
        self._delta = config.observation_delta_indices

    def _build_grounding(self) -> nn.Module | None:
        cfg = self.config
        if cfg.variant == "fg":
            kw = {**cfg.grounding_dit_kwargs}
            kw["in_channels"] = kw["out_channels"] = self.world_model.encoder.z_dim
            return GroundingDiT(self.world_model.dim, kw, cfg.grounding_tokens, cfg.grounding_steps)
        if cfg.variant == "cg":
            return OBBHead(self.world_model.dim, cfg.n_future_latents)
        return None

    @property
    def n_generated(self) -> int:
        """Latent frames the world model generates: the future frames (+ their crops for fg_gen)."""
        n = self.config.n_future_latents
        return 2 * n if self.config.variant == "fg_gen" else n

    def compile_blocks(self, mode: str = "default", **compile_kwargs: Any) -> int:
        """torch.compile every Cosmos transformer block (world model and Grounding DiT) in place,
        with static shapes: state-dict keys and weights stay as they are. -> blocks compiled.

        Blocks, not the whole model: the text strings and Python-side branching around them would
        recompile a whole-model graph, while the blocks share one graph per input shape."""
        from diffusers.models.transformers.transformer_cosmos import CosmosTransformerBlock

        blocks = [m for m in self.modules() if isinstance(m, CosmosTransformerBlock)]
        for block in blocks:
            block.compile(dynamic=False, mode=mode, **compile_kwargs)
        return len(blocks)

    # --- inference: H and the action logits ------------------------------------------------------
    def features(self, batch: dict[str, Any]) -> tuple[Features, Tensor | None]:
        """The inference pass's H (fixed noise seed) and the normalised state the action expert
        reads with it (None without `use_state`), for a preprocessed batch: what attention maps
        and probes read. `action_logits` on exactly these is the policy's inference path."""
        feats, _ = self._features(batch, training=False)
        return feats, self._state(batch)

    def action_logits(
        self, feats: Features, state: Tensor | None = None, region_map: Tensor | None = None
    ) -> Tensor:
        """The action expert on H (and the state, and with `map_conditioning` the region map's summary):
        (B, chunk_size, 3, n_bins) logits. region_map: the map's logits when the caller has them
        already (training), else predicted here."""
        return self.action_expert(feats, state, self.region_summary(feats, region_map))

    def region_summary(self, feats: Features, region_map: Tensor | None = None) -> Tensor | None:
        """With `map_conditioning`: `map_summary` (B, 4) of the region map on H, detached: the map learns
        from its own loss only, the action expert reads what it found. None without."""
        if not self.config.map_conditioning:
            return None
        if region_map is None:
            region_map = self.region_map_head.predict(feats)
        return map_summary(region_map.detach())

    def conditioning(
        self, batch: dict[str, Any], training: bool = False
    ) -> tuple[Tensor, Tensor, Tensor | None]:
        """Clean conditioning latents (B, C, n_cond, h, w) and the text context of the batch."""
        cfg, wm = self.config, self.world_model
        frames = batch[cfg.image_key]
        current = frames[:, 0] if frames.ndim == 5 else frames
        cond = wm.encoder.encode_images(current)[:, :, None]
        if cfg.variant == "eg":
            crop = crop_obb(current, self._eg_boxes(batch, current, training), cfg.image_size)
            cond = torch.cat([wm.encoder.encode_images(crop)[:, :, None], cond], dim=2)
        context, context_mask = wm.text_context(task_list(batch, current.shape[0]), current.device)
        if self.state_context is not None:
            token = self.state_context(self._state(batch).to(self.state_context.weight.dtype))[:, None]
            context = torch.cat([context, token.to(context.dtype)], dim=1)
            if context_mask is not None:
                context_mask = torch.cat(
                    [context_mask, context_mask.new_ones(context_mask.shape[0], 1)], dim=1
                )
        return cond, context, context_mask

    def _features(self, batch: dict[str, Any], training: bool) -> tuple[Features, tuple]:
        """H from the single pass, identical in training and inference except for the noise:
        inference draws it from a fixed seed (reproducible actions), training fresh each step."""
        cond, context, context_mask = conditioning = self.conditioning(batch, training)
        generator = None
        if not training and self.config.noise_seed is not None:
            generator = torch.Generator().manual_seed(self.config.noise_seed)
        feats = self.world_model.features(cond, self.n_generated, context, context_mask, generator=generator)
        return feats, conditioning

    # --- training: the losses ----------------------------------------------------------------------
    def forward(self, batch: dict[str, Any]) -> tuple[Tensor, dict[str, float]]:
        """L = L_action + lambda_v L_video + lambda_r L_ground (+ lambda_box L_box + lambda_region_map
        L_map), each logged on its own with the per-axis accuracy: (loss, {name: number})."""
        cfg = self.config
        frames = batch[cfg.image_key]  # (B, T, 3, H, W) at observation_delta_indices
        pad = self._pad_mask(batch, frames)
        feats, conditioning = self._features(batch, training=True)

        labels, mask = chunk_labels(batch, cfg.n_bins)
        region_map = self.region_map_head.predict(feats) if self.region_map_head is not None else None
        logits = self.action_logits(feats, self._state(batch), self._teacher_forced(batch, region_map))
        loss_action = action_loss(logits, labels, mask, self.class_weights)

        targets = self._future_targets(batch, frames, pad) if cfg.uses_target_annotations else None
        zero = loss_action.new_zeros(())
        loss_video, loss_ground = zero, zero
        if cfg.lambda_video > 0 or cfg.variant == "fg_gen":
            loss_video, loss_ground = self.video_loss(frames, pad, conditioning, targets)  # fg_gen: crop part
        loss = loss_action + cfg.lambda_video * loss_video
        if cfg.variant in ("fg", "cg"):
            loss_ground = self.grounding_loss(feats, targets)
            loss = loss + cfg.lambda_ground * loss_ground
        loss_box, loss_map = zero, zero
        if self.box_head is not None or self.region_map_head is not None:  # the current region (B, 1)
            box = batch[TARGET_OBB][:, :1].float()
            seen = ((per_frame(batch, TARGET_VALID)[:, :1] > 0.5) & ~pad[:, :1]).float()
        if self.box_head is not None:
            loss_box = self.box_head(feats, box, seen)
            loss = loss + cfg.lambda_box * loss_box
        if self.region_map_head is not None:
            loss_map = self.region_map_head.loss(region_map, box[:, 0], seen[:, 0])
            loss = loss + cfg.lambda_region_map * loss_map
        info = {
            "action_loss": float(loss_action.detach()),
            "video_loss": float(loss_video.detach()),
            "ground_loss": float(loss_ground.detach()),
            "box_loss": float(loss_box.detach()),
            "map_loss": float(loss_map.detach()),
            **axis_accuracy(logits.detach(), labels, mask),
        }
        return loss, info

    def _teacher_forced(self, batch: dict[str, Any], region_map: Tensor | None) -> Tensor | None:
        """The map the action expert reads in training: with `map_teacher_forcing` p, the annotated
        region's cell coverage in the predicted map's place on a random share p of the samples
        whose current region is annotated; the map's own loss always scores the prediction."""
        p = self.config.map_teacher_forcing
        if p == 0 or region_map is None:
            return region_map
        seen = per_frame(batch, TARGET_VALID)[:, 0] > 0.5
        return with_annotated_region(
            region_map, batch[TARGET_OBB][:, 0], seen & (torch.rand(seen.shape, device=seen.device) < p)
        )

    def video_loss(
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
        per_latent_err = self.velocity_error(x0, *conditioning)  # (B, n_generated)
        loss = (per_latent_err * weight).sum() / weight.sum().clamp_min(1.0)
        n = cfg.n_future_latents
        crops = (per_latent_err[:, n:] * weight[:, n:]).sum() / weight[:, n:].sum().clamp_min(1.0)
        return loss, crops

    def grounding_loss(self, feats: Features, targets: tuple) -> Tensor:
        """fg: the Grounding DiT on the future target-crop latents; cg: the future-box regression."""
        target_frames, obb, u = targets
        if self.config.variant == "cg":
            return self.grounding(feats, obb, u)
        with torch.no_grad():
            z_target = self._encode_crops(target_frames, obb, self.config.crop_size)
        return self.grounding(feats, z_target, u)

    def velocity_error(
        self, x0: Tensor, cond: Tensor, context: Tensor, context_mask: Tensor | None
    ) -> Tensor:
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

    # --- reading a (checked) batch ---------------------------------------------------------------
    def _eg_boxes(self, batch: dict[str, Any], current: Tensor, training: bool) -> Tensor:
        boxes = detector_boxes(current)
        if training and self.config.eg_source == "annotation":
            obb, ok = batch[TARGET_OBB][:, 0], per_frame(batch, TARGET_VALID)[:, 0] > 0.5
            boxes = torch.where(ok[:, None], obb.to(boxes), boxes)
        return boxes

    def _future_targets(
        self, batch: dict[str, Any], frames: Tensor, pad: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Grounding supervision at the target offsets: frames (B, n, 3, H, W), boxes (B, n, 5) and
        u_n (B, n) = target detected in that frame and the frame inside the episode."""
        idx = [self._delta.index(o) for o in self.config.target_offsets]
        u = (per_frame(batch, TARGET_VALID)[:, idx] > 0.5) & ~pad[:, idx]
        return frames[:, idx], batch[TARGET_OBB][:, idx].float(), u.float()

    def _encode_crops(self, frames: Tensor, obb: Tensor, size: int) -> Tensor:
        """(B, n, 3, H, W) frames + (B, n, 5) boxes -> crop latents (B, C, n, h, w)."""
        b, n = frames.shape[:2]
        crops = crop_obb(frames.flatten(0, 1), obb.flatten(0, 1), size)
        return self.world_model.encoder.encode_images(crops).unflatten(0, (b, n)).transpose(1, 2)

    def _state(self, batch: dict[str, Any]) -> Tensor | None:
        if not self.config.use_state:
            return None
        state = batch[OBS_STATE]
        return (state[:, 0] if state.ndim == 3 else state).float()

    def _pad_mask(self, batch: dict[str, Any], frames: Tensor) -> Tensor:
        """(B, T) True where the delta index lies past the episode (all observation keys share it)."""
        for key in (f"{self.config.image_key}_is_pad", f"{TARGET_VALID}_is_pad"):
            if key in batch:
                return batch[key].bool()
        return torch.zeros(frames.shape[:2], dtype=torch.bool, device=frames.device)


__all__ = ["EndoWAM", "action_labels", "build_world_model", "chunk_labels", "per_frame", "task_list"]
