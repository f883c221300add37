"""Config of EndoWAM (`--policy.type=endowam`): presets, grounding variant, tau_v, block k, losses.

Every field is a `--policy.<field>` flag of `lerobot-train` / `lerobot-eval`. A preset is data: the
`CosmosTransformer3DModel` arguments and the choice of latent encoder and text embedder. Fields left
None take the preset's value in `__post_init__`, so a saved `config.json` states every number.

What the policy reads from an EndoMotion batch (`lerobot_endowam.endomotion.schema`): the camera
image, the task string, optionally `observation.state`, and for training the continuous `action`
chunk (t..t+K-1, `action_delta_indices`) plus the target OBB and flag. The per-axis action labels
are derived from that chunk (`to_bins` at this config's n_bins, validity from
`endomotion.labels.is_lost`), exactly what EndoMotion stores as `observation.action_bins`. LeRobot
loads every `observation.*` key, the camera included, at the same `observation_delta_indices`;
they are only the frames the model uses (the current one and the future frames of the video
latents and grounding crops), so a sample decodes 2 frames, not the K of the chunk.
`observation.<x>_is_pad` / `action_is_pad` mask what lies past an episode's end. The
supervision keys are removed from `input_features` as soon as the dataset is known
(`set_dataset_feature_metadata`), so they are neither model inputs nor normalised.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, OptimizerConfig
from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
from lerobot.utils.constants import OBS_STATE

from lerobot_endowam.endomotion.schema import ACTION, IMAGE, SUPERVISION_KEYS, TARGET_OBB, TARGET_VALID

PRESET_SMALL = "small"
PRESET_COSMOS = "cosmos-predict2.5-2b"
VARIANTS = ("fg", "cg", "fg_gen", "eg", "none")
ACTION_DECODINGS = ("argmax", "expectation")
# Variants whose training loss needs the annotated target boxes.
VARIANTS_NEEDING_TARGETS = ("fg", "cg", "fg_gen")
ENCODERS = ("dct", "wan-vae")
TEXT_ENCODERS = ("hashed", "cosmos")
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
COSMOS_HUB_ID = "nvidia/Cosmos-Predict2.5-2B"
COSMOS_HUB_REVISION = "diffusers/base/post-trained"
# Attention (self + cross) and feed-forward projections of every CosmosTransformerBlock.
LORA_TARGETS = ["to_q", "to_k", "to_v", "to_out.0", "ff.net.0.proj", "ff.net.2"]


@OptimizerConfig.register_subclass("endowam_adamw")
@dataclass
class EndoWAMAdamWConfig(AdamWConfig):
    """LeRobot's AdamW with torch's `fused` switch (AdamWConfig passes every field to
    torch.optim.AdamW). On a CPU torch otherwise runs AdamW's per-parameter loop in Python, about 25
    small tensor ops for each of the small preset's 259 tensors: 29 ms a step against 8 fused."""

    fused: bool | None = None  # None: torch's own choice (not fused)


# Preset data. `transformer` / `grounding_dit` are CosmosTransformer3DModel(**kwargs).
PRESETS: dict[str, dict[str, Any]] = {
    PRESET_SMALL: {
        "transformer": {
            "in_channels": 16 + 1,  # DCT latent channels + the condition-mask channel
            "out_channels": 16,
            "num_attention_heads": 4,
            "attention_head_dim": 32,
            "num_layers": 6,
            "mlp_ratio": 4.0,
            "text_embed_dim": 64,
            "adaln_lora_dim": 64,
            "max_size": [32, 128, 128],
            "patch_size": [1, 2, 2],
            "rope_scale": [1.0, 1.0, 1.0],
            "concat_padding_mask": False,
            "extra_pos_embed_type": None,
        },
        "feature_block": 3,  # H = output of block 3; blocks 4-5 are skipped at inference
        "encoder": "dct",
        "text_encoder": "hashed",
        "text_max_tokens": 24,
        "lora_rank": 0,  # trains from scratch: every weight is trainable
        "crop_size": 32,
        "grounding_dit": {
            "in_channels": 16,
            "out_channels": 16,
            "num_attention_heads": 2,
            "attention_head_dim": 32,
            "num_layers": 2,
            "mlp_ratio": 4.0,
            "text_embed_dim": 64,
            "adaln_lora_dim": 32,
            "max_size": [16, 32, 32],
            "patch_size": [1, 1, 1],
            "rope_scale": [1.0, 1.0, 1.0],
            "concat_padding_mask": False,
            "extra_pos_embed_type": None,
        },
    },
    PRESET_COSMOS: {
        # diffusers' scripts/convert_cosmos_to_diffusers.py, "Cosmos-2.5-Predict-Base-2B".
        "transformer": {
            "in_channels": 16 + 1,
            "out_channels": 16,
            "num_attention_heads": 16,
            "attention_head_dim": 128,
            "num_layers": 28,
            "mlp_ratio": 4.0,
            "text_embed_dim": 1024,
            "adaln_lora_dim": 256,
            "max_size": [128, 240, 240],
            "patch_size": [1, 2, 2],
            "rope_scale": [1.0, 3.0, 3.0],
            "concat_padding_mask": True,
            "extra_pos_embed_type": None,
            "use_crossattn_projection": True,
            "crossattn_proj_in_channels": 100352,  # 28 Qwen2.5-VL-7B layers x 3584
            "encoder_hidden_states_channels": 1024,
        },
        "feature_block": 17,  # the paper's block 17 of 28 (0-based index; blocks 18-27 skipped)
        "encoder": "wan-vae",
        "text_encoder": "cosmos",
        "text_max_tokens": 512,
        "lora_rank": 16,
        "crop_size": 64,
        "grounding_dit": {
            "in_channels": 16,
            "out_channels": 16,
            "num_attention_heads": 8,
            "attention_head_dim": 64,
            "num_layers": 4,
            "mlp_ratio": 4.0,
            "text_embed_dim": 512,
            "adaln_lora_dim": 128,
            "max_size": [16, 64, 64],
            "patch_size": [1, 1, 1],
            "rope_scale": [1.0, 1.0, 1.0],
            "concat_padding_mask": False,
            "extra_pos_embed_type": None,
        },
    },
}


@PreTrainedConfig.register_subclass("endowam")
@dataclass
class EndoWAMConfig(PreTrainedConfig):
    """EndoWAM: single-pass video-DiT features -> discrete action expert, + Grounding DiT in training.

    Preset and variant:
      preset: "small" (CPU, from scratch) | "cosmos-predict2.5-2b" (LoRA on the 2B Cosmos DiT).
      variant: "fg" future grounding with the Grounding DiT (the paper's EndoWAM) | "cg" regress
        future OBBs from H | "fg_gen" future target crops inside the world model's generative
        target | "eg" explicit input grounding (a crop of the current task region as an extra
        conditioning frame) | "none" (no grounding branch).

    Control:
      chunk_size actions are predicted per inference, n_action_steps of them are executed
      before the next one (LeRobot's action queue). Each axis (insertion, roll, bending) is a
      categorical over n_bins bins whose centres (lerobot_env_endoscope.steering.bin_centres) are
      the continuous commands sent to the env.
      action_decoding: how the bins become the command: "argmax" (each axis executes its most
        probable bin's centre, what the labels encode) | "expectation" (the probability-weighted
        mean of the bin centres: a graded command where the policy hesitates between bins).
      logit_adjustment: tau >= 0 (inference only; 0 = off). The action loss weights bin c of an axis
        by w[c] (action_class_weights), so the trained logits estimate log(w[c] p[c]): rare bins
        are favoured by their weight. tau = 1 subtracts tau * log(w[c]) from each axis' logits
        before decoding, the estimate of log p[c] up to a constant (logit adjustment, Menon et al.
        2021); 0 < tau < 1 undoes part of it. No effect without class weights (all w = 1). Each
        noise draw (noise_samples) and each chunk (temporal_ensemble_coeff) is adjusted before
        they are averaged.
      temporal_ensemble_coeff: None (default) executes each chunk's first step. A number (ACT's
        convention, 0.01 in the ACT paper; needs n_action_steps 1) averages the bin probabilities
        that the last chunk_size chunks predicted for the current step, weights exp(-coeff * i)
        from the oldest, and decodes the average (`temporal_ensemble.BinEnsembler`). Inference only.
      action_class_weights: per axis, n_bins class weights of the cross-entropy (w_a in the paper).
        None with balance_action_classes: inverse bin frequencies of the training dataset
        (clipped to [0.25, 4]), computed once and written back here so checkpoints keep them.
      phase_loss_weights: None | 3 weights (entrance, traversal, localization) that scale each
        sample's action loss, box loss (lambda_box) and region-map loss by the procedure phase of its current frame
        (`observation.phase`, recorded by EndoMotion; training only, the policy never reads it).
        Both are weighted means, so their scale stays. The final approach to the target is about
        15 % of the frames yet decides success; a weight > 1 there makes it count more.

    World model (None = the preset's value):
      transformer: overrides of the preset's CosmosTransformer3DModel arguments.
      feature_block: 0-based index of the block whose output is H.
      tau_v: flow time of the single pass (DiT4DiT uses ~0.995 on Cosmos-Predict2.5).
      cond_timestep: timestep label of the clean conditioning frames (the Cosmos 2.5 pipeline's
        conditional_frame_timestep).
      n_future_latents / future_stride: future latents generated after the current frame; with
        the DCT encoder latent j is frame t + stride * (j + 1), with the Wan VAE latent j covers
        frames t + 4j + 1 .. t + 4j + 4 (stride must be 4).
      world_model_path / world_model_revision: a local diffusers-format folder or a Hub id with
        transformer/ and vae/ (and text_encoder/, tokenizer/) subfolders; None = random init.
        Nothing is downloaded unless this is set. Frozen weights that come from it are not
        written to model.safetensors (they are reloaded from here). For nvidia/Cosmos-Predict2.5-2B
        the revision defaults to its diffusers branch.
      vae: AutoencoderKLWan arguments of a randomly initialised VAE (only without world_model_path).
      text_encoder: "hashed" (parameter-free word embedding) | "cosmos" (Qwen2.5-VL from
        world_model_path's text_encoder/ and tokenizer/); text_max_tokens pads/truncates.
      lora_rank: 0 trains the transformer's own weights; > 0 freezes them and trains peft LoRA
        adapters (rank, lora_alpha) on lora_targets.
      dtype: weights dtype of the world model ("float32" | "bfloat16"); lerobot-train also
        autocasts to it.
      noise_seed: seed of the noise the single pass starts the future latents from at inference
        (None: fresh noise per call). Training always draws fresh noise.
      noise_samples: inference only. 1 (the paper): one pass, one noise draw. N > 1 runs the pass on
        N noise draws of every observation (one batch of B x N) and decodes the mean of their bin
        probabilities: H depends on the noise, and so does a closed loop driven by one draw.

    Speed (they change no weight and no state-dict key; a checkpoint loads with either setting):
      use_amp: LeRobot's field. Training and inference run under bfloat16 autocast with float32
        weights and optimizer state (dtype="bfloat16" would store the weights in bfloat16, where
        AdamW's small updates round away). The policy applies it itself, because lerobot-train
        reads `dtype` instead for a policy that has one. On a CPU attention then runs on torch's
        math SDPA kernel: the bfloat16 flash kernel's backward is slower there than float32's.
      compile_model / compile_mode: torch.compile each Cosmos transformer block (world model and
        Grounding DiT) in place, with static shapes (one graph per batch shape, seconds each on a
        CPU). Whole-model compilation is not offered: the instruction strings and the policy's
        Python-side checks would recompile it.
      frame_modulation: every DiT block's AdaLN norms compute their shift, scale and gate once
        per latent frame and broadcast them over its tokens (`world_model.backbone`), instead of
        on diffusers' per-token copies of the frame's timestep embedding: the same function, a
        quarter fewer multiply-adds in a small-preset block, but not the same float rounding (under
        bfloat16 with compiled blocks closed-loop outcomes differ; the shipped checkpoints pin False,
        the path their results were measured with). False runs diffusers' per-token path (what
        `endowam-speed --train` measures as the old one).

    Losses: L = L_action + lambda_video L_video + lambda_ground L_ground (L_ground is the Grounding
    DiT's loss for "fg", the OBB regression for "cg"; "fg_gen" puts its crops in L_video).
    Optimizer: AdamW (optimizer_lr, optimizer_weight_decay, optimizer_grad_clip_norm; optimizer_fused:
    torch's fused kernel, the same update in one pass over all parameters) with a
    linear warm-up over scheduler_warmup_steps and a cosine decay to scheduler_decay_lr at
    scheduler_decay_steps; LeRobot shrinks both to --steps for a shorter run.
    lambda_box: weight of a training-only loss that regresses the current frame's task-relevant
    box (`observation.target_obb` at t, where detected) from H with a small resampler head; 0 (the
    paper) builds no head. The labels are nearly a function of that box and the state (an MLP on
    them predicts the 5-bin labels of held-out episodes at 96 / 96 / 94 %), so this teaches H where
    to look long before the action loss alone does.
    state_in_world_model: with use_state, the normalised state also enters the world model, as one
      more token of its cross-attention context (a linear map to the text width), so H and every
      head reading it can use the insertion reading; False (the default) gives the state to the
      action expert only. The per-pixel annotator of `endowam-perception-probe` tells the target
      from its look-alike mostly by that reading (held-out target IoU 0.31 from the frame, 0.48
      with it), which H cannot do without it.
    lambda_region_map: weight of a training-only loss on a dense map of that same current region:
      each of H's current-frame tokens predicts which of its latent cells the box covers
      (`grounding.RegionMapHead`, binary cross-entropy + Dice against the box's cell coverage);
      0 (the paper) builds no head. Per-token supervision of H's localisation, where the box head's
      coordinate regression stalls at a median 0.13-0.17 of the view radius on the final approach.
    map_conditioning: with lambda_region_map > 0, the action expert also reads the region map: its
      peak blob's offset from the view's centre, size and peak probability (`grounding.map_summary`,
      detached, so the map learns from its own loss only), embedded by a small MLP and added to
      every action query; the map head then runs at inference too. False (the default) leaves the
      map a training-only loss. The labels are nearly a function of the region's box and the state
      (an MLP reads them at 96 / 96 / 94 %); this hands the expert the map's estimate of that box
      instead of leaving it to find the region in H a second time.
    map_teacher_forcing: with map_conditioning, the share of training samples (drawn per sample and
      step, among those whose current region is annotated) on which the action expert reads the
      annotated region's cell coverage instead of the predicted map (teacher forcing, as a modular
      perception + controller stack is trained: the controller learns the rule from the true region,
      the map head learns to find it). The map's own loss is unchanged; inference always reads the
      predicted map. 0 (the default): the expert reads only the prediction.
    fine_tokens: the action expert (and the box head) also cross-attend to the current frame's
    clean latent at the latent grid, before the DiT's 2x2 patchify (16 x 16 tokens of 8 x 8 pixels
    at 128 px), through a 3x3 convolution; the grounding branch reads H alone. False (the paper)
    reads H only. H's 16 x 16-pixel tokens place a 6-27 pixel target to a median 0.15 of the view
    radius, half the success tolerance.
    video_batch_fraction: L_video is estimated on this fraction of each batch (a random subset, at
    least one sample). Its pass runs every block, so on a CPU this is the cheapest way to spend
    more of a step on the action loss; 1.0 = the whole batch.
    """

    n_obs_steps: int = 1
    preset: str = PRESET_SMALL
    variant: str = "fg"
    image_key: str = IMAGE
    image_size: int = 128
    chunk_size: int = 8
    n_action_steps: int = 4
    n_bins: int = 5  # = LabelRule.n_bins, what EndoMotion is built with (a test keeps them equal)
    action_decoding: str = "argmax"
    logit_adjustment: float = 0.0
    temporal_ensemble_coeff: float | None = None
    use_state: bool = False
    state_in_world_model: bool = False
    action_class_weights: list[list[float]] | None = None
    balance_action_classes: bool = True
    phase_loss_weights: list[float] | None = None

    # --- world model
    transformer: dict[str, Any] = field(default_factory=dict)
    feature_block: int | None = None
    encoder: str | None = None
    vae: dict[str, Any] = field(default_factory=dict)
    text_encoder: str | None = None
    text_max_tokens: int | None = None
    world_model_path: str | None = None
    world_model_revision: str | None = None
    tau_v: float = 0.995
    cond_timestep: float = 1e-4
    n_future_latents: int = 1
    future_stride: int = 4
    rope_fps: int | None = None
    lora_rank: int | None = None
    lora_alpha: float | None = None
    lora_targets: list[str] = field(default_factory=lambda: list(LORA_TARGETS))
    gradient_checkpointing: bool = False
    dtype: str = "float32"
    noise_seed: int | None = 0
    noise_samples: int = 1
    compile_model: bool = False
    compile_mode: str = "default"
    frame_modulation: bool = True

    # --- losses
    lambda_video: float = 0.5
    lambda_ground: float = 0.5
    lambda_box: float = 0.0
    lambda_region_map: float = 0.0
    video_tau_sampling: str = "logit_normal"  # "logit_normal" | "uniform"
    video_batch_fraction: float = 1.0

    # --- action expert
    expert_dim: int = 256
    expert_layers: int = 2
    expert_heads: int = 8
    expert_dropout: float = 0.0
    fine_tokens: bool = False
    map_conditioning: bool = False
    map_teacher_forcing: float = 0.0

    # --- grounding
    grounding_dit: dict[str, Any] = field(default_factory=dict)
    crop_size: int | None = None
    grounding_tokens: int = 16
    grounding_steps: int = 1000
    eg_source: str = "detector"  # "detector" (train and inference) | "annotation" (train; detector at inference)

    # --- optimizer
    optimizer_lr: float = 3e-4
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 10.0
    optimizer_fused: bool = True
    scheduler_warmup_steps: int = 1000
    scheduler_decay_steps: int = 30000
    scheduler_decay_lr: float = 3e-5

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            # Images stay in [0, 1]: each encoder maps them itself. Actions are bin centres in
            # [-1, 1], already the env's units.
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.preset not in PRESETS:
            raise ValueError(f"Unknown EndoWAM preset {self.preset!r}; choose one of {sorted(PRESETS)}.")
        preset = PRESETS[self.preset]
        for name in ("feature_block", "encoder", "text_encoder", "text_max_tokens", "lora_rank", "crop_size"):
            if getattr(self, name) is None:
                setattr(self, name, preset[name])
        if self.lora_alpha is None:
            self.lora_alpha = float(self.lora_rank or 1)
        if self.world_model_revision is None and self.world_model_path == COSMOS_HUB_ID:
            self.world_model_revision = COSMOS_HUB_REVISION  # the diffusers-format branch of that repo
        self._validate_numbers()

    def _validate_numbers(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(f"EndoWAM config: {msg}")

        need(
            self.n_obs_steps == 1,
            f"EndoWAM conditions on the current frame only: n_obs_steps must be 1, got {self.n_obs_steps}",
        )
        for kind in ("VISUAL", "ACTION"):
            # Images must reach the encoders in [0, 1]; bin centres are already the env's units.
            mode = NormalizationMode(self.normalization_mapping.get(kind, NormalizationMode.IDENTITY))
            need(mode is NormalizationMode.IDENTITY, f"normalization_mapping[{kind!r}] must be IDENTITY, got {mode}")
        need(self.variant in VARIANTS, f"variant must be one of {VARIANTS}, got {self.variant!r}")
        need(self.encoder in ENCODERS, f"encoder must be one of {ENCODERS}, got {self.encoder!r}")
        need(
            self.text_encoder in TEXT_ENCODERS,
            f"text_encoder must be one of {TEXT_ENCODERS}, got {self.text_encoder!r}",
        )
        need(self.n_bins >= 2, f"n_bins must be >= 2, got {self.n_bins}")
        need(
            self.action_decoding in ACTION_DECODINGS,
            f"action_decoding must be one of {ACTION_DECODINGS}, got {self.action_decoding!r}",
        )
        need(
            isinstance(self.logit_adjustment, (int, float)) and not isinstance(self.logit_adjustment, bool)
            and math.isfinite(self.logit_adjustment) and self.logit_adjustment >= 0,
            f"logit_adjustment must be a finite number >= 0 (0 = off, 1 = the class weights' bias undone), "
            f"got {self.logit_adjustment!r}",
        )
        need(
            isinstance(self.noise_samples, int) and not isinstance(self.noise_samples, bool) and self.noise_samples >= 1,
            f"noise_samples must be a whole number >= 1 (1 = one noise draw, the paper), got {self.noise_samples!r}",
        )
        need(self.chunk_size >= 1, f"chunk_size must be >= 1, got {self.chunk_size}")
        need(
            1 <= self.n_action_steps <= self.chunk_size,
            f"n_action_steps must be in [1, chunk_size={self.chunk_size}], got {self.n_action_steps}",
        )
        if self.temporal_ensemble_coeff is not None:
            need(
                math.isfinite(self.temporal_ensemble_coeff),
                f"temporal_ensemble_coeff must be a finite number or None, got {self.temporal_ensemble_coeff}",
            )
            need(
                self.n_action_steps == 1,
                "temporal_ensemble_coeff ensembles the chunks of every step, which needs n_action_steps=1 "
                f"(got {self.n_action_steps}); set --policy.n_action_steps=1",
            )
        need(0.0 < self.tau_v <= 1.0, f"tau_v must be in (0, 1], got {self.tau_v}")
        need(0.0 <= self.cond_timestep < self.tau_v, f"cond_timestep must be in [0, tau_v), got {self.cond_timestep}")
        need(self.n_future_latents >= 1, f"n_future_latents must be >= 1, got {self.n_future_latents}")
        need(self.future_stride >= 1, f"future_stride must be >= 1, got {self.future_stride}")
        need(
            self.encoder != "wan-vae" or self.future_stride == 4,
            "the Wan VAE packs 4 frames per latent: future_stride must be 4",
        )
        n_layers = int(self.transformer_kwargs["num_layers"])
        need(
            0 <= self.feature_block < n_layers,
            f"feature_block must be in [0, {n_layers - 1}], got {self.feature_block}",
        )
        factor = 8 * int(self.transformer_kwargs["patch_size"][1])
        need(
            self.image_size % factor == 0,
            f"image_size must be a multiple of {factor} (encoder x patch), got {self.image_size}",
        )
        need(self.crop_size % 8 == 0, f"crop_size must be a multiple of 8, got {self.crop_size}")
        need(
            self.use_state or not self.state_in_world_model,
            "state_in_world_model=True reads observation.state: it needs use_state=True",
        )
        need(
            self.lambda_region_map > 0 or not self.map_conditioning,
            "map_conditioning=True reads the region map: it needs lambda_region_map > 0 (e.g. --policy.lambda_region_map=1.0)",
        )
        need(
            0.0 <= self.map_teacher_forcing <= 1.0,
            f"map_teacher_forcing is a share of the training samples, in [0, 1]; got {self.map_teacher_forcing}",
        )
        need(
            self.map_conditioning or self.map_teacher_forcing == 0,
            "map_teacher_forcing replaces the map the action expert reads: it needs map_conditioning=True "
            "(e.g. --policy.map_conditioning=true)",
        )
        need(
            min(self.lambda_video, self.lambda_ground, self.lambda_box, self.lambda_region_map) >= 0,
            "loss weights (lambda_video, lambda_ground, lambda_box, lambda_region_map) must be >= 0",
        )
        need(
            0 <= self.scheduler_warmup_steps < self.scheduler_decay_steps,
            f"need 0 <= scheduler_warmup_steps < scheduler_decay_steps, got {self.scheduler_warmup_steps}, "
            f"{self.scheduler_decay_steps}",
        )
        need(
            0 < self.scheduler_decay_lr <= self.optimizer_lr,
            f"scheduler_decay_lr must be in (0, optimizer_lr={self.optimizer_lr}], got {self.scheduler_decay_lr}",
        )
        need(
            0.0 < self.video_batch_fraction <= 1.0,
            f"video_batch_fraction must be in (0, 1], got {self.video_batch_fraction}",
        )
        need(self.video_tau_sampling in ("logit_normal", "uniform"), f"video_tau_sampling: {self.video_tau_sampling!r}")
        need(
            self.eg_source in ("detector", "annotation"),
            f"eg_source must be detector|annotation, got {self.eg_source!r}",
        )
        need(
            self.dtype in ("float32", "bfloat16", "float16"),
            f"dtype must be float32|bfloat16|float16, got {self.dtype!r}",
        )
        need(
            self.compile_mode in COMPILE_MODES,
            f"compile_mode must be one of {'|'.join(COMPILE_MODES)} (torch.compile's modes), got {self.compile_mode!r}",
        )
        need(self.lora_rank >= 0, f"lora_rank must be >= 0, got {self.lora_rank}")
        need(self.expert_dim % self.expert_heads == 0, "expert_dim must be divisible by expert_heads")
        if self.action_class_weights is not None:
            shape = [len(row) for row in self.action_class_weights]
            need(
                shape == [self.n_bins] * 3,
                f"action_class_weights must be 3 rows of {self.n_bins} weights, got row lengths {shape}",
            )
            if self.logit_adjustment:
                need(
                    all(math.isfinite(w) and w > 0 for row in self.action_class_weights for w in row),
                    "logit_adjustment subtracts log(action_class_weights): every weight must be finite and > 0, "
                    f"got {self.action_class_weights}",
                )
        need(
            not self.logit_adjustment or self.action_class_weights is not None or self.balance_action_classes,
            "logit_adjustment undoes the action loss's class weights, but this config has none "
            "(action_class_weights None and balance_action_classes False): set logit_adjustment=0",
        )
        if self.phase_loss_weights is not None:
            w = list(self.phase_loss_weights)
            need(
                len(w) == 3 and all(math.isfinite(x) and x >= 0 for x in w) and sum(w) > 0,
                "phase_loss_weights must be 3 finite weights >= 0 (entrance, traversal, localization), not all 0; "
                f"got {w}",
            )

    # --- resolved preset pieces --------------------------------------------------------------
    @property
    def transformer_kwargs(self) -> dict[str, Any]:
        return {**PRESETS[self.preset]["transformer"], **self.transformer}

    @property
    def grounding_dit_kwargs(self) -> dict[str, Any]:
        return {**PRESETS[self.preset]["grounding_dit"], **self.grounding_dit}

    @property
    def text_dim(self) -> int:
        kw = self.transformer_kwargs
        return int(kw["crossattn_proj_in_channels"] if kw.get("use_crossattn_projection") else kw["text_embed_dim"])

    @property
    def frame_offsets(self) -> list[int]:
        """Frames after t whose pixels the video latents need."""
        if self.encoder == "wan-vae":
            return list(range(1, 4 * self.n_future_latents + 1))
        return self.target_offsets

    @property
    def target_offsets(self) -> list[int]:
        """Frames after t whose target boxes/crops supervise grounding (one per future latent)."""
        return [self.future_stride * (j + 1) for j in range(self.n_future_latents)]

    @property
    def uses_target_annotations(self) -> bool:
        return (self.variant in VARIANTS_NEEDING_TARGETS or (self.variant == "eg" and self.eg_source == "annotation")
                or self.lambda_box > 0 or self.lambda_region_map > 0)

    def architecture(self) -> dict[str, str]:
        """What the weights' meaning depends on; stored in model.safetensors and checked on load."""
        inputs = {k: list(v.shape) for k, v in sorted((self.input_features or {}).items())}
        fields = ("preset", "variant", "encoder", "text_encoder", "image_key", "image_size", "chunk_size",
                  "n_bins", "use_state", "feature_block", "n_future_latents", "lora_rank", "expert_dim",
                  "expert_layers", "crop_size", "grounding_tokens")  # fmt: skip
        arch = {name: json.dumps(getattr(self, name)) for name in fields}
        arch["transformer"] = json.dumps(self.transformer_kwargs, sort_keys=True)
        arch["input_features"] = json.dumps(inputs, sort_keys=True)
        arch["box_head"] = json.dumps(self.lambda_box > 0)
        if self.fine_tokens:  # absent when off, so checkpoints from before the field still match
            arch["fine_tokens"] = json.dumps(True)
        if self.state_in_world_model:  # the same
            arch["state_in_world_model"] = json.dumps(True)
        if self.lambda_region_map > 0:  # the same
            arch["region_map_head"] = json.dumps(True)
        if self.map_conditioning:  # the same
            arch["map_conditioning"] = json.dumps(True)
        return arch

    # --- PreTrainedConfig interface ----------------------------------------------------------
    @property
    def observation_delta_indices(self) -> list[int]:
        # Only frames the model reads: the labels come from the action chunk, not from here.
        return sorted({0} | set(self.frame_offsets) | set(self.target_offsets))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> EndoWAMAdamWConfig:
        return EndoWAMAdamWConfig(
            lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay, grad_clip_norm=self.optimizer_grad_clip_norm,
            fused=self.optimizer_fused,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        # LeRobot scales warmup and decay down to --steps when a run is shorter than the decay.
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps, num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr, decay_lr=self.scheduler_decay_lr,
        )

    def set_dataset_feature_metadata(self, dataset_features: dict[str, dict]) -> None:
        """Called by `make_policy` with the dataset's features: drop the supervision labels from
        the model inputs and check the dataset has what this variant trains on."""
        self.input_features = {k: v for k, v in (self.input_features or {}).items() if k not in SUPERVISION_KEYS}
        missing = [k for k in (ACTION,) if k not in dataset_features]
        if self.uses_target_annotations:
            missing += [k for k in (TARGET_OBB, TARGET_VALID) if k not in dataset_features]
        if missing:
            needs = [f"variant {self.variant!r} (--policy.variant=none needs none)"] * (
                self.variant in VARIANTS_NEEDING_TARGETS)
            needs += [f"{name} > 0 (--policy.{name}=0)" for name in ("lambda_box", "lambda_region_map")
                      if getattr(self, name) > 0]  # fmt: skip
            if self.variant == "eg" and self.eg_source == "annotation":
                needs.append("eg_source='annotation' (--policy.eg_source=detector)")
            hint = f"; the target boxes are read by {', '.join(needs)}" if needs else ""
            raise ValueError(
                f"EndoWAM trains on {missing}, which this dataset does not have. "
                f"Use an EndoMotion dataset (lerobot_endowam.endomotion.schema){hint}."
            )
        image = dataset_features.get(self.image_key)
        if image is not None and tuple(image["shape"][:2]) != (self.image_size, self.image_size):
            raise ValueError(
                f"The dataset's {self.image_key} frames are {tuple(image['shape'][:2])} but EndoWAM is configured "
                f"for {self.image_size}x{self.image_size}; set --policy.image_size={image['shape'][0]}."
            )
        self.validate_features()

    def validate_features(self) -> None:
        images = self.image_features
        if self.image_key not in images:
            raise ValueError(
                f"EndoWAM needs the camera {self.image_key!r} among its input features; got image inputs "
                f"{sorted(images) or 'none'} (--policy.image_key selects the camera)."
            )
        shape = tuple(images[self.image_key].shape)
        if shape != (3, self.image_size, self.image_size):
            raise ValueError(
                f"EndoWAM camera {self.image_key!r} has shape {shape}; the config expects "
                f"(3, {self.image_size}, {self.image_size}) (--policy.image_size)."
            )
        if self.use_state and OBS_STATE not in (self.input_features or {}):
            raise ValueError(f"use_state=True but {OBS_STATE!r} is not an input feature.")
        leaked = [k for k in (self.input_features or {}) if k in SUPERVISION_KEYS]
        if leaked:
            raise ValueError(f"Supervision-only features must not be model inputs: {leaked}")
        act = self.action_feature
        if act is None or tuple(act.shape) != (3,):
            raise ValueError(
                f"EndoWAM outputs a 3-DoF action (insertion, roll, bending); got output features {self.output_features}"
            )
