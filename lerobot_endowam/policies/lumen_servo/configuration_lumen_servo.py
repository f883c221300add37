"""Config of `lumen_servo`: a classical visual-servoing baseline (the frame, and the bending from the state; no weights).

`lerobot-eval --policy.type=lumen_servo --env.type=endoscope --env.task=ureteroscopy` runs it
without a checkpoint: `make_policy` fills `input_features`/`output_features` from the env config.
See `modeling_lumen_servo.py` for the rule and `policies/lumen_detector.py` for the detector; every
threshold is here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig

DEFAULT_IMAGE_KEY = "observation.images.endoscope"


@PreTrainedConfig.register_subclass("lumen_servo")
@dataclass
class LumenServoConfig(PreTrainedConfig):
    """Thresholds of the lumen/target detector and the steering rule.

    Image geometry (normalised coordinates as in `lerobot_env_endoscope.steering`: origin at the
    image centre, x right, y up, half the image height = 1):
      roi_radius: only pixels with normalised radius <= roi_radius are analysed (keeps the black
        outside of the circular field of view and its vignetted rim out of "darkest region").
      blur_frac: side of the box blur (applied twice, ~Gaussian) as a fraction of the image side.
        The blur is normalised by the blurred ROI mask, so the black outside does not bleed in.

    Lumen (the dark region): luminance Y = 0.299 R + 0.587 G + 0.114 B of the blurred image,
    divided by the optics' radial fall-off 1 - vignette * r^2 (flat-field correction; the env's
    `optics.fov_mask` darkens the rim by 25%, which would otherwise pull "darkest" outward).
      dark_quantile / lumen_extent: the lumen pixels are those with
        Y <= min(quantile(Y, dark_quantile), Y_min + lumen_extent * (Y_median - Y_min)),
        i.e. at most the darkest few percent, and only those close to the darkest value (a small
        distant orifice covers far fewer pixels than the quantile). Their centroid, weighted by
        how much darker than the threshold each pixel is, is the direction to steer to; their
        area gives the apparent radius sqrt(area / pi) (informational: the lumen never triggers
        a retract, a big dark region is open space ahead).
      lumen_min_contrast: the lumen is "visible" only when (Y_median - Y_min) / Y_median >= this
        (a close wall fills the view with nearly uniform bright mucosa).

    Target (a blob whose colour is far from the mucosa): chromaticity c = rgb / (r + g + b) of
    the blurred image (brightness-invariant, so the spotlight's fall-off does not matter); the
    mucosa reference c_m is the median chromaticity of the lit pixels in the ROI's outer ring
    (normalised radius >= mucosa_ring * roi_radius: the mucosa fills most of it, and a centred,
    close target does not), so it follows procedure, texture and lighting. With
    u = (c_m - grey) / |c_m - grey| (grey = (1/3, 1/3, 1/3)) and d = c - c_m split into
    d_par = d . u and d_perp = d - d_par u, the colour distance is
        dist = sqrt(|d_perp|^2 + max(d_par, 0)^2),
    i.e. a hue change or a more saturated colour counts, a shift toward grey does not (mixing
    in white or grey is what bubbles, specular highlights and lens haze do). A pixel is a
    target candidate when
        target_min_lum <= Y <= target_max_lum          (not the dark lumen, not a highlight)
        and saturation (max - min) / max >= target_min_saturation
        and dist >= target_chroma_dist.
      A yellow stone (ureteroscopy, dist ~0.12 from its mucosa) and a red lesion (esophagus,
      ~0.2) pass the default 0.07; the salmon papilla (ERCP) has nearly the duodenal mucosa's
      colour (~0.04), so a pixel servo mostly misses it (the benchmark's point, not a bug here).
      The rule does not read the instruction, so a look-alike distractor is as good as the
      target to it.
      target_min_frac: the target is "visible" when candidates cover >= this fraction of the ROI;
        its centroid is the direction, sqrt(area / pi) its apparent radius.

    Steering (`lerobot_env_endoscope.steering.steer`): toward the target when visible, else
    toward the lumen.
      target_hold_radius: once the target's apparent radius reaches it, stop advancing and only
        keep it centred (steer(..., advance=False)).
      close_radius / centred: passed to steer() (retract when the target looks bigger than
        close_radius; advance at full rate only when the region is within `centred`).
      lost_retract: insertion command (retract, >= 0) when neither lumen nor target is visible.
    The current bending (observation.state[2], the robot's own encoder) is passed to steer() so
    a bent tip keeps deflecting the way it is bent (no roll dithering at +/-90 degrees).
    """

    n_obs_steps: int = 1
    image_key: str | None = None  # None: "observation.images.endoscope", else the first image input

    roi_radius: float = 0.9
    blur_frac: float = 0.06
    vignette: float = 0.25
    dark_quantile: float = 0.05
    lumen_extent: float = 0.3
    lumen_min_contrast: float = 0.5
    mucosa_ring: float = 0.6
    target_chroma_dist: float = 0.07
    target_min_lum: float = 0.08
    target_max_lum: float = 0.92
    target_min_saturation: float = 0.15
    target_min_frac: float = 0.004
    target_hold_radius: float = 0.30
    close_radius: float = 0.55
    centred: float = 0.30
    lost_retract: float = 0.5

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )
    # Nothing is ever trained or pushed.
    push_to_hub: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if not 0.0 < self.roi_radius <= 1.5:
            raise ValueError(f"roi_radius must be in (0, 1.5], got {self.roi_radius}")
        if not 0.0 < self.dark_quantile < 0.5:
            raise ValueError(f"dark_quantile must be in (0, 0.5), got {self.dark_quantile}")
        if not 0.0 <= self.blur_frac < 0.5:
            raise ValueError(f"blur_frac must be in [0, 0.5), got {self.blur_frac}")
        if not 0.0 <= self.mucosa_ring < 1.0:
            raise ValueError(f"mucosa_ring must be in [0, 1), got {self.mucosa_ring}")
        if self.lost_retract < 0.0 or self.lost_retract > 1.0:
            raise ValueError(f"lost_retract must be in [0, 1], got {self.lost_retract}")
        for name, ft in (self.normalization_mapping or {}).items():
            if NormalizationMode(ft) is not NormalizationMode.IDENTITY:
                raise ValueError(f"lumen_servo has no statistics to normalise with; {name} must be IDENTITY")

    # --- PreTrainedConfig interface -----------------------------------------------------------
    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return [0]

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        # Required by the interface; the policy has no parameters, so there is nothing to train.
        return AdamWConfig(lr=0.0)

    def get_scheduler_preset(self) -> None:
        return None

    @property
    def resolved_image_key(self) -> str:
        images = self.image_features
        if self.image_key is not None:
            if images and self.image_key not in images:
                raise ValueError(f"image_key {self.image_key!r} is not an image input: {sorted(images)}")
            return self.image_key
        if not images or DEFAULT_IMAGE_KEY in images:
            return DEFAULT_IMAGE_KEY
        return next(iter(images))

    def validate_features(self) -> None:
        if not self.image_features:
            raise ValueError("lumen_servo needs one image input (e.g. observation.images.endoscope).")
        self.resolved_image_key  # noqa: B018  (raises on a bad image_key)
        act = self.action_feature
        if act is None or act.type is not FeatureType.ACTION or tuple(act.shape) != (3,):
            raise ValueError(
                f"lumen_servo outputs a 3-DoF action, got output features {self.output_features}"
            )
