"""The `cosmos-predict2.5-2b` code path with a tiny random config of the same classes: weights from a
local folder in the diffusers layout of nvidia/Cosmos-Predict2.5-2B (transformer/, vae/,
text_encoder/, tokenizer/), frozen Wan VAE, Qwen2.5-VL prompt embeddings cached per instruction,
LoRA on attention + FF projections, the feature block with the later blocks skipped at inference,
and checkpoints without the frozen weights."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from diffusers import AutoencoderKLWan, CosmosTransformer3DModel
from endowam_fixtures import small_config  # noqa: E402
from safetensors import safe_open

from lerobot_endowam.endomotion import schema  # noqa: E402
from lerobot_endowam.policies.endowam.configuration_endowam import (  # noqa: E402
    LORA_TARGETS,
    PRESET_COSMOS,
    PRESETS,
    EndoWAMConfig,
)
from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy  # noqa: E402
from lerobot_endowam.policies.endowam.world_model import WanVAEEncoder  # noqa: E402

SIZE = 64
TINY = {
    "num_attention_heads": 2,
    "attention_head_dim": 16,
    "num_layers": 4,
    "text_embed_dim": 32,
    "adaln_lora_dim": 8,
    "max_size": [8, 32, 32],
    "crossattn_proj_in_channels": 64,  # 2 Qwen layers x 32, as 100352 = 28 x 3584 in the 2B model
    "encoder_hidden_states_channels": 32,
}
TINY_VAE = {"base_dim": 8, "z_dim": 16, "dim_mult": [1, 1, 1, 1], "num_res_blocks": 1}
TINY_GROUNDING = {
    "num_attention_heads": 2,
    "attention_head_dim": 16,
    "num_layers": 1,
    "text_embed_dim": 32,
    "adaln_lora_dim": 8,
}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def save_tiny_qwen(root: Path) -> None:
    """A 2-layer Qwen2.5-VL and a word-level tokenizer with a chat template (no download)."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    words = "<pad> <unk> <|im_start|> <|im_end|> system user you are a helpful assistant who will provide prompts to an"
    words += " image generator. reach the kidney stone papilla"
    tok = Tokenizer(models.WordLevel({w: i for i, w in enumerate(words.split())}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    template = (
        "{% for m in messages %}<|im_start|> {{ m['role'] }} "
        "{% for c in m['content'] %}{{ c['text'] }}{% endfor %} <|im_end|> {% endfor %}"
    )
    PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>", chat_template=template
    ).save_pretrained(root / "tokenizer")
    text = {
        "vocab_size": 64,
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 2,
        "num_key_value_heads": 1,
        "rope_scaling": {"type": "mrope", "mrope_section": [2, 3, 3]},
    }
    vision = {"depth": 1, "hidden_size": 16, "intermediate_size": 32, "num_heads": 2, "out_hidden_size": 32}
    Qwen2_5_VLForConditionalGeneration(
        Qwen2_5_VLConfig(text_config=text, vision_config=vision)
    ).save_pretrained(root / "text_encoder")


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory) -> Path:
    """A local stand-in for nvidia/Cosmos-Predict2.5-2B: diffusers' layout, tiny random weights."""
    root = tmp_path_factory.mktemp("tiny_cosmos")
    torch.manual_seed(0)
    CosmosTransformer3DModel(**{**PRESETS[PRESET_COSMOS]["transformer"], **TINY}).save_pretrained(
        root / "transformer"
    )
    AutoencoderKLWan(**TINY_VAE).save_pretrained(root / "vae")
    save_tiny_qwen(root)
    return root


def tiny_cosmos_config(path: Path | None, **kw) -> EndoWAMConfig:
    params = dict(
        preset=PRESET_COSMOS,
        transformer=TINY,
        vae=TINY_VAE,
        grounding_dit=TINY_GROUNDING,
        feature_block=2,
        text_max_tokens=24,
        lora_rank=4,
        crop_size=32,
        chunk_size=4,
        n_action_steps=2,
        world_model_path=None if path is None else str(path),
    )
    return small_config(SIZE, **{**params, **kw})


def synthetic_batch(cfg: EndoWAMConfig, b: int = 2) -> dict:
    g = torch.Generator().manual_seed(0)
    t = len(cfg.observation_delta_indices)
    return {
        schema.IMAGE: torch.rand(b, t, 3, SIZE, SIZE, generator=g),
        schema.STATE: torch.randn(b, t, 3, generator=g),
        schema.ACTION: torch.rand(b, cfg.chunk_size, 3, generator=g) * 2 - 1,
        f"{schema.ACTION}_is_pad": torch.zeros(b, cfg.chunk_size, dtype=torch.bool),
        schema.TARGET_OBB: torch.tensor([0.5, 0.4, 0.3, 0.2, 0.3]).expand(b, t, 5).clone(),
        schema.TARGET_VALID: torch.ones(b, t),
        f"{schema.IMAGE}_is_pad": torch.zeros(b, t, dtype=torch.bool),
        "task": ["reach the kidney stone"] * b,
    }


def test_2b_preset_is_the_cosmos_predict_2_5_2b_transformer():
    cfg = EndoWAMConfig(device="cpu", preset=PRESET_COSMOS)
    assert (cfg.feature_block, cfg.encoder, cfg.text_encoder, cfg.lora_rank) == (17, "wan-vae", "cosmos", 16)
    assert cfg.text_dim == 100352 and cfg.observation_delta_indices == list(
        range(5)
    )  # now + a Wan latent's 4 frames
    with torch.device("meta"):
        model = CosmosTransformer3DModel(**cfg.transformer_kwargs)
    n = sum(p.numel() for p in model.parameters())
    assert 1.9e9 < n < 2.2e9, n
    assert (
        len(model.transformer_blocks) == 28
        and model.config.num_attention_heads * model.config.attention_head_dim == 2048
    )


def test_lora_frozen_vae_and_late_blocks_skipped(pretrained):
    policy = EndoWAMPolicy(tiny_cosmos_config(pretrained))
    wm = policy.model.world_model
    assert isinstance(wm.encoder, WanVAEEncoder) and not any(p.requires_grad for p in wm.encoder.parameters())
    trainable_wm = [n for n, p in wm.named_parameters() if p.requires_grad]
    assert trainable_wm and all(".lora_" in n for n in trainable_wm)
    wrapped = {n.rsplit(".lora_A", 1)[0] for n in trainable_wm if ".lora_A" in n}
    per_block = {n.split("transformer_blocks.0.", 1)[1] for n in wrapped if "transformer_blocks.0." in n}
    assert per_block == {f"{a}.{t}" for a in ("attn1", "attn2") for t in LORA_TARGETS[:4]} | {
        "ff.net.0.proj",
        "ff.net.2",
    }
    assert len(wrapped) == 10 * TINY["num_layers"]

    batch = synthetic_batch(policy.config)
    policy.train()
    loss, info = policy(batch)
    loss.backward()
    assert torch.isfinite(loss) and info["ground_loss"] > 0
    assert all(p.grad is None for n, p in policy.named_parameters() if not p.requires_grad)

    calls = [0] * TINY["num_layers"]
    for i, block in enumerate(wm.backbone.transformer.transformer_blocks):
        block.register_forward_hook(lambda *_, i=i: calls.__setitem__(i, calls[i] + 1))
    policy.eval()
    obs = {
        schema.IMAGE: batch[schema.IMAGE][:, 0],
        schema.STATE: batch[schema.STATE][:, 0],
        "task": batch["task"],
    }
    assert policy.predict_action_chunk(obs).shape == (2, 4, 3)
    assert calls == [1, 1, 1, 0]  # H = block 2; block 3 is never run at inference


def test_checkpoint_keeps_frozen_weights_out_and_reloads_exactly(pretrained, tmp_path):
    torch.manual_seed(1)
    policy = EndoWAMPolicy(tiny_cosmos_config(pretrained))
    with torch.no_grad():
        for p in policy.parameters():
            if p.requires_grad:
                p.add_(0.05 * torch.randn_like(p))  # LoRA B starts at zero: make the adapters matter
    batch = synthetic_batch(policy.config)
    obs = {schema.IMAGE: batch[schema.IMAGE][:, 0], "task": batch["task"]}
    policy.eval()
    before = policy.features(obs)[0].tokens
    policy.save_pretrained(tmp_path)
    with safe_open(str(tmp_path / "model.safetensors"), "pt") as f:
        keys = list(f.keys())
    wm_keys = [k for k in keys if k.startswith("model.world_model.")]
    assert wm_keys and all(".lora_" in k for k in wm_keys)  # no VAE, no frozen transformer weight
    assert not any(k.startswith("model.world_model.encoder.") for k in keys)
    loaded = EndoWAMPolicy.from_pretrained(tmp_path)
    assert torch.equal(loaded.features(obs)[0].tokens, before)
    assert torch.equal(loaded.predict_action_chunk(obs), policy.predict_action_chunk(obs))


def test_random_init_world_model_is_saved_whole(tmp_path):
    """Without world_model_path nothing is downloaded and nothing could be reloaded, so the frozen
    (random) weights go into the checkpoint too."""
    policy = EndoWAMPolicy(tiny_cosmos_config(None, text_encoder="hashed"))
    policy.save_pretrained(tmp_path)
    with safe_open(str(tmp_path / "model.safetensors"), "pt") as f:
        keys = set(f.keys())
    assert any(k.startswith("model.world_model.encoder.vae.") for k in keys)
    assert any("base_layer" in k for k in keys)


def test_preset_numbers_must_match_the_weights(pretrained):
    with pytest.raises(ValueError, match="does not match the EndoWAM preset.*num_layers"):
        EndoWAMPolicy(tiny_cosmos_config(pretrained, transformer={**TINY, "num_layers": 5}, feature_block=2))
    with pytest.raises(ValueError, match="needs --policy.world_model_path"):
        EndoWAMPolicy(tiny_cosmos_config(None, text_encoder="cosmos"))


def test_prompt_embeddings_are_computed_once_per_instruction(pretrained):
    policy = EndoWAMPolicy(tiny_cosmos_config(pretrained))
    text = policy.model.world_model.text
    obs = {
        schema.IMAGE: torch.rand(2, 3, SIZE, SIZE),
        "task": ["reach the kidney stone", "reach the papilla"],
    }
    policy.eval()
    policy.predict_action_chunk(obs)
    encoder = text._encoder.text_encoder  # loaded lazily, from <path>/text_encoder
    calls = []
    encoder.register_forward_hook(lambda *_: calls.append(1))
    for _ in range(3):
        policy.predict_action_chunk(obs)
    # Only the projected context (frozen 64 -> 32 projection) is kept per instruction, not the
    # raw embedding (512 x 100352 per instruction in the 2B model).
    wm = policy.model.world_model
    assert calls == [] and set(wm._context_cache) == set(obs["task"]) and not text._cache
    emb, mask = text(["reach the kidney stone"], "cpu")
    assert (
        emb.shape == (1, 24, TINY["crossattn_proj_in_channels"]) and mask is None
    )  # padded, unmasked, as Cosmos
    text.release()
    policy.predict_action_chunk(obs)  # cached instructions need no encoder
    assert text._encoder is None


def test_bfloat16_and_gradient_checkpointing(pretrained):
    """The settings of the GPU config (configs/endowam_cosmos2b.json) on the same code path."""
    policy = EndoWAMPolicy(tiny_cosmos_config(pretrained, dtype="bfloat16", gradient_checkpointing=True))
    assert {p.dtype for p in policy.model.world_model.backbone.transformer.parameters()} == {torch.bfloat16}
    assert {p.dtype for p in policy.model.action_expert.parameters()} == {torch.float32}
    policy.train()
    loss, _ = policy(synthetic_batch(policy.config))
    loss.backward()
    lora = [p for n, p in policy.named_parameters() if ".lora_B" in n]
    assert lora and all(p.grad is not None for p in lora)
    policy.eval()
    assert policy.predict_action_chunk(
        {schema.IMAGE: torch.rand(1, 3, SIZE, SIZE), "task": ["reach the stone"]}
    ).shape == (1, 4, 3)
