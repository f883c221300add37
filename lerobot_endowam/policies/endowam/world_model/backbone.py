"""diffusers' `CosmosTransformer3DModel`, run block by block: its forward has no early exit, and H is
block k's output. The transformer and its blocks are diffusers' own, used as they are, but for the
classes of their AdaLN norms (below).

`CosmosBackbone.prepare` / `run` / `output` mirror the numbered steps of the forward (README.md), and
`tests/policies/endowam/test_endowam_world_model.py` checks that prepare -> all blocks -> output
equals diffusers' own forward (bit for bit with `frame_modulation=False`, within float rounding with
it), so a diffusers change that breaks the mirror fails a test.

Frame modulation (`frame_modulation=True`, the default): diffusers copies each latent frame's
timestep embedding to every token of that frame, and every block's three AdaLN norms then run
their two linear layers on all those copies (a quarter of a small-preset block's multiply-adds).
Here the embeddings stay one per frame and the norms compute their shift, scale and gate once per
frame, then broadcast them over the frame's tokens: the same function (not the same float rounding),
64x fewer of those products at the small preset's 8 x 8 tokens a frame. The norms become `FrameAdaLayerNormZero` /
`FrameAdaLayerNorm`, subclasses of diffusers' with the same parameters and state-dict keys, which
fall back to diffusers' forward when they are given per-token embeddings (as diffusers' own
`forward` gives them), so that forward is unchanged too.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from diffusers.models.transformers.transformer_cosmos import CosmosAdaLayerNorm, CosmosAdaLayerNormZero
from torch import Tensor, nn


def _per_frame(
    norm: nn.Module, hidden_states: Tensor, embedded_timestep: Tensor, temb: Tensor | None, n_mod: int
) -> tuple[Tensor, list[Tensor]] | None:
    """A diffusers AdaLN norm on per-frame embeddings (B, T, D) and tokens (B, T * S, D): the
    normalised, shifted and scaled tokens and the remaining modulations, each (B, T, 1, D). None
    when the embeddings are per token (or per sample): diffusers' own forward handles those."""
    if embedded_timestep.ndim != 3 or embedded_timestep.shape[1] == hidden_states.shape[1]:
        return None
    b, n, d = hidden_states.shape
    t = embedded_timestep.shape[1]
    if n % t:
        raise ValueError(f"{n} tokens do not split into {t} frames of per-frame timestep embeddings")
    e = norm.linear_2(norm.linear_1(norm.activation(embedded_timestep)))
    if temb is not None:
        e = e + temb[..., : n_mod * d]
    shift, scale, *rest = (m[:, :, None] for m in e.chunk(n_mod, dim=-1))
    x = norm.norm(hidden_states).view(b, t, n // t, d) * (1 + scale) + shift
    return x.view(b, n, d), rest


class FrameAdaLayerNormZero(CosmosAdaLayerNormZero):
    """diffusers' block norm (shift, scale, gate) with its modulation computed once per latent frame."""

    def forward(self, hidden_states: Tensor, embedded_timestep: Tensor, temb: Tensor | None = None):
        out = _per_frame(self, hidden_states, embedded_timestep, temb, 3)
        if out is None:
            return super().forward(hidden_states, embedded_timestep, temb)
        x, (gate,) = out
        b, n, d = hidden_states.shape
        return x, gate.expand(b, gate.shape[1], n // gate.shape[1], d).reshape(b, n, d)


class FrameAdaLayerNorm(CosmosAdaLayerNorm):
    """diffusers' output norm (shift, scale) with its modulation computed once per latent frame."""

    def forward(self, hidden_states: Tensor, embedded_timestep: Tensor, temb: Tensor | None = None):
        out = _per_frame(self, hidden_states, embedded_timestep, temb, 2)
        return super().forward(hidden_states, embedded_timestep, temb) if out is None else out[0]


def use_frame_modulation(transformer: nn.Module) -> int:
    """Turn every AdaLN norm of a `CosmosTransformer3DModel` into its per-frame subclass in place
    (same parameters, same state-dict keys). -> norms changed."""
    swapped = 0
    for module in transformer.modules():
        for base, frame in (
            (CosmosAdaLayerNormZero, FrameAdaLayerNormZero),
            (CosmosAdaLayerNorm, FrameAdaLayerNorm),
        ):
            if type(module) is base:
                module.__class__ = frame
                swapped += 1
    return swapped


@dataclass
class BlockInputs:
    """Everything `CosmosTransformerBlock.forward` takes besides the token stream."""

    tokens: Tensor  # (B, N, D) patch tokens entering block 0
    context: Tensor  # (B, S, D_text) after the transformer's own text projection
    # Timestep embeddings: (B, T, D) one per latent frame with frame modulation, else (B, N, D).
    embedded_timestep: Tensor
    temb: Tensor
    rope: tuple[Tensor, Tensor]
    extra_pos: Tensor | None
    attention_mask: Tensor | None
    grid: tuple[int, int, int]  # (T, H, W) after patchify


class CosmosBackbone(nn.Module):
    """`CosmosTransformer3DModel` driven block by block: prepare -> run(upto k) [-> output]."""

    def __init__(
        self,
        transformer: nn.Module,
        fps: int | None = None,
        gradient_checkpointing: bool = False,
        frame_modulation: bool = True,
    ):
        super().__init__()
        self.transformer = transformer
        self.fps = fps
        self.gradient_checkpointing = gradient_checkpointing
        self.frame_modulation = frame_modulation
        if frame_modulation:
            use_frame_modulation(transformer)

    @property
    def dim(self) -> int:
        cfg = self.transformer.config
        return int(cfg.num_attention_heads * cfg.attention_head_dim)

    @property
    def num_blocks(self) -> int:
        return len(self.transformer.transformer_blocks)

    @property
    def dtype(self) -> torch.dtype:
        return self.transformer.patch_embed.proj.weight.dtype

    def project_text(self, text: Tensor) -> Tensor:
        """The transformer's own text projection (Cosmos 2.5: 100352 -> 1024), if it has one."""
        text = text.to(self.dtype)
        if self.transformer.config.use_crossattn_projection:
            text = self.transformer.crossattn_proj(text)
        return text

    def prepare(
        self,
        latents: Tensor,
        condition_mask: Tensor,
        timestep: Tensor,
        context: Tensor,
        context_mask: Tensor | None,
    ) -> BlockInputs:
        """Mirror of steps 1-5 of `CosmosTransformer3DModel.forward` (padding mask all zero, as
        the Cosmos pipelines pass it). latents (B, C, T, h, w); condition_mask (B, 1, T, h, w);
        timestep (B, 1, T, 1, 1); context already through `project_text`."""
        m, cfg = self.transformer, self.transformer.config
        b, _, t, h, w = latents.shape
        x = torch.cat([latents, condition_mask], dim=1).to(self.dtype)
        if cfg.concat_padding_mask:
            x = torch.cat([x, x.new_zeros(b, 1, t, h, w)], dim=1)
        rope = m.rope(x, fps=self.fps)
        extra_pos = m.learnable_pos_embed(x) if cfg.extra_pos_embed_type else None
        p_t, p_h, p_w = cfg.patch_size
        grid = (t // p_t, h // p_h, w // p_w)
        tokens = m.patch_embed(x).flatten(1, 3)
        temb, emb = m.time_embed(tokens, timestep.flatten().to(self.dtype))
        if self.frame_modulation:  # one embedding per frame; the norms broadcast it over the frame's tokens
            temb, emb = (e.view(b, grid[0], -1) for e in (temb, emb))
        else:  # diffusers' layout: a copy per token
            temb, emb = (
                e.view(b, grid[0], 1, 1, -1).expand(-1, -1, grid[1], grid[2], -1).flatten(1, 3)
                for e in (temb, emb)
            )
        mask = context_mask[:, None, None, :] if context_mask is not None else None
        return BlockInputs(tokens, context, emb, temb, rope, extra_pos, mask, grid)

    def run(self, inputs: BlockInputs, upto: int | None = None) -> Tensor:
        """Tokens after block `upto` (inclusive; None: all blocks). Later blocks are not run."""
        last = self.num_blocks - 1 if upto is None else upto
        x = inputs.tokens
        for block in self.transformer.transformer_blocks[: last + 1]:
            args = (
                x,
                inputs.context,
                inputs.embedded_timestep,
                inputs.temb,
                inputs.rope,
                inputs.extra_pos,
                inputs.attention_mask,
            )
            if self.gradient_checkpointing and torch.is_grad_enabled():
                x = torch.utils.checkpoint.checkpoint(block, *args, use_reentrant=False)
            else:
                x = block(*args)
        return x

    def output(self, tokens: Tensor, inputs: BlockInputs) -> Tensor:
        """Mirror of step 8 of the forward: final norm, projection, unpatchify -> (B, C, T, h, w)."""
        m, cfg = self.transformer, self.transformer.config
        x = m.norm_out(tokens, inputs.embedded_timestep, inputs.temb)
        x = m.proj_out(x)
        p_t, p_h, p_w = cfg.patch_size
        x = x.unflatten(2, (p_h, p_w, p_t, -1)).unflatten(1, inputs.grid)
        # Same (non-inverse-looking) permutation as diffusers; see the note in its forward.
        x = x.permute(0, 7, 1, 6, 2, 4, 3, 5)
        return x.flatten(6, 7).flatten(4, 5).flatten(2, 3)
