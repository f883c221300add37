"""`lumen_servo`: classical visual servoing for the endoscope env (the frame, and the bending from the state).

Per frame (batched over B, torch, deterministic):
1-3. `lerobot_endowam.policies.lumen_detector.detect`: blur inside the circular region of interest,
   the dark lumen and a colour-outlier target blob (the same detector EndoWAM-EG grounds with).
4. Command: `steer()` (lerobot_env_endoscope.steering) toward the target's centroid when it is
   visible, else toward the lumen's centroid; retract when neither is visible.

It is the benchmark's "naive pixel servo": it does not read the instruction, so it cannot tell
the instructed target from a look-alike, and it has no memory through occlusions.
"""

from __future__ import annotations

import numpy as np
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from lerobot_env_endoscope.optics import HALF_FOV_DEG
from lerobot_env_endoscope.scope import BEND_STEP_DEG, ROLL_STEP_DEG
from lerobot_env_endoscope.steering import steer

from ..lumen_detector import Detection, detect
from .configuration_lumen_servo import LumenServoConfig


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
            out[i] = steer(
                dx,
                dy,
                float(t_rad[i]),
                advance=bool(t_rad[i] < cfg.target_hold_radius),
                bend_rad=float(bends[i]),
                **kw,
            )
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
