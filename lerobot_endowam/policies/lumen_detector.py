"""The pixel lumen/target detector of both policies: `lumen_servo` steers by it, EndoWAM-EG grounds
with it (`grounding.detector_boxes`). Its own module so that EndoWAM needs none of the servo's policy
code; its thresholds stay the fields of `LumenServoConfig`.

Per frame (batched over B, torch, deterministic):
1. Blur the image inside the circular region of interest (normalised box blur, twice).
2. Lumen: the darkest `dark_quantile` of ROI pixels (luminance); centroid = direction.
3. Target: pixels whose chromaticity is far from the image's median (mucosa) chromaticity,
   excluding dark and highlight pixels (see `LumenServoConfig` for the exact rule).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor

if TYPE_CHECKING:  # the annotation only: the detector reads the thresholds, nothing else
    from .lumen_servo.configuration_lumen_servo import LumenServoConfig


@dataclass
class Detection:
    """Per-image detections, normalised coordinates (x right, y up, half image height = 1)."""

    lumen_visible: Tensor  # (B,) bool
    lumen_xy: Tensor  # (B, 2)
    lumen_radius: Tensor  # (B,)
    target_visible: Tensor  # (B,) bool
    target_xy: Tensor  # (B, 2)
    target_radius: Tensor  # (B,)


def _box_blur(x: Tensor, k: int) -> Tensor:
    """k x k box blur as two 1-D passes (2k instead of k^2 operations per pixel)."""
    if k <= 1:
        return x
    x = F.avg_pool2d(x, kernel_size=(k, 1), stride=1, padding=(k // 2, 0), count_include_pad=True)
    return F.avg_pool2d(x, kernel_size=(1, k), stride=1, padding=(0, k // 2), count_include_pad=True)


def detect(images: Tensor, cfg: LumenServoConfig) -> Detection:
    """Find the dark lumen and a colour-outlier target blob in (B, 3, H, W) images in [0, 1]."""
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"expected (B, 3, H, W) images, got {tuple(images.shape)}")
    img = images.float().clamp(0.0, 1.0)
    b, _, h, w = img.shape
    dev = img.device
    half = h / 2.0
    rows = torch.arange(h, device=dev, dtype=torch.float32)
    cols = torch.arange(w, device=dev, dtype=torch.float32)
    yy = -(rows[:, None] - (h - 1) / 2.0) / half  # up
    xx = (cols[None, :] - (w - 1) / 2.0) / half  # right
    yy, xx = yy.expand(h, w), xx.expand(h, w)
    roi = (xx * xx + yy * yy) <= cfg.roi_radius**2  # (H, W)
    n_roi = int(roi.sum())

    # Normalised blur: blur(img * roi) / blur(roi), so outside-FOV black does not bleed in.
    k = int(round(cfg.blur_frac * min(h, w)))
    k = k + 1 if k % 2 == 0 else k
    m = roi.float()[None, None]
    num = _box_blur(_box_blur(img * m, k), k)
    den = _box_blur(_box_blur(m, k), k).clamp_min(1e-6)
    blur = num / den  # (B, 3, H, W)

    r, g, bl = blur[:, 0], blur[:, 1], blur[:, 2]
    lum = 0.299 * r + 0.587 * g + 0.114 * bl  # (B, H, W)
    lum_roi = lum[:, roi]  # (B, N)
    xs, ys = xx[roi], yy[roi]  # (N,)
    # Flat-field: divide out the optics' radial fall-off before judging darkness.
    flat = lum_roi / (1.0 - cfg.vignette * (xs * xs + ys * ys)).clamp_min(0.05)

    # --- lumen: the darkest pixels ---------------------------------------------------------------
    y_q = torch.quantile(flat, cfg.dark_quantile, dim=1, keepdim=True)  # (B, 1)
    y_med = torch.quantile(flat, 0.5, dim=1, keepdim=True)
    y_min = flat.min(dim=1, keepdim=True).values
    thr = torch.minimum(y_q, y_min + cfg.lumen_extent * (y_med - y_min))
    wd = (thr - flat).clamp_min(0.0) + (flat <= thr).float() * 1e-6  # darker pixels weigh more
    cnt = wd.sum(1).clamp_min(1e-12)
    lumen_xy = torch.stack([(wd * xs).sum(1) / cnt, (wd * ys).sum(1) / cnt], dim=1)
    px_area = (1.0 / half) ** 2  # one pixel in normalised units
    lumen_radius = torch.sqrt((flat <= thr).float().sum(1) * px_area / math.pi)
    contrast = ((y_med - y_min) / y_med.clamp_min(1e-6)).squeeze(1)
    lumen_visible = contrast >= cfg.lumen_min_contrast

    # --- target: chromaticity far from the mucosa's ----------------------------------------------
    rgb_roi = blur.permute(0, 2, 3, 1)[:, roi]  # (B, N, 3)
    s = rgb_roi.sum(-1, keepdim=True).clamp_min(1e-6)
    chroma = rgb_roi / s
    mx = rgb_roi.max(-1).values
    mn = rgb_roi.min(-1).values
    sat = (mx - mn) / mx.clamp_min(1e-6)
    lit = (lum_roi >= cfg.target_min_lum) & (lum_roi <= cfg.target_max_lum)
    # Mucosa reference: median chromaticity of the lit pixels of the ROI's outer ring (a centred
    # target, the one being approached, is least likely there); fall back to all lit pixels,
    # then to all ROI pixels.
    ring = (xs * xs + ys * ys) >= (cfg.mucosa_ring * cfg.roi_radius) ** 2  # (N,)
    ref = torch.empty(b, 3, device=dev)
    for i in range(b):
        for sel in (lit[i] & ring, lit[i]):
            if int(sel.sum()) >= 16:
                ref[i] = chroma[i][sel].median(dim=0).values
                break
        else:
            ref[i] = chroma[i].median(dim=0).values
    # Colour distance to the mucosa, ignoring desaturation: the part of the chromaticity offset
    # that points from the mucosa toward grey (1/3, 1/3, 1/3) is what mixing in white or grey
    # does (bubbles, specular highlights, lens haze), so only its positive (more saturated) side
    # counts, together with the whole hue change perpendicular to it.
    d = chroma - ref[:, None, :]  # (B, N, 3)
    u = ref - 1.0 / 3.0
    u = u / u.norm(dim=-1, keepdim=True).clamp_min(1e-6)  # (B, 3): direction of saturation
    d_par = (d * u[:, None, :]).sum(-1)  # (B, N)
    d_perp = d - d_par[..., None] * u[:, None, :]
    dist = torch.sqrt(d_perp.pow(2).sum(-1) + d_par.clamp_min(0.0).pow(2))
    cand = lit & (sat >= cfg.target_min_saturation) & (dist >= cfg.target_chroma_dist)
    wc = cand.float()
    ccnt = wc.sum(1)
    target_visible = ccnt >= cfg.target_min_frac * n_roi
    cc = ccnt.clamp_min(1.0)
    target_xy = torch.stack([(wc * xs).sum(1) / cc, (wc * ys).sum(1) / cc], dim=1)
    target_radius = torch.sqrt(ccnt * px_area / math.pi)

    return Detection(lumen_visible, lumen_xy, lumen_radius, target_visible, target_xy, target_radius)
