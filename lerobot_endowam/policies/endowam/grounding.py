"""Grounding branches of EndoWAM (paper Sec. 3.2-3.4). All of them are training-only readers of H,
except the EG crop, which is an input.

- `GroundingDiT` ("fg", the paper's EndoWAM): reconstructs the latents of the target crops of the
  future frames with epsilon prediction under a cosine schedule, conditioned on H projected and
  resampled to a few tokens; the loss is masked by the target flag u_n. The denoiser is a small
  diffusers `CosmosTransformer3DModel`: the crops of the future frames form a short video, each
  crop with its own diffusion step.
- `OBBHead` ("cg"): regresses the future boxes (cx, cy, w, h, sin 2theta, cos 2theta) from H.
- `RegionMapHead` (`lambda_region_map`, any variant): a dense map of where the current frame's
  task region lies, per sub-cell of H's current-frame tokens (`box_occupancy` is its target);
  with `map_conditioning` it also runs at inference, and the action expert reads its `map_summary`.
- "fg_gen" needs only `crop_obb` (its crops become extra generated frames of the world model).
- "eg": `detector_boxes` finds the current task region in the pixels (the baseline servo's
  detector, `policies/lumen_detector.py`, stands in for a fine-tuned grounding expert), `crop_obb`
  cuts it out.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from ..lumen_detector import detect
from ..lumen_servo.configuration_lumen_servo import LumenServoConfig
from .action_expert import ContextProjection
from .world_model import Features

MIN_BOX = 0.02  # smallest box side (image fraction) a crop is taken from


def crop_obb(images: Tensor, obb: Tensor, size: int) -> Tensor:
    """Rotated-box crops. images (N, 3, H, W); obb (N, 5) = (cx, cy, w, h, angle) with cx, cy, w, h
    image fractions (origin top-left, y down) and angle counter-clockwise in the image (schema.py);
    -> (N, 3, size, size), the box's width axis along the crop's x."""
    n, _, h_img, w_img = images.shape
    cx, cy = obb[:, 0], obb[:, 1]
    w, h = obb[:, 2].clamp_min(MIN_BOX), obb[:, 3].clamp_min(MIN_BOX)
    cos, sin = torch.cos(obb[:, 4]), torch.sin(obb[:, 4])
    # Crop (u, v) in [-1, 1]^2 -> image offset u (wW/2) e1 + v (hH/2) e2 with e1 = (cos, -sin) and
    # e2 = (sin, cos) in (x right, y down) pixels, written in grid_sample's normalised coordinates.
    theta = torch.stack(
        [
            torch.stack([w * cos, h * sin * (h_img / w_img), 2 * cx - 1], dim=-1),
            torch.stack([-w * sin * (w_img / h_img), h * cos, 2 * cy - 1], dim=-1),
        ],
        dim=1,
    )
    grid = F.affine_grid(theta.float(), [n, 3, size, size], align_corners=False)
    return F.grid_sample(images.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def obb_regression_target(obb: Tensor) -> Tensor:
    """(..., 5) box -> (..., 6) = (cx, cy, w, h, sin 2a, cos 2a): continuous in the angle, which a
    box only defines modulo pi."""
    a2 = 2 * obb[..., 4]
    return torch.cat([obb[..., :4], torch.sin(a2)[..., None], torch.cos(a2)[..., None]], dim=-1)


def detector_boxes(images: Tensor, min_side: float = 0.25) -> Tensor:
    """(B, 3, H, W) in [0, 1] -> (B, 5) box of the current task region: the colour-outlier target
    blob if one is seen, else the dark lumen (the `lumen_servo` detector; it is the "grounding
    expert" of the EG variant, used identically in training and at inference)."""
    det = detect(images, _detector_config())
    use_t = det.target_visible[:, None]
    xy = torch.where(use_t, det.target_xy, det.lumen_xy)  # normalised, y up, half height = 1
    radius = torch.where(det.target_visible, det.target_radius, det.lumen_radius)
    side = (3.0 * radius).clamp_min(
        2 * min_side
    ) / 2.0  # image fraction: 1.5 x the blob diameter, >= min_side
    cx = 0.5 + xy[:, 0] * (images.shape[-2] / images.shape[-1]) / 2.0
    cy = 0.5 - xy[:, 1] / 2.0
    zeros = torch.zeros_like(cx)
    return torch.stack([cx, cy, side, side, zeros], dim=-1)


@functools.cache
def _detector_config() -> LumenServoConfig:
    return LumenServoConfig(device="cpu")


def box_occupancy(obb: Tensor, grid: tuple[int, int], samples: int = 4) -> Tensor:
    """(N, 5) boxes -> (N, h, w): the share of each cell of an h x w grid over the image that the
    rotated box covers, from samples x samples points per cell (schema.py's box convention; a
    square image, as EndoMotion's are, so width and height fractions share one unit)."""
    h, w = grid
    ys = (torch.arange(h * samples, device=obb.device, dtype=torch.float32) + 0.5) / (h * samples)
    xs = (torch.arange(w * samples, device=obb.device, dtype=torch.float32) + 0.5) / (w * samples)
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    o = obb.float()
    dx, dy = xx[None] - o[:, 0, None, None], yy[None] - o[:, 1, None, None]
    cos, sin = torch.cos(o[:, 4])[:, None, None], torch.sin(o[:, 4])[:, None, None]
    # The point in the box's frame: its width axis is (cos, -sin) in (x right, y down), see crop_obb.
    u, v = dx * cos - dy * sin, dx * sin + dy * cos
    inside = (u.abs() <= o[:, 2, None, None] / 2) & (v.abs() <= o[:, 3, None, None] / 2)
    return inside.float().unflatten(1, (h, samples)).unflatten(3, (w, samples)).mean(dim=(2, 4))


def annotated_map_logits(obb: Tensor, grid: tuple[int, int]) -> Tensor:
    """(N, 5) annotated boxes -> (N, h, w) map logits of their cell coverage (clamped at 1e-3 from 0
    and 1): the annotated region as a region map would give it."""
    return torch.logit(box_occupancy(obb, grid), eps=1e-3)


def with_annotated_region(logits: Tensor, obb: Tensor, where: Tensor) -> Tensor:
    """(N, h, w) map logits with the annotated boxes obb (N, 5) in their place on the samples where
    `where` (N,) is true: for `map_teacher_forcing` and the learning curve's "with the annotated
    map" accuracy."""
    annotated = annotated_map_logits(obb, tuple(logits.shape[-2:])).to(logits.dtype)
    return torch.where(where[:, None, None], annotated, logits)


def _peak_blob(logits: Tensor) -> Tensor:
    """(N, h, w) map logits -> (N, h, w) the peak blob's probabilities, zero outside it: the cells
    connected to the most probable one with at least half its probability (a flood fill through
    8-neighbours)."""
    p = torch.sigmoid(logits.float())[:, None]  # (N, 1, h, w)
    n, _, h, w = p.shape
    peak = p.flatten(1).max(-1).values.view(n, 1, 1, 1)
    bright = p >= 0.5 * peak
    blob = (p == peak) & bright
    blob = blob & (blob.flatten(1).cumsum(-1).view_as(blob) == 1)  # one peak cell where several tie
    for _ in range(h + w):  # grow the peak's cell through its bright 8-neighbours
        grown = F.max_pool2d(blob.float(), 3, stride=1, padding=1).bool() & bright
        if torch.equal(grown, blob):
            break
        blob = grown
    return (p * blob)[:, 0]


def _blob_centre(weight: Tensor) -> Tensor:
    """(N, h, w) non-negative weights -> (N, 2) their mean cell centre (x, y) in image fractions."""
    h, w = weight.shape[-2:]
    mass = weight.sum(dim=(1, 2))
    xs = (torch.arange(w, device=weight.device, dtype=weight.dtype) + 0.5) / w
    ys = (torch.arange(h, device=weight.device, dtype=weight.dtype) + 0.5) / h
    return torch.stack([(weight.sum(1) * xs).sum(-1) / mass, (weight.sum(2) * ys).sum(-1) / mass], dim=-1)


def map_centre(logits: Tensor) -> Tensor:
    """(N, h, w) map logits -> (N, 2) centre (x, y) in image fractions of the map's peak blob: the
    probability-weighted mean of the cell centres over the cells connected to the most probable
    one with at least half its probability. Not the whole map's mean: the background's small
    probabilities would pull that towards the image centre, and it would fall between two blobs."""
    return _blob_centre(_peak_blob(logits))


MAP_SUMMARY = ("dx", "dy", "size", "peak")  # map_summary's columns


def map_summary(logits: Tensor) -> Tensor:
    """(N, h, w) map logits -> (N, 4) what the steering rule reads of a region, from the map's peak
    blob: its centre's offset from the view's centre (dx, dy in view radii, x right, y down), its
    size (the side of a square of the blob's probability mass, in view radii) and its peak
    probability (how sure the map is). What the action expert reads with `map_conditioning`."""
    blob = _peak_blob(logits)
    h, w = blob.shape[-2:]
    offset = 2.0 * _blob_centre(blob) - 1.0
    size = 2.0 * (blob.sum(dim=(1, 2)) / (h * w)).sqrt()
    peak = blob.flatten(1).max(-1).values
    return torch.cat([offset, size[:, None], peak[:, None]], dim=-1)


class RegionMapHead(nn.Module):
    """Dense grounding (training only, unless the action expert reads it: `map_conditioning`): each
    of H's current-frame tokens predicts a p x p patch of a map of the current task region (p =
    `upsample`, the DiT's own patch size un-done, so the map has the latent grid's resolution:
    16 x 16 cells of 8 x 8 pixels at 128 px for the small preset). `predict` gives the map, `loss`
    scores it: EndoWAM predicts it once a step for both the loss and the action expert.

    A box regressed from a resampled summary of H (`OBBHead`) places the 6-27 pixel target to a
    median 0.13-0.17 of the view radius from step 1,000 of training to 6,000, whatever else changed;
    per-token supervision asks every token of H whether the region covers it, the usual remedy
    for localisation learned through a coordinate regression."""

    def __init__(self, context_dim: int, upsample: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(context_dim)
        self.out = nn.Linear(context_dim, upsample * upsample)
        self.upsample = upsample

    def predict(self, feats: Features) -> Tensor:
        """(B, h * p, w * p) logits over the current frame (H's frame `latent_frame`)."""
        t, h, w = feats.grid
        tokens = feats.tokens.unflatten(1, (t, h, w))[:, feats.latent_frame]  # (B, h, w, D)
        x = self.out(self.norm(tokens)).unflatten(-1, (self.upsample, self.upsample))  # (B, h, w, p, p)
        return x.permute(0, 1, 3, 2, 4).reshape(x.shape[0], h * self.upsample, w * self.upsample)

    @staticmethod
    def loss(logits: Tensor, obb: Tensor, valid: Tensor) -> Tensor:
        """Binary cross-entropy of map logits (B, h, w) against `box_occupancy` of obb (B, 5) plus a
        soft Dice term (the region is a few cells of 256: the Dice term keeps the loss from settling
        on an empty map), averaged over the samples weighted by valid (B,)."""
        logits = logits.float()
        target = box_occupancy(obb, tuple(logits.shape[-2:]))
        bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none").mean(dim=(1, 2))
        p = torch.sigmoid(logits)
        dice = 1 - (2 * (p * target).sum(dim=(1, 2)) + 1) / (p.sum(dim=(1, 2)) + target.sum(dim=(1, 2)) + 1)
        return ((bce + dice) * valid).sum() / valid.sum().clamp_min(1.0)


class Resampler(nn.Module):
    """Project H (and, with `latent_dim`, the current frame's fine tokens) and resample it to
    `n_tokens` learned queries (one cross-attention + MLP)."""

    def __init__(self, in_dim: int, dim: int, n_tokens: int, latent_dim: int | None = None) -> None:
        super().__init__()
        self.context = ContextProjection(in_dim, dim, latent_dim)
        self.queries = nn.Parameter(torch.randn(n_tokens, dim) * 0.02)
        self.norm = nn.LayerNorm(dim)
        self.attn = nn.MultiheadAttention(dim, max(1, dim // 32), batch_first=True)
        self.ff = nn.Sequential(
            nn.LayerNorm(dim), nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim)
        )

    def forward(self, feats: Features) -> Tensor:
        kv = self.context(feats)
        q = self.queries[None].expand(kv.shape[0], -1, -1)
        x = q + self.attn(self.norm(q), kv, kv, need_weights=False)[0]
        return x + self.ff(x)


class GroundingDiT(nn.Module):
    """Epsilon-prediction denoiser of future target-crop latents, conditioned on resampled H."""

    def __init__(self, context_dim: int, dit_kwargs: dict, n_tokens: int, steps: int) -> None:
        super().__init__()
        from diffusers import CosmosTransformer3DModel, DDPMScheduler

        self.resampler = Resampler(context_dim, int(dit_kwargs["text_embed_dim"]), n_tokens)
        self.denoiser = CosmosTransformer3DModel(**dit_kwargs)
        # The cosine schedule of Nichol & Dhariwal ("squaredcos_cap_v2").
        schedule = DDPMScheduler(num_train_timesteps=steps, beta_schedule="squaredcos_cap_v2")
        self.register_buffer("alphas_cumprod", schedule.alphas_cumprod.float(), persistent=False)
        self.steps = steps

    def forward(self, feats: Features, z_target: Tensor, valid: Tensor) -> Tensor:
        """Masked epsilon loss. z_target (B, C, N, h, w): latents of the N future crops;
        valid (B, N): u_n (target detected and the frame inside the episode)."""
        b, _, n = z_target.shape[:3]
        s = torch.randint(0, self.steps, (b, n), device=z_target.device)
        eps = torch.randn_like(z_target)
        ab = self.alphas_cumprod[s].view(b, 1, n, 1, 1)
        z_s = ab.sqrt() * z_target + (1 - ab).sqrt() * eps
        context = self.resampler(feats)
        t = (s.float() / self.steps).view(b, 1, n, 1, 1)
        eps_hat = self.denoiser(
            hidden_states=z_s, timestep=t, encoder_hidden_states=context, return_dict=False
        )[0]
        per_frame = (eps_hat.float() - eps).pow(2).mean(dim=(1, 3, 4))  # (B, N)
        return (per_frame * valid).sum() / valid.sum().clamp_min(1.0)


class OBBHead(nn.Module):
    """CG variant: one query per future frame reads H and regresses its box (6 numbers). Also the
    current-region box head (`lambda_box`), which reads what the action expert reads."""

    def __init__(
        self, context_dim: int, n_frames: int, dim: int = 128, latent_dim: int | None = None
    ) -> None:
        super().__init__()
        self.resampler = Resampler(context_dim, dim, n_frames, latent_dim)
        self.out = nn.Linear(dim, 6)

    def predict(self, feats: Features) -> Tensor:
        """(B, N, 6) boxes as `obb_regression_target` writes them: (cx, cy, w, h, sin 2a, cos 2a)."""
        return self.out(self.resampler(feats))

    def forward(self, feats: Features, obb: Tensor, valid: Tensor) -> Tensor:
        """Masked smooth-L1 loss against the future boxes obb (B, N, 5), valid (B, N)."""
        pred = self.predict(feats)
        err = F.smooth_l1_loss(pred, obb_regression_target(obb), reduction="none", beta=0.1).mean(-1)
        return (err * valid).sum() / valid.sum().clamp_min(1.0)


__all__ = [
    "MAP_SUMMARY",
    "GroundingDiT",
    "OBBHead",
    "RegionMapHead",
    "annotated_map_logits",
    "box_occupancy",
    "crop_obb",
    "detector_boxes",
    "map_centre",
    "map_summary",
    "obb_regression_target",
    "with_annotated_region",
]
