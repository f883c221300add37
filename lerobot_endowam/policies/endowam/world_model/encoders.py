"""Latent encoders of the world model: frames in [0, 1] -> latents of roughly unit variance.

Frozen and never checkpointed (the DiT only ever sees their latents): the small preset's
parameter-free block DCT and the 2B preset's Wan2.1 VAE behind one `LatentEncoder` interface.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn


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


def dct_kept(luma_diagonals: int, chroma_diagonals: int) -> list[tuple[int, int, int]]:
    """(colour channel, u, v) of the kept frequencies per 8x8 block: u + v < the channel's diagonals."""
    for name, n in (("luma_diagonals", luma_diagonals), ("chroma_diagonals", chroma_diagonals)):
        if not isinstance(n, int) or not 1 <= n <= 15:
            raise ValueError(f"{name} must be an int in [1, 15] (an 8x8 block has 15 diagonals), got {n!r}")
    return [
        (c, u, s - u)
        for c, n in ((0, luma_diagonals), (1, chroma_diagonals), (2, chroma_diagonals))
        for s in range(n)
        for u in range(s + 1)
        if u < 8 and s - u < 8
    ]


def _dct_basis(kept: list[tuple[int, int, int]]) -> Tensor:
    """(len(kept), 3, 8, 8) orthonormal basis of the kept frequencies (a stride-8 conv's weight)."""
    c = _dct_matrix(8)
    basis = torch.zeros(len(kept), 3, 8, 8, dtype=torch.float64)
    for i, (colour, u, v) in enumerate(kept):
        basis[i, colour] = torch.outer(c[u], c[v])
    return basis.float()


def _block_dct(images: Tensor, basis: Tensor, rgb_to_ycc: Tensor) -> Tensor:
    """(N, 3, H, W) in [0, 1] -> (N, len(basis), H / 8, W / 8) raw block-DCT coefficients of YCbCr."""
    ycc = torch.einsum("ij,njhw->nihw", rgb_to_ycc, images.float() * 2.0 - 1.0)
    return F.conv2d(ycc, basis, stride=8)


def _inverse_block_dct(coeffs: Tensor, basis: Tensor, rgb_to_ycc: Tensor) -> Tensor:
    """Raw coefficients -> the (N, 3, H, W) picture in [0, 1] they carry (exact on the kept ones)."""
    ycc = F.conv_transpose2d(coeffs, basis, stride=8)
    rgb = torch.einsum("ij,njhw->nihw", torch.linalg.inv(rgb_to_ycc), ycc)
    return ((rgb + 1.0) / 2.0).clamp(0.0, 1.0)


def block_dct_lowpass(images: Tensor, kept: list[tuple[int, int, int]]) -> Tensor:
    """(N, 3, H, W) in [0, 1] -> the picture that only the `kept` block-DCT frequencies carry (what a
    reader of such latents can at best see); H and W must be multiples of 8."""
    if images.shape[-1] % 8 or images.shape[-2] % 8:
        raise ValueError(f"block_dct_lowpass needs H and W divisible by 8, got {tuple(images.shape[-2:])}")
    basis, rgb_to_ycc = _dct_basis(kept).to(images.device), _RGB_TO_YCC.float().to(images.device)
    return _inverse_block_dct(_block_dct(images, basis, rgb_to_ycc), basis, rgb_to_ycc)


# Kept frequencies of the small preset: luma u + v <= 3 (10), chroma u + v <= 1 (3 + 3).
_DCT_KEPT = dct_kept(4, 2)
# Per-channel mean/std of the kept coefficients, computed once from expert-rollout frames of the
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
        # Non-persistent buffers: nothing of the encoder goes into a checkpoint.
        self.register_buffer("basis", _dct_basis(_DCT_KEPT), persistent=False)
        self.register_buffer("rgb_to_ycc", _RGB_TO_YCC.float(), persistent=False)
        self.register_buffer("mean", torch.tensor(_DCT_MEAN).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_DCT_STD).view(1, -1, 1, 1), persistent=False)
        self.train(False)

    def encode_images(self, images: Tensor) -> Tensor:
        return (_block_dct(images, self.basis, self.rgb_to_ycc) - self.mean) / self.std

    def decode_images(self, latents: Tensor) -> Tensor:
        """Exact inverse on the kept frequencies (low-pass picture); visualisation only."""
        return _inverse_block_dct(latents * self.std + self.mean, self.basis, self.rgb_to_ycc)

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
