"""The EndoWAM world model: a video DiT (diffusers' `CosmosTransformer3DModel`) behind one interface.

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

The blocks are run here rather than by `CosmosTransformer3DModel.forward`, because the forward has
no early exit. `CosmosBackbone.prepare` mirrors the forward's embedding preamble line for line and
`tests/test_endowam_world_model.py` checks that prepare -> all blocks -> output equals diffusers'
own forward bit for bit, so a diffusers change that breaks the mirror fails a test.
"""

from __future__ import annotations

import logging
import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# Latent encoders: frames in [0, 1] -> latents of roughly unit variance.
# ----------------------------------------------------------------------------------------------


class LatentEncoder(nn.Module):
    """A frozen image/video -> latent map. Never trained, always in eval mode."""

    z_dim: int
    spatial_factor: int
    temporal_factor: int  # frames per future latent (1: one frame per latent)

    def train(self, mode: bool = True) -> LatentEncoder:  # noqa: ARG002  (frozen: stay in eval mode)
        return super().train(False)

    def encode_images(self, images: Tensor) -> Tensor:
        """(N, 3, H, W) in [0, 1] -> (N, z_dim, H / f, W / f)."""
        raise NotImplementedError

    def encode_future(self, current: Tensor, future: Tensor) -> Tensor:
        """Latents of the future frames (B, z_dim, n, h, w) given the current frame (B, 3, H, W)
        and the future frames (B, n * temporal_factor, 3, H, W)."""
        raise NotImplementedError

    def future_frame_offsets(self, n_latents: int, stride: int) -> list[int]:
        """Which frames after the current one `encode_future` needs, as offsets."""
        raise NotImplementedError


def _dct_matrix(n: int) -> Tensor:
    """Orthonormal DCT-II matrix C (n x n): coefficients = C @ signal."""
    k = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(n, dtype=torch.float64)[None, :]
    c = torch.cos(math.pi * (2 * i + 1) * k / (2 * n)) * math.sqrt(2.0 / n)
    c[0] /= math.sqrt(2.0)
    return c


# RGB in [-1, 1] -> YCbCr (JPEG's matrix): luma keeps detail, chroma only the coarse colour.
_RGB_TO_YCC = torch.tensor(
    [[0.299, 0.587, 0.114], [-0.168736, -0.331264, 0.5], [0.5, -0.418688, -0.081312]], dtype=torch.float64
)
# Kept (colour channel, u, v) frequencies per 8x8 block: luma u + v <= 3 (10), chroma u + v <= 1 (3 + 3).
_DCT_KEPT = [(0, u, v) for s in range(4) for u in range(s + 1) for v in [s - u]] + [
    (c, u, v) for c in (1, 2) for (u, v) in ((0, 0), (0, 1), (1, 0))
]
# Per-channel mean/std of the kept coefficients, measured once on 356 expert-rollout frames of the
# three procedures at 128x128 (the role of the Wan VAE's latents_mean/latents_std).
_DCT_MEAN = [-3.79, 0.0, 0.0, -0.02, 0.0, -0.02, 0.0, 0.0, 0.0, 0.0, -0.69, 0.0, 0.0, 1.14, 0.0, 0.0]
_DCT_STD = [
    3.12,
    0.535,
    0.542,
    0.172,
    0.173,
    0.177,
    0.105,
    0.144,
    0.146,
    0.107,
    0.498,
    0.089,
    0.091,
    0.808,
    0.144,
    0.147,
]


class BlockDCTEncoder(LatentEncoder):
    """Parameter-free image "VAE" of the small preset: JPEG's 8x8 block DCT of YCbCr, keeping the 16
    lowest frequencies (10 luma, 3 + 3 chroma) per block, standardised per channel.

    Why this and not a tiny VAE: the video loss needs fixed latents (a trainable encoder collapses
    them), a random frozen conv net is an arbitrary lossy code, and training a VAE first is a
    separate job. The DCT is deterministic, costs one strided conv, has nothing to store, keeps
    the low-frequency content a 3-bin steering decision needs, and has an exact linear decoder
    (`decode_images`, for pictures only: the policy never decodes).
    """

    z_dim = len(_DCT_KEPT)
    spatial_factor = 8
    temporal_factor = 1

    def __init__(self) -> None:
        super().__init__()
        c = _dct_matrix(8)
        basis = torch.zeros(self.z_dim, 3, 8, 8, dtype=torch.float64)
        for i, (colour, u, v) in enumerate(_DCT_KEPT):
            basis[i, colour] = torch.outer(c[u], c[v])
        # Non-persistent buffers: nothing of the encoder goes into a checkpoint.
        self.register_buffer("basis", basis.float(), persistent=False)
        self.register_buffer("rgb_to_ycc", _RGB_TO_YCC.float(), persistent=False)
        self.register_buffer("mean", torch.tensor(_DCT_MEAN).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_DCT_STD).view(1, -1, 1, 1), persistent=False)
        self.train(False)

    def encode_images(self, images: Tensor) -> Tensor:
        x = images.float() * 2.0 - 1.0
        ycc = torch.einsum("ij,njhw->nihw", self.rgb_to_ycc, x)
        coeffs = F.conv2d(ycc, self.basis, stride=8)
        return (coeffs - self.mean) / self.std

    def decode_images(self, latents: Tensor) -> Tensor:
        """Exact inverse on the kept frequencies (low-pass picture); visualisation only."""
        ycc = F.conv_transpose2d(latents * self.std + self.mean, self.basis, stride=8)
        rgb = torch.einsum("ij,njhw->nihw", torch.linalg.inv(self.rgb_to_ycc), ycc)
        return ((rgb + 1.0) / 2.0).clamp(0.0, 1.0)

    def encode_future(self, current: Tensor, future: Tensor) -> Tensor:
        b, n = future.shape[:2]
        z = self.encode_images(future.flatten(0, 1))
        return z.unflatten(0, (b, n)).transpose(1, 2)  # (B, C, n, h, w)

    def future_frame_offsets(self, n_latents: int, stride: int) -> list[int]:
        return [stride * (j + 1) for j in range(n_latents)]


class WanVAEEncoder(LatentEncoder):
    """The frozen Wan2.1 VAE of Cosmos-Predict2.5 (`AutoencoderKLWan`), normalised as its pipeline
    does: (mu - latents_mean) / latents_std. It is causal in time: the first latent is the first
    frame alone, each later latent covers the next 4 frames, so the current frame's latent is the
    same whether or not future frames follow it (train/inference consistency)."""

    def __init__(self, vae: nn.Module) -> None:
        super().__init__()
        self.vae = vae.requires_grad_(False)
        cfg = vae.config
        self.z_dim = int(cfg.z_dim)
        self.spatial_factor = int(cfg.scale_factor_spatial or 2 ** len(cfg.temperal_downsample))
        self.temporal_factor = int(cfg.scale_factor_temporal or 2 ** sum(cfg.temperal_downsample))
        self.register_buffer("mean", torch.tensor(cfg.latents_mean).view(1, -1, 1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(cfg.latents_std).view(1, -1, 1, 1, 1), persistent=False)
        self.train(False)

    @torch.no_grad()
    def _encode_video(self, video: Tensor) -> Tensor:
        """(B, 3, T, H, W) in [0, 1] -> normalised latents (B, z, 1 + (T - 1) / 4, h, w)."""
        param = next(self.vae.parameters())
        mu = self.vae.encode((video * 2.0 - 1.0).to(param.dtype)).latent_dist.mode().float()
        return (mu - self.mean) / self.std

    def encode_images(self, images: Tensor) -> Tensor:
        return self._encode_video(images[:, :, None])[:, :, 0]

    def encode_future(self, current: Tensor, future: Tensor) -> Tensor:
        video = torch.cat([current[:, None], future], dim=1).transpose(1, 2)  # (B, 3, T, H, W)
        return self._encode_video(video)[:, :, 1:]

    def future_frame_offsets(self, n_latents: int, stride: int) -> list[int]:  # noqa: ARG002
        return list(range(1, self.temporal_factor * n_latents + 1))


# ----------------------------------------------------------------------------------------------
# Frozen text embeddings, computed once per instruction.
# ----------------------------------------------------------------------------------------------


class TextEmbedder:
    """instruction strings -> (embeddings (B, S, D), mask (B, S) bool or None); cached per string.

    Not an nn.Module on purpose: it has no trainable state and nothing of it is checkpointed.
    """

    def __init__(self) -> None:
        self._cache: dict[str, tuple[Tensor, Tensor | None]] = {}

    def _embed_one(self, text: str) -> tuple[Tensor, Tensor | None]:
        raise NotImplementedError

    def __call__(self, texts: Sequence[str], device: torch.device, cache: bool = True) -> tuple[Tensor, Tensor | None]:
        rows = {}
        for text in dict.fromkeys(texts):
            rows[text] = self._cache.get(text) or self._embed_one(text)
            if cache:
                self._cache[text] = rows[text]
        embs, masks = zip(*(rows[t] for t in texts), strict=True)
        emb = torch.stack(embs).to(device)
        mask = None if masks[0] is None else torch.stack(masks).to(device)
        return emb, mask


class HashedTextEmbedder(TextEmbedder):
    """Parameter-free stand-in for the text encoder (small preset): each lower-cased word maps to a
    fixed standard-normal vector seeded by its CRC32, plus a sinusoidal position code; padded to
    `max_tokens` with a mask. The DiT's cross-attention learns what the words mean; a task string
    never seen in training still embeds (unknown words get their own fixed vectors)."""

    def __init__(self, dim: int, max_tokens: int) -> None:
        super().__init__()
        self.dim, self.max_tokens = dim, max_tokens

    def _embed_one(self, text: str) -> tuple[Tensor, Tensor]:
        words = "".join(ch if ch.isalnum() else " " for ch in text.lower()).split()
        if len(words) > self.max_tokens:
            logger.warning("Instruction longer than text_max_tokens=%d words, truncated: %r", self.max_tokens, text)
            words = words[: self.max_tokens]
        words = words or [""]  # one token even for a string without words: an all-masked row is NaN
        emb = torch.zeros(self.max_tokens, self.dim)
        for i, word in enumerate(words):
            gen = torch.Generator().manual_seed(zlib.crc32(word.encode()))
            emb[i] = torch.randn(self.dim, generator=gen)
        emb[: len(words)] += 0.5 * sinusoid(torch.arange(len(words), dtype=torch.float32), self.dim)
        mask = torch.zeros(self.max_tokens, dtype=torch.bool)
        mask[: len(words)] = True
        return emb, mask


class CosmosPromptEmbedder(TextEmbedder):
    """Frozen Qwen2.5-VL prompt embeddings exactly as `Cosmos2_5_PredictBasePipeline` computes them
    (its own `_get_prompt_embeds`: chat template, every layer normalised and concatenated, 512
    tokens, no mask). The 7B encoder loads lazily on the first unseen instruction and can be
    dropped with `release()` once the instructions are cached."""

    def __init__(self, path: str, revision: str | None, max_tokens: int, dtype: torch.dtype) -> None:
        super().__init__()
        self.path, self.revision, self.max_tokens, self.dtype = path, revision, max_tokens, dtype
        self._encoder: Any = None

    def _load(self) -> Any:
        from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration

        device = "cuda" if torch.cuda.is_available() else "cpu"
        kw = {"revision": self.revision} if self.revision and not _is_local(self.path) else {}
        tokenizer = AutoTokenizer.from_pretrained(self.path, subfolder="tokenizer", **kw)
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
            self.path, subfolder="text_encoder", dtype=self.dtype, **kw
        )
        return _PromptEncoderShim(tokenizer, model.to(device).eval().requires_grad_(False))

    @torch.no_grad()
    def _embed_one(self, text: str) -> tuple[Tensor, None]:
        from diffusers import Cosmos2_5_PredictBasePipeline

        if self._encoder is None:
            self._encoder = self._load()
        shim = self._encoder
        emb = Cosmos2_5_PredictBasePipeline._get_prompt_embeds(
            shim, prompt=text, max_sequence_length=self.max_tokens, device=shim.device, dtype=self.dtype
        )
        return emb[0].cpu(), None

    def release(self) -> None:
        self._encoder = None


@dataclass
class _PromptEncoderShim:
    """The two attributes `Cosmos2_5_PredictBasePipeline._get_prompt_embeds` reads from `self`."""

    tokenizer: Any
    text_encoder: Any

    @property
    def device(self) -> torch.device:
        return next(self.text_encoder.parameters()).device


def sinusoid(pos: Tensor, dim: int) -> Tensor:
    """(N,) positions -> (N, dim) fixed sin/cos code."""
    half = dim // 2
    freq = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=pos.device) / half)
    ang = pos.float()[:, None] * freq[None]
    out = torch.cat([ang.sin(), ang.cos()], dim=-1)
    return F.pad(out, (0, dim - 2 * half))


# ----------------------------------------------------------------------------------------------
# The DiT, run block by block.
# ----------------------------------------------------------------------------------------------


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


@dataclass
class Features:
    """H: block k's activation flattened to tokens, with the token grid it came from."""

    tokens: Tensor  # (B, T * H * W, D), float32
    grid: tuple[int, int, int]  # (T, H, W) after patchify; frames ordered conditioning first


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
            raise ValueError(f"feature_block={feature_block} outside the DiT's blocks 0..{backbone.num_blocks - 1}")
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
        return self.features_at(cond, noise.to(cond.device), cond.new_full((b,), self.tau_v), context, context_mask)

    def features_at(
        self, cond: Tensor, gen: Tensor, tau: Tensor, context: Tensor, context_mask: Tensor | None
    ) -> Features:
        """Block k's activation for given generated latents gen at flow times tau (B,)."""
        inputs = self._inputs(cond, gen, tau, context, context_mask)
        tokens = self.backbone.run(inputs, upto=self.feature_block)
        return Features(tokens.float(), inputs.grid)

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
        self, cond: Tensor, n_gen: int, context: Tensor, context_mask: Tensor | None, steps: int,
        generator: torch.Generator | None = None,
    ) -> Tensor:  # fmt: skip
        """Iterative rectified-flow denoising (Euler, tau 1 -> 0) of the future latents: what a
        policy that first predicts the future video must do (the `endowam-speed` baseline)."""
        b, c, _, h, w = cond.shape
        x = torch.randn(b, c, n_gen, h, w, generator=generator, device=cond.device if generator is None else "cpu")
        x = x.to(cond.device)
        taus = torch.linspace(1.0, 0.0, steps + 1, device=cond.device)
        for i in range(steps):
            v = self.velocity(cond, x, taus[i].expand(b), context, context_mask)
            x = x + (taus[i + 1] - taus[i]) * v  # x_tau = (1 - tau) x0 + tau eps, v = eps - x0
        return x


# ----------------------------------------------------------------------------------------------
# Building the presets.
# ----------------------------------------------------------------------------------------------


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
    return cls.from_pretrained(path, subfolder="vae", revision=None if _is_local(path) else revision, torch_dtype=dtype)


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
    transformer.add_adapter(LoraConfig(r=rank, lora_alpha=alpha, target_modules=list(targets), init_lora_weights=True))
