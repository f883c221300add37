"""diffusers' `CosmosTransformer3DModel`, run block by block: its forward has no early exit, and H is
block k's output. The transformer and its blocks are diffusers' own, used as they are.

`CosmosBackbone.prepare` / `run` / `output` mirror the numbered steps of the forward (README.md), and
`tests/policies/endowam/test_endowam_world_model.py` checks that prepare -> all blocks -> output
equals diffusers' own forward bit for bit, so a diffusers change that breaks the mirror fails a test.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn


@dataclass
class BlockInputs:
    """Everything `CosmosTransformerBlock.forward` takes besides the token stream."""

    tokens: Tensor  # (B, N, D) patch tokens entering block 0
    context: Tensor  # (B, S, D_text) after the transformer's own text projection
    embedded_timestep: Tensor
    temb: Tensor
    rope: tuple[Tensor, Tensor]
    extra_pos: Tensor | None
    attention_mask: Tensor | None
    grid: tuple[int, int, int]  # (T, H, W) after patchify


class CosmosBackbone(nn.Module):
    """`CosmosTransformer3DModel` driven block by block: prepare -> run(upto k) [-> output]."""

    def __init__(self, transformer: nn.Module, fps: int | None = None, gradient_checkpointing: bool = False):
        super().__init__()
        self.transformer = transformer
        self.fps = fps
        self.gradient_checkpointing = gradient_checkpointing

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
        temb, emb = (
            e.view(b, grid[0], 1, 1, -1).expand(-1, -1, grid[1], grid[2], -1).flatten(1, 3) for e in (temb, emb)
        )
        mask = context_mask[:, None, None, :] if context_mask is not None else None
        return BlockInputs(tokens, context, emb, temb, rope, extra_pos, mask, grid)

    def run(self, inputs: BlockInputs, upto: int | None = None) -> Tensor:
        """Tokens after block `upto` (inclusive; None: all blocks). Later blocks are not run."""
        last = self.num_blocks - 1 if upto is None else upto
        x = inputs.tokens
        for block in self.transformer.transformer_blocks[: last + 1]:
            args = (x, inputs.context, inputs.embedded_timestep, inputs.temb, inputs.rope,
                    inputs.extra_pos, inputs.attention_mask)  # fmt: skip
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
