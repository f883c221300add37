"""`lumen_servo`: classical pixel-only visual servoing for the endoscope env (no learnable weights).

Per frame (batched over B, torch, deterministic):
1. Blur the image inside the circular region of interest (normalised box blur, twice).
2. Lumen: the darkest `dark_quantile` of ROI pixels (luminance); centroid = direction.
3. Target: pixels whose chromaticity is far from the image's median (mucosa) chromaticity,
   excluding dark and highlight pixels (see `LumenServoConfig` for the exact rule).
4. Command: `steer()` (lerobot_env_endoscope.steering) toward the target's centroid when it is
   visible, else toward the lumen's centroid; retract when neither is visible.

It is the benchmark's "naive pixel servo": it does not read the instruction, so it cannot tell
the instructed target from a look-alike, and it has no memory through occlusions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from lerobot_env_endoscope.scene import HALF_FOV_DEG
from lerobot_env_endoscope.scope import BEND_STEP_DEG, ROLL_STEP_DEG
from lerobot_env_endoscope.steering import steer

from .configuration_lumen_servo import LumenServoConfig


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


def command(det: Detection, cfg: LumenServoConfig, bend_rad: np.ndarray | None = None) -> np.ndarray:
    """(B, 3) float32 commands in [-1, 1] from detections (one steer() call per image)."""
    out = np.zeros((det.lumen_xy.shape[0], 3), dtype=np.float32)
    t_vis = det.target_visible.cpu().numpy()
    l_vis = det.lumen_visible.cpu().numpy()
    t_xy = det.target_xy.cpu().double().numpy()
    l_xy = det.lumen_xy.cpu().double().numpy()
    t_rad = det.target_radius.cpu().double().numpy()
    kw = dict(
        half_fov_deg=HALF_FOV_DEG,
        roll_step_deg=ROLL_STEP_DEG,
        bend_step_deg=BEND_STEP_DEG,
        close_radius=cfg.close_radius,
        centred=cfg.centred,
    )
    bends = np.zeros(out.shape[0]) if bend_rad is None else np.asarray(bend_rad, dtype=np.float64)
    for i in range(out.shape[0]):
        if t_vis[i]:
            dx, dy = t_xy[i]
            out[i] = steer(dx, dy, float(t_rad[i]), advance=bool(t_rad[i] < cfg.target_hold_radius),
                           bend_rad=float(bends[i]), **kw)
        elif l_vis[i]:
            dx, dy = l_xy[i]
            out[i] = steer(dx, dy, 0.0, advance=True, bend_rad=float(bends[i]), **kw)
        else:
            out[i] = (-cfg.lost_retract, 0.0, 0.0)
    return out


class LumenServoPolicy(PreTrainedPolicy):
    """Steer toward the target blob when visible, else toward the darkest region (the lumen)."""

    config_class = LumenServoConfig
    name = "lumen_servo"

    def __init__(self, config: LumenServoConfig, **kwargs):
        # make_policy passes dataset_stats= / dataset_meta= when built from a dataset: unused.
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.image_key = config.resolved_image_key
        self.last_detection: Detection | None = None

    def get_optim_params(self) -> list:
        # Called by lerobot-train's optimizer factory only: fail with a clear message rather than
        # torch's "optimizer got an empty parameter list".
        raise ValueError(
            "lumen_servo is a classical servo with no learnable weights: nothing to train. "
            "Evaluate it directly: lerobot-eval --policy.type=lumen_servo --env.type=endoscope ..."
        )

    def reset(self) -> None:
        self.last_detection = None

    def _images(self, batch: dict[str, Tensor]) -> Tensor:
        if self.image_key not in batch:
            raise KeyError(f"lumen_servo needs {self.image_key!r} in the batch, got {sorted(batch)}")
        img = batch[self.image_key]
        if img.ndim == 5:  # (B, T, 3, H, W): use the latest frame
            img = img[:, -1]
        return img

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        img = self._images(batch)
        det = detect(img, self.config)
        self.last_detection = det
        state = batch.get(OBS_STATE)
        bend = None if state is None else state.reshape(state.shape[0], -1)[:, 2].cpu().numpy()
        act = torch.from_numpy(command(det, self.config, bend)).to(img.device)
        return act[:, None, :]  # (B, 1, 3)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        return self.predict_action_chunk(batch)[:, 0]

    def forward(self, batch: dict[str, Tensor], **kwargs) -> tuple[Tensor, dict]:
        """No training: the loss is the servo's L1 gap to the batch's actions (a diagnostic only)."""
        pred = self.predict_action_chunk(batch)[:, 0]
        if ACTION in batch:
            target = batch[ACTION]
            if target.ndim == 3:
                target = target[:, 0]
            loss = (pred - target.to(pred)).abs().mean()
        else:
            loss = pred.new_zeros(())
        return loss, {"l1_to_actions": float(loss)}
