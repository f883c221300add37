"""The EndoWAM world model: latent encoder + text embeddings + the video DiT behind one interface.

Two presets build the same pieces with different numbers (see `configuration_endowam.PRESETS`):

- `cosmos-predict2.5-2b`: the 2B Cosmos-Predict2.5 transformer, the frozen Wan2.1 VAE
  (`AutoencoderKLWan`) as the latent encoder, frozen Qwen2.5-VL prompt embeddings (the Cosmos
  pipeline's own prompt encoder, cached per instruction), LoRA on attention and feed-forward
  projections.
- `small`: a few-block transformer of the same class that trains from scratch on a CPU, a
  parameter-free block-DCT image "VAE" and a parameter-free hashed word embedding.

The single denoising pass (paper Sec. 3.2, DESIGN.md Sec. 5): the conditioning frames enter clean
through the condition mask, the future latents enter as pure noise labelled with flow time tau_v,
blocks 0..k run once and H is block k's output, flattened to tokens. Training and inference call
the same `WorldModel.features`; the blocks after k, the output head and any frame decoder are
never run for it. `WorldModel.velocity` is the full network, used for the video co-training loss
(and by `denoise`, the iterative baseline of `endowam-speed`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .backbone import BlockInputs, CosmosBackbone
from .encoders import LatentEncoder
from .text import TextEmbedder


@dataclass
class Features:
    """H: block k's activation flattened to tokens, with the token grid it came from."""

    tokens: Tensor  # (B, T * H * W, D), float32
    grid: tuple[int, int, int]  # (T, H, W) after patchify; frames ordered conditioning first
    # The current frame's clean latent (B, C, h, w), before the DiT's patchify: finer than H's grid
    # (2x per side for the presets), for readers built with `fine_tokens`. None where not kept.
    latent: Tensor | None = None
    latent_frame: int = 0  # which of H's frames that latent is (EG conditions on [crop, frame])


class WorldModel(nn.Module):
    """Latent encoder + text embeddings + the video DiT, with the single pass and the video loss."""

    def __init__(
        self,
        encoder: LatentEncoder,
        backbone: CosmosBackbone,
        text: TextEmbedder,
        feature_block: int,
        tau_v: float,
        cond_timestep: float,
    ) -> None:
        super().__init__()
        if not 0 <= feature_block < backbone.num_blocks:
            raise ValueError(
                f"feature_block={feature_block} outside the DiT's blocks 0..{backbone.num_blocks - 1}"
            )
        self.encoder = encoder
        self.backbone = backbone
        self.text = text
        self.feature_block = feature_block
        self.tau_v = tau_v
        self.cond_timestep = cond_timestep
        self._context_cache: dict[str, tuple[Tensor, Tensor | None]] = {}

    @property
    def dim(self) -> int:
        return self.backbone.dim

    def text_context(self, tasks: Sequence[str], device: torch.device) -> tuple[Tensor, Tensor | None]:
        """Projected text context for the DiT's cross-attention. When the transformer's text
        projection is frozen (LoRA leaves it alone) the projected context is cached per
        instruction too, so the 100352-wide Cosmos embedding is projected once, not every call."""
        proj = getattr(self.backbone.transformer, "crossattn_proj", None)
        if proj is None or any(p.requires_grad for p in proj.parameters()):
            emb, mask = self.text(tasks, device)
            return self.backbone.project_text(emb), mask
        missing = [t for t in dict.fromkeys(tasks) if t not in self._context_cache]
        if missing:
            # Only the projected context is kept: the raw Cosmos embedding is 512 x 100352 per instruction.
            emb, mask = self.text(missing, device, cache=False)
            with torch.no_grad():
                ctx = self.backbone.project_text(emb)
            for i, t in enumerate(missing):
                self._context_cache[t] = (ctx[i], None if mask is None else mask[i])
        ctx, masks = zip(*(self._context_cache[t] for t in tasks), strict=True)
        mask = None if masks[0] is None else torch.stack(masks).to(device)
        return torch.stack(ctx).to(device), mask

    def _inputs(self, cond: Tensor, gen: Tensor, gen_timestep: Tensor, context, mask) -> BlockInputs:
        b, _, n_cond, h, w = cond.shape
        n_gen = gen.shape[2]
        latents = torch.cat([cond, gen.to(cond.dtype)], dim=2)
        cond_mask = latents.new_zeros(b, 1, n_cond + n_gen, h, w)
        cond_mask[:, :, :n_cond] = 1.0
        timestep = torch.cat(
            [
                cond.new_full((b, 1, n_cond, 1, 1), self.cond_timestep),
                gen_timestep.view(b, 1, 1, 1, 1).expand(b, 1, n_gen, 1, 1),
            ],
            dim=2,
        )
        return self.backbone.prepare(latents, cond_mask, timestep, context, mask)

    def features(
        self,
        cond: Tensor,
        n_gen: int,
        context: Tensor,
        context_mask: Tensor | None,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Features:
        """The single denoising pass. cond: clean conditioning latents (B, C, n_cond, h, w); the
        n_gen future latents start from noise at tau_v (at inference they are unknown, so training
        does the same); returns block k's activation."""
        b, c, _, h, w = cond.shape
        if noise is None:
            noise = torch.randn(
                b, c, n_gen, h, w, generator=generator, device=cond.device if generator is None else "cpu"
            )
        return self.features_at(
            cond, noise.to(cond.device), cond.new_full((b,), self.tau_v), context, context_mask
        )

    def features_at(
        self, cond: Tensor, gen: Tensor, tau: Tensor, context: Tensor, context_mask: Tensor | None
    ) -> Features:
        """Block k's activation for given generated latents gen at flow times tau (B,)."""
        inputs = self._inputs(cond, gen, tau, context, context_mask)
        tokens = self.backbone.run(inputs, upto=self.feature_block)
        return Features(
            tokens.float(), inputs.grid, latent=cond[:, :, -1].float(), latent_frame=cond.shape[2] - 1
        )

    def velocity(
        self, cond: Tensor, x_tau: Tensor, tau: Tensor, context: Tensor, context_mask: Tensor | None
    ) -> Tensor:
        """Full-network velocity prediction for the generated latents x_tau (B, C, n_gen, h, w)
        at per-sample flow times tau (B,)."""
        inputs = self._inputs(cond, x_tau, tau, context, context_mask)
        out = self.backbone.output(self.backbone.run(inputs), inputs)
        return out[:, :, cond.shape[2] :].float()

    @torch.no_grad()
    def denoise(
        self,
        cond: Tensor,
        n_gen: int,
        context: Tensor,
        context_mask: Tensor | None,
        steps: int,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Iterative rectified-flow denoising (Euler, tau 1 -> 0) of the future latents: what a
        policy that first predicts the future video must do (the `endowam-speed` baseline)."""
        b, c, _, h, w = cond.shape
        x = torch.randn(
            b, c, n_gen, h, w, generator=generator, device=cond.device if generator is None else "cpu"
        )
        x = x.to(cond.device)
        taus = torch.linspace(1.0, 0.0, steps + 1, device=cond.device)
        for i in range(steps):
            v = self.velocity(cond, x, taus[i].expand(b), context, context_mask)
            x = x + (taus[i + 1] - taus[i]) * v  # x_tau = (1 - tau) x0 + tau eps, v = eps - x0
        return x
