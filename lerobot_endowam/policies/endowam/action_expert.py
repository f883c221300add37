"""The action expert: learnable action queries reading H, per-axis categorical logits (paper Sec. 3.2).

Each of the chunk's K queries runs through transformer blocks with bidirectional self-attention
(every query sees the whole chunk) and cross-attention to the world model's tokens H, then an MLP
gives n_bins logits for each of the 3 axes. Trained with the per-axis weighted, masked
cross-entropy of the paper (`action_loss`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from .positional import sinusoid
from .world_model import Features

AXES = ("insertion", "roll", "bending")


def position_code(t: Tensor, y: Tensor, x: Tensor, dim: int) -> Tensor:
    """(N,) frame, row and column positions (in H's token units, fractions allowed) -> (N, dim)."""
    third = dim // 3
    return torch.cat([sinusoid(t, third), sinusoid(y, third), sinusoid(x, dim - 2 * third)], dim=-1)


def grid_positions(grid: tuple[int, int, int], dim: int, device: torch.device) -> Tensor:
    """(T*H*W, dim) fixed position code of H's tokens (frame, row, column).

    H has no absolute position of its own (Cosmos uses RoPE inside attention only), yet where the
    target sits in the image is what the steering depends on, so readers of H add this."""
    t, h, w = grid
    tt, yy, xx = torch.meshgrid(
        torch.arange(t, device=device),
        torch.arange(h, device=device),
        torch.arange(w, device=device),
        indexing="ij",
    )
    return position_code(tt.flatten(), yy.flatten(), xx.flatten(), dim)


def latent_positions(
    latent_hw: tuple[int, int], grid: tuple[int, int, int], dim: int, device: torch.device, frame: int = 0
) -> Tensor:
    """(h*w, dim) position code of the current frame's latent cells, in H's token units (H's frame
    `frame`, cell centres at fractional rows and columns), so that a fine token and the H token
    that covers it carry nearby codes."""
    h, w = latent_hw
    yy, xx = torch.meshgrid(
        (torch.arange(h, device=device) + 0.5) * grid[1] / h - 0.5,
        (torch.arange(w, device=device) + 0.5) * grid[2] / w - 0.5,
        indexing="ij",
    )
    return position_code(torch.full_like(yy.flatten(), float(frame)), yy.flatten(), xx.flatten(), dim)


class LatentTokens(nn.Module):
    """The current frame's clean latent (B, C, h, w) -> (B, h*w, dim) "fine tokens".

    H's tokens are patchified 2x2 latent cells (16 x 16 pixels at 128 px for the small preset);
    the target of the final approach is 6-27 pixels across and H places it only to about half the
    success tolerance. A 3x3 convolution over the latent grid (one cell = 8 x 8 pixels) gives the
    reader tokens at twice H's resolution, for a few MFLOP a sample."""

    def __init__(self, latent_dim: int, dim: int) -> None:
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(latent_dim, dim, 3, padding=1), nn.GELU(), nn.Conv2d(dim, dim, 1))
        self.kind = nn.Parameter(torch.zeros(dim))  # tells these tokens from H's in attention
        self.dim = dim

    def forward(self, latent: Tensor, grid: tuple[int, int, int], frame: int = 0) -> Tensor:
        x = self.conv(latent).flatten(2).transpose(1, 2)
        pos = latent_positions(tuple(latent.shape[-2:]), grid, self.dim, x.device, frame).to(x.dtype)
        return x + pos + self.kind


class ContextProjection(nn.Module):
    """H (B, N, D_wm) -> (B, N, dim): layer norm, linear, plus the token position code; with
    `latent_dim`, the current frame's fine tokens (`LatentTokens`) follow H's tokens."""

    def __init__(self, in_dim: int, dim: int, latent_dim: int | None = None) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(in_dim)
        self.proj = nn.Linear(in_dim, dim)
        self.fine = LatentTokens(latent_dim, dim) if latent_dim else None
        self.dim = dim

    def forward(self, feats: Features) -> Tensor:
        x = self.proj(self.norm(feats.tokens))
        x = x + grid_positions(feats.grid, self.dim, x.device).to(x.dtype)
        if self.fine is None:
            return x
        if feats.latent is None:
            raise ValueError(
                "this reader was built with fine_tokens=True but H came without the current frame's latent"
            )
        return torch.cat([x, self.fine(feats.latent.to(x.dtype), feats.grid, feats.latent_frame)], dim=1)


class ActionExpert(nn.Module):
    """K learnable queries -> [self-attn (bidirectional), cross-attn to H, MLP] x L -> logits."""

    def __init__(
        self,
        context_dim: int,
        chunk_size: int,
        n_bins: int,
        dim: int = 256,
        n_layers: int = 2,
        n_heads: int = 8,
        dropout: float = 0.0,
        state_dim: int | None = None,
        latent_dim: int | None = None,
        region_dim: int | None = None,
    ) -> None:
        super().__init__()
        self.chunk_size, self.n_bins = chunk_size, n_bins
        self.queries = nn.Parameter(torch.randn(chunk_size, dim) * 0.02)
        self.context = ContextProjection(context_dim, dim, latent_dim)
        # Optional proprioception: one extra context token.
        self.state_proj = nn.Linear(state_dim, dim) if state_dim else None
        # Optional region summary (grounding.map_summary, `map_conditioning`), added to every query
        # (a memory token of it was ignored: 0.03 of the attention, a 0.005 change of the logits). The
        # last layer starts at zero, so the expert starts as it would without it.
        self.region_proj = None
        if region_dim:
            self.region_proj = nn.Sequential(nn.Linear(region_dim, dim), nn.GELU(), nn.Linear(dim, dim))
            nn.init.zeros_(self.region_proj[-1].weight)
            nn.init.zeros_(self.region_proj[-1].bias)
        layer = nn.TransformerDecoderLayer(
            dim, n_heads, 4 * dim, dropout, activation="gelu", batch_first=True, norm_first=True
        )
        # No tgt_mask anywhere: the queries' self-attention is bidirectional.
        self.blocks = nn.TransformerDecoder(layer, n_layers, norm=nn.LayerNorm(dim))
        self.head = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, len(AXES) * n_bins))

    def memory(self, feats: Features, state: Tensor | None = None) -> Tensor:
        """What the queries cross-attend to: H's tokens (then the fine tokens, with `latent_dim`),
        then the state token (with `state_dim`)."""
        memory = self.context(feats)
        if self.state_proj is not None:
            if state is None:
                raise ValueError("this action expert was built with use_state=True but got no state")
            memory = torch.cat([memory, self.state_proj(state)[:, None]], dim=1)
        return memory

    def initial_queries(self, batch_size: int, region: Tensor | None = None) -> Tensor:
        """(B, K, dim): the learned queries, plus the region summary's embedding on every one of them
        (with `region_dim`)."""
        q = self.queries[None].expand(batch_size, -1, -1)
        if self.region_proj is None:
            return q
        if region is None:
            raise ValueError(
                "this action expert was built with map_conditioning=True but got no region summary"
            )
        return q + self.region_proj(region.to(self.queries.dtype))[:, None].to(q.dtype)

    def forward(self, feats: Features, state: Tensor | None = None, region: Tensor | None = None) -> Tensor:
        """-> logits (B, K, 3, n_bins)."""
        memory = self.memory(feats, state)
        x = self.blocks(self.initial_queries(memory.shape[0], region), memory)
        return self.head(x).unflatten(-1, (len(AXES), self.n_bins))

    def cross_attention(
        self, feats: Features, state: Tensor | None = None, region: Tensor | None = None
    ) -> tuple[Tensor, list[Tensor]]:
        """`forward` plus each layer's cross-attention weights, for attention maps (paper Fig. 5).

        -> (logits (B, K, 3, n_bins), [(B, heads, K, N) per layer]); N = H's tokens (+ the fine
        tokens, + the state token last, when the expert has them). The norm_first decoder layer's
        computation is written out with each layer's own modules because nn.TransformerDecoderLayer discards the weights
        (need_weights=False); `forward` stays the fast path."""
        memory = self.memory(feats, state)
        x = self.initial_queries(memory.shape[0], region)
        maps = []
        for layer in self.blocks.layers:
            h = layer.norm1(x)
            x = x + layer.dropout1(layer.self_attn(h, h, h, need_weights=False)[0])
            h, w = layer.multihead_attn(
                layer.norm2(x), memory, memory, need_weights=True, average_attn_weights=False
            )
            x = x + layer.dropout2(h)
            maps.append(w)
            x = x + layer.dropout3(
                layer.linear2(layer.dropout(layer.activation(layer.linear1(layer.norm3(x)))))
            )
        if self.blocks.norm is not None:
            x = self.blocks.norm(x)
        return self.head(x).unflatten(-1, (len(AXES), self.n_bins)), maps


def action_loss(logits: Tensor, labels: Tensor, mask: Tensor, class_weights: Tensor) -> Tensor:
    """Per-axis weighted, masked cross-entropy (paper Sec. 3.3):
    sum_{k,a} m_{k,a} w_a[y_{k,a}] CE_{k,a} / sum_{k,a} m_{k,a}.

    logits (B, K, 3, C), labels (B, K, 3) long, mask (B, K, 3) in {0, 1}, class_weights (3, C)."""
    ce = F.cross_entropy(logits.flatten(0, 2).float(), labels.flatten(), reduction="none").view_as(labels)
    w = class_weights[torch.arange(labels.shape[-1], device=labels.device), labels]  # (B, K, 3)
    return (mask * w * ce).sum() / mask.sum().clamp_min(1.0)


def axis_accuracy(logits: Tensor, labels: Tensor, mask: Tensor) -> dict[str, float]:
    """Accuracy of the argmax bin per axis over the valid labels (for logging)."""
    hit = (logits.argmax(-1) == labels).float() * mask
    n = mask.sum(dim=(0, 1)).clamp_min(1.0)
    acc = hit.sum(dim=(0, 1)) / n
    return {f"acc_{axis}": float(acc[i]) for i, axis in enumerate(AXES)}
