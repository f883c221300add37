"""Config of EndoWAM (`--policy.type=endowam`): presets, grounding variant, tau_v, block k, losses.

Every field is a `--policy.<field>` flag of `lerobot-train` / `lerobot-eval` (`EndoWAMConfig`'s
docstring lists them).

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
    torch.optim.AdamW). Without it torch runs AdamW's per-parameter loop on a CPU: a few small
    tensor ops for each of the model's tensors, where the fused kernel makes one pass."""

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
    """Configuration class for EndoWAM, the grounded World-Action Model.

    One denoising pass of a video DiT (the world model) turns the current frame and the instruction
    into features H (the output of block `feature_block`); a discrete action expert reads H and
    predicts a chunk of per-axis bins (insertion, roll, bending); in training a Grounding DiT
    reconstructs the future target crops from H. Defaults are the paper's EndoWAM at the small
    preset, which trains from scratch on a CPU; `preset="cosmos-predict2.5-2b"` is the paper's
    LoRA on Cosmos-Predict2.5-2B. Fields left None take the preset's value in `__post_init__`, so
    a saved `config.json` states every number.

    The fields marked "(extension)" are this project's additions to the paper, grouped last under
    their own comment header. Those that change what is trained are off at their defaults, where
    the model is the paper's; those of precision and speed change no weight. Each shipped
    checkpoint's `configs/<model>.json` turns on what it uses. LeRobot's own fields (`device`,
    `push_to_hub`, `repo_id`, `pretrained_path`, ...) work as for every policy.

    Args:
        n_obs_steps: Environment steps of observations the policy reads; EndoWAM conditions on the
            current frame only, so it must be 1.
        input_features: The camera (`image_key`) and, with `use_state`, `observation.state`.
        output_features: The 3-DoF `action` (insertion, roll, bending), commands in [-1, 1].
        normalization_mapping: Per feature type; VISUAL and ACTION must stay IDENTITY (the encoders
            take images in [0, 1]; bin centres already are the env's units).
        image_key: The camera the world model reads.
        image_size: Side of the square camera frame in pixels, a multiple of 8 x the DiT's patch.
        chunk_size: Actions predicted per inference, in environment steps (the action queries).
        n_action_steps: Actions of a chunk executed before the next inference (LeRobot's action
            queue); at most chunk_size.
        preset: "small" (a small Cosmos-architecture DiT trained from scratch) or
            "cosmos-predict2.5-2b" (LoRA on the pretrained 2B DiT). A preset is data: the
            `CosmosTransformer3DModel` arguments, the latent encoder and the text embedder.
        variant: Grounding variant (paper Sec. 3.4): "fg" future grounding with the Grounding DiT
            (EndoWAM), "cg" regress the future boxes from H, "fg_gen" future target crops inside
            the video target, "eg" a crop of the current task region as an extra conditioning
            frame, "none" no grounding branch.
        transformer: Overrides of the preset's `CosmosTransformer3DModel` arguments.
        feature_block: 0-based index of the DiT block whose output is H; later blocks do not run
            at inference.
        encoder: Latent encoder of the frames: "dct" (parameter-free 8 x 8 block DCT) or "wan-vae"
            (`AutoencoderKLWan`, frozen).
        vae: `AutoencoderKLWan` arguments of a randomly initialised VAE (without world_model_path).
        text_encoder: "hashed" (parameter-free word embedding) or "cosmos" (Qwen2.5-VL from
            world_model_path's text_encoder/ and tokenizer/).
        text_max_tokens: Instruction tokens, padded or truncated to this length.
        world_model_path: A local diffusers-format folder or a Hub id with transformer/ and vae/
            (and text_encoder/, tokenizer/); None initialises at random and downloads nothing.
            Frozen weights from it are not written to model.safetensors but reloaded from here.
        world_model_revision: Revision of world_model_path; for nvidia/Cosmos-Predict2.5-2B it
            defaults to its diffusers branch.
        tau_v: Flow time of the single pass from which H is taken (tau_v in the paper).
        cond_timestep: Timestep label of the clean conditioning frame (the Cosmos 2.5 pipeline's
            conditional_frame_timestep).
        n_future_latents: Future latents the world model generates after the current frame.
        future_stride: With the DCT encoder latent j is frame t + stride * (j + 1); the Wan VAE
            packs 4 frames per latent, so it needs 4.
        rope_fps: Frame rate handed to the DiT's rotary position embedding; None: diffusers' default.
        lora_rank: 0 trains the transformer's own weights; > 0 freezes them and trains peft LoRA
            adapters of this rank on lora_targets.
        lora_alpha: LoRA scaling; None: lora_rank (1 without LoRA).
        lora_targets: Module names of every DiT block that get LoRA adapters (attention and
            feed-forward projections).
        gradient_checkpointing: Recompute each DiT block's activations in the backward pass.
        dtype: Weight dtype of the world model ("float32", "bfloat16" or "float16").
        noise_seed: Seed of the noise the single pass starts the future latents from at inference
            (reproducible actions); None draws fresh noise per call. Training always draws fresh noise.
        n_bins: Bins per action axis; each bin's centre (`steering.bin_centres`) is the command
            sent to the env. It must match the EndoMotion build's.
        action_decoding: How the bins become a command: "argmax" (the most probable bin's centre)
            or "expectation" (the probability-weighted mean of the bin centres).
        expert_dim: Width of the action expert's transformer.
        expert_layers: Transformer blocks of the action expert (self-attention over the action
            queries, cross-attention to H).
        expert_heads: Attention heads of the action expert; expert_dim must be divisible by it.
        expert_dropout: Dropout in the action expert's blocks.
        grounding_dit: Overrides of the preset's Grounding DiT (`CosmosTransformer3DModel`) arguments.
        crop_size: Side in pixels of the target crops the Grounding DiT reconstructs (and of "eg"'s
            conditioning crop), a multiple of 8.
        grounding_tokens: Tokens H is resampled to before it conditions the Grounding DiT.
        grounding_steps: Timesteps of the Grounding DiT's cosine noise schedule (epsilon prediction).
        eg_source: Where "eg"'s input crop comes from in training: "detector" (as at inference) or
            "annotation" (the annotated box; the detector still at inference).
        lambda_video: Weight of the video co-training loss L_video (lambda_v in the paper).
        lambda_ground: Weight of the grounding loss L_ground (lambda_r in the paper): the Grounding
            DiT's loss for "fg", the box regression for "cg"; "fg_gen" puts its crops in L_video.
        video_tau_sampling: Flow time of L_video per sample: "logit_normal" or "uniform".
        action_class_weights: Per axis, n_bins class weights of the action cross-entropy (w_a in
            the paper); None with balance_action_classes computes them from the dataset.
        balance_action_classes: With action_class_weights None, use the training dataset's inverse
            bin frequencies (clipped to [0.25, 4]), written back here so a checkpoint keeps them.
        optimizer_lr: AdamW learning rate, the peak of the schedule.
        optimizer_weight_decay: AdamW weight decay.
        optimizer_grad_clip_norm: Gradient norm clip.
        scheduler_warmup_steps: Linear warm-up steps; LeRobot shrinks warm-up and decay to --steps
            for a shorter run.
        scheduler_decay_steps: Step at which the cosine decay reaches scheduler_decay_lr.
        scheduler_decay_lr: Learning rate at the end of the decay.
        use_state: (extension) The action expert also reads the normalised `observation.state`
            (insertion, roll, bending readings) as one more token.
        state_in_world_model: (extension) With use_state, the state also enters the world model as
            one more token of its cross-attention context, so H can use it.
        lambda_box: (extension) Weight of a training-only loss that regresses the current task
            region's box from H with a small head; 0 builds no head.
        fine_tokens: (extension) The action expert and the box head also cross-attend to the current
            frame's clean latent at the latent grid (before the DiT's patchify), through a 3x3 conv.
        lambda_region_map: (extension) Weight of a loss on a dense map of the current task region:
            each current-frame token of H predicts which latent cells the box covers
            (`grounding.RegionMapHead`, binary cross-entropy + Dice); 0 builds no head.
        map_conditioning: (extension) With lambda_region_map > 0 the action expert also reads the
            region map's peak blob (`grounding.map_summary`, detached); the map head then runs at
            inference too.
        map_teacher_forcing: (extension) With map_conditioning, the share of training samples with
            an annotated region on which the expert reads that region instead of the predicted map.
        video_batch_fraction: (extension) L_video is estimated on this fraction of each batch (a
            random subset, at least one sample); 1.0 is the whole batch.
        use_amp: (LeRobot's field, applied by the policy itself) Training and inference run under
            bfloat16 autocast with float32 weights; on a CPU attention then uses torch's math kernel.
        compile_model: (extension) torch.compile every Cosmos transformer block in place, with static
            shapes; weights and state-dict keys stay as they are.
        compile_mode: torch.compile's mode for compile_model.
        frame_modulation: (extension) The DiT blocks' AdaLN computes shift, scale and gate once per
            latent frame instead of on diffusers' per-token copies: the same function, other float
            rounding. The shipped checkpoints pin False, the path they were evaluated with.
        optimizer_fused: (extension) torch's fused AdamW kernel: the same update in one pass over
            all parameters.
    """

    # Input / output structure.
    n_obs_steps: int = 1
    image_key: str = IMAGE
    image_size: int = 128
    chunk_size: int = 8
    n_action_steps: int = 4
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            # Images stay in [0, 1]: each encoder maps them itself. Actions are bin centres in
            # [-1, 1], already the env's units.
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    # Preset and grounding variant.
    preset: str = PRESET_SMALL
    variant: str = "fg"

    # World model (None: the preset's value).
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

    # Action expert.
    n_bins: int = 5  # = LabelRule.n_bins, what EndoMotion is built with (a test keeps them equal)
    action_decoding: str = "argmax"
    expert_dim: int = 256
    expert_layers: int = 2
    expert_heads: int = 8
    expert_dropout: float = 0.0

    # Grounding DiT (None: the preset's value).
    grounding_dit: dict[str, Any] = field(default_factory=dict)
    crop_size: int | None = None
    grounding_tokens: int = 16
    grounding_steps: int = 1000
    eg_source: str = (
        "detector"  # "detector" (train and inference) | "annotation" (train; detector at inference)
    )

    # Losses: L = L_action + lambda_video L_video + lambda_ground L_ground.
    lambda_video: float = 0.5
    lambda_ground: float = 0.5
    video_tau_sampling: str = "logit_normal"  # "logit_normal" | "uniform"
    action_class_weights: list[list[float]] | None = None
    balance_action_classes: bool = True

    # Training presets.
    optimizer_lr: float = 3e-4
    optimizer_weight_decay: float = 1e-4
    optimizer_grad_clip_norm: float = 10.0
    scheduler_warmup_steps: int = 1000
    scheduler_decay_steps: int = 30000
    scheduler_decay_lr: float = 3e-5

    # --- Extensions of the paper (this project's additions; the defaults leave them off) ---
    # State input.
    use_state: bool = False
    state_in_world_model: bool = False
    # Current-region box head (training only).
    lambda_box: float = 0.0
    fine_tokens: bool = False
    # Region-map head and the action expert reading it.
    lambda_region_map: float = 0.0
    map_conditioning: bool = False
    # Teacher forcing of the map the action expert reads.
    map_teacher_forcing: float = 0.0
    # Cost of the video loss.
    video_batch_fraction: float = 1.0
    # Precision and speed: no weight and no state-dict key depends on these.
    compile_model: bool = False
    compile_mode: str = "default"
    frame_modulation: bool = True
    optimizer_fused: bool = True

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
            need(
                mode is NormalizationMode.IDENTITY,
                f"normalization_mapping[{kind!r}] must be IDENTITY, got {mode}",
            )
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
        need(self.chunk_size >= 1, f"chunk_size must be >= 1, got {self.chunk_size}")
        need(
            1 <= self.n_action_steps <= self.chunk_size,
            f"n_action_steps must be in [1, chunk_size={self.chunk_size}], got {self.n_action_steps}",
        )
        need(0.0 < self.tau_v <= 1.0, f"tau_v must be in (0, 1], got {self.tau_v}")
        need(
            0.0 <= self.cond_timestep < self.tau_v,
            f"cond_timestep must be in [0, tau_v), got {self.cond_timestep}",
        )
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
        need(
            self.video_tau_sampling in ("logit_normal", "uniform"),
            f"video_tau_sampling: {self.video_tau_sampling!r}",
        )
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
        return int(
            kw["crossattn_proj_in_channels"] if kw.get("use_crossattn_projection") else kw["text_embed_dim"]
        )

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
        return (
            self.variant in VARIANTS_NEEDING_TARGETS
            or (self.variant == "eg" and self.eg_source == "annotation")
            or self.lambda_box > 0
            or self.lambda_region_map > 0
        )

    def architecture(self) -> dict[str, str]:
        """What the weights' meaning depends on; stored in model.safetensors and checked on load."""
        inputs = {k: list(v.shape) for k, v in sorted((self.input_features or {}).items())}
        fields = (
            "preset",
            "variant",
            "encoder",
            "text_encoder",
            "image_key",
            "image_size",
            "chunk_size",
            "n_bins",
            "use_state",
            "feature_block",
            "n_future_latents",
            "lora_rank",
            "expert_dim",
            "expert_layers",
            "crop_size",
            "grounding_tokens",
        )
        arch = {name: json.dumps(getattr(self, name)) for name in fields}
        arch["transformer"] = json.dumps(self.transformer_kwargs, sort_keys=True)
        arch["input_features"] = json.dumps(inputs, sort_keys=True)
        arch["box_head"] = json.dumps(self.lambda_box > 0)
        # The extensions enter only when on: a model without them has the paper's architecture keys.
        if self.fine_tokens:
            arch["fine_tokens"] = json.dumps(True)
        if self.state_in_world_model:
            arch["state_in_world_model"] = json.dumps(True)
        if self.lambda_region_map > 0:
            arch["region_map_head"] = json.dumps(True)
        if self.map_conditioning:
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
            lr=self.optimizer_lr,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
            fused=self.optimizer_fused,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        # LeRobot scales warmup and decay down to --steps when a run is shorter than the decay.
        return CosineDecayWithWarmupSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
        )

    def set_dataset_feature_metadata(self, dataset_features: dict[str, dict]) -> None:
        """Called by `make_policy` with the dataset's features: drop the supervision labels from
        the model inputs and check the dataset has what this variant trains on."""
        self.input_features = {
            k: v for k, v in (self.input_features or {}).items() if k not in SUPERVISION_KEYS
        }
        missing = [k for k in (ACTION,) if k not in dataset_features]
        if self.uses_target_annotations:
            missing += [k for k in (TARGET_OBB, TARGET_VALID) if k not in dataset_features]
        if missing:
            needs = [f"variant {self.variant!r} (--policy.variant=none needs none)"] * (
                self.variant in VARIANTS_NEEDING_TARGETS
            )
            needs += [
                f"{name} > 0 (--policy.{name}=0)"
                for name in ("lambda_box", "lambda_region_map")
                if getattr(self, name) > 0
            ]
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
