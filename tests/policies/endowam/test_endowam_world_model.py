"""EndoWAM world model: the block-by-block DiT equals diffusers' forward, the single pass stops at
block k, the frozen encoders and the text embeddings."""

from __future__ import annotations

import pytest
import torch
from diffusers import AutoencoderKLWan, CosmosTransformer3DModel

from lerobot_endowam.policies.endowam.configuration_endowam import PRESET_COSMOS, PRESET_SMALL, PRESETS
from lerobot_endowam.policies.endowam.world_model import (
    BlockDCTEncoder,
    CosmosBackbone,
    HashedTextEmbedder,
    WanVAEEncoder,
    WorldModel,
)

# A tiny config of the 2.5-2B layout: text projection, padding-mask channel; plus a learnable
# positional embedding to cover that branch of the forward too.
TINY_COSMOS = {
    **PRESETS[PRESET_COSMOS]["transformer"],
    "num_attention_heads": 2,
    "attention_head_dim": 16,
    "num_layers": 3,
    "text_embed_dim": 32,
    "adaln_lora_dim": 8,
    "max_size": [8, 32, 32],
    "crossattn_proj_in_channels": 48,
    "encoder_hidden_states_channels": 32,
}
TINY_VAE = {"base_dim": 8, "z_dim": 16, "dim_mult": [1, 1, 1, 1], "num_res_blocks": 1}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _inputs(cfg: dict, text_dim: int, b: int = 2, t: int = 3, hw: int = 8):
    g = torch.Generator().manual_seed(0)
    latents = torch.randn(b, cfg["out_channels"], t, hw, hw, generator=g)
    cond_mask = torch.zeros(b, 1, t, hw, hw)
    cond_mask[:, :, 0] = 1.0
    timestep = torch.rand(b, 1, t, 1, 1, generator=g)
    text = torch.randn(b, 5, text_dim, generator=g)
    text_mask = torch.tensor([[True] * 5, [True, True, True, False, False]])
    return latents, cond_mask, timestep, text, text_mask


@pytest.mark.parametrize(
    "cfg",
    [PRESETS[PRESET_SMALL]["transformer"], {**TINY_COSMOS, "extra_pos_embed_type": "learnable"}],
    ids=["small", "tiny-cosmos2.5"],
)
@pytest.mark.parametrize("frame_modulation", [False, True], ids=["per-token", "per-frame"])
def test_block_by_block_equals_diffusers_forward(cfg, frame_modulation):
    torch.manual_seed(0)
    model = CosmosTransformer3DModel(**cfg).eval()
    for p in model.parameters():  # diffusers zero-initialises some layers; every path must matter here
        p.data.normal_(0.0, 0.05)
    keys = list(model.state_dict())
    text_dim = (
        cfg["crossattn_proj_in_channels"] if cfg.get("use_crossattn_projection") else cfg["text_embed_dim"]
    )
    latents, cond_mask, timestep, text, text_mask = _inputs(cfg, text_dim)

    def diffusers_forward():
        return model(
            hidden_states=latents,
            timestep=timestep,
            encoder_hidden_states=text,
            attention_mask=text_mask,
            condition_mask=cond_mask,
            padding_mask=torch.zeros(1, 1, 64, 64),
            return_dict=False,
        )[0]

    with torch.no_grad():
        ref = diffusers_forward()
        backbone = CosmosBackbone(model, frame_modulation=frame_modulation)
        inputs = backbone.prepare(latents, cond_mask, timestep, backbone.project_text(text), text_mask)
        ours = backbone.output(backbone.run(inputs), inputs)
        after = diffusers_forward()
    assert ours.shape == ref.shape == latents.shape
    n_frames, n_tokens = latents.shape[2], inputs.tokens.shape[1]
    if frame_modulation:  # one embedding per frame, the same numbers up to float rounding
        assert inputs.temb.shape[1] == n_frames < n_tokens
        torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)
        assert ref.std() > 0.1  # an output that would show a wrong modulation
    else:  # diffusers' own layout: bit for bit
        assert inputs.temb.shape[1] == n_tokens
        assert torch.equal(ours, ref)
    # The per-frame norms leave diffusers' own forward and the state-dict keys as they were.
    assert torch.equal(after, ref) and list(model.state_dict()) == keys


def test_frame_modulation_trains_the_same_gradients():
    """The per-frame norms are the same function of the same parameters: equal gradients."""
    cfg = PRESETS[PRESET_SMALL]["transformer"]
    latents, cond_mask, timestep, text, text_mask = _inputs(cfg, cfg["text_embed_dim"])
    grads = []
    for frame_modulation in (False, True):
        torch.manual_seed(0)
        model = CosmosTransformer3DModel(**cfg)
        for p in model.parameters():
            p.data.normal_(0.0, 0.05)
        backbone = CosmosBackbone(model, frame_modulation=frame_modulation)
        inputs = backbone.prepare(latents, cond_mask, timestep, backbone.project_text(text), text_mask)
        backbone.output(backbone.run(inputs), inputs).pow(2).mean().backward()
        grads.append({n: p.grad for n, p in model.named_parameters()})
    norm_grads = [n for n in grads[0] if ".norm" in n and "linear" in n]
    assert norm_grads and all(grads[0][n].abs().sum() > 0 for n in norm_grads)
    for n in grads[0]:
        torch.testing.assert_close(grads[1][n], grads[0][n], rtol=1e-4, atol=1e-6, msg=n)


class _Counter:
    def __init__(self, modules):
        self.calls = [0] * len(modules)
        for i, m in enumerate(modules):
            m.register_forward_hook(lambda *_, i=i: self.calls.__setitem__(i, self.calls[i] + 1))


def _small_world_model(feature_block: int = 3) -> WorldModel:
    cfg = PRESETS[PRESET_SMALL]["transformer"]
    backbone = CosmosBackbone(CosmosTransformer3DModel(**cfg))
    return WorldModel(BlockDCTEncoder(), backbone, HashedTextEmbedder(64, 24), feature_block, 0.995, 1e-4)


def test_single_pass_stops_at_feature_block():
    wm = _small_world_model(feature_block=3)
    t = wm.backbone.transformer
    blocks = _Counter(list(t.transformer_blocks))
    head = _Counter([t.norm_out, t.proj_out])
    cond = wm.encoder.encode_images(torch.rand(2, 3, 64, 64))[:, :, None]
    ctx, mask = wm.text_context(["reach the stone", "find the papilla"], torch.device("cpu"))
    feats = wm.features(cond, 2, ctx, mask)
    assert blocks.calls == [1, 1, 1, 1, 0, 0] and head.calls == [0, 0]
    assert feats.grid == (3, 4, 4) and feats.tokens.shape == (2, 3 * 4 * 4, wm.dim)
    # The velocity pass (video loss) is the whole network.
    wm.velocity(cond, torch.randn(2, 16, 2, 8, 8), torch.rand(2), ctx, mask)
    assert blocks.calls == [2, 2, 2, 2, 1, 1] and head.calls == [1, 1]


def test_single_pass_is_deterministic_given_the_noise_seed():
    wm = _small_world_model().eval()
    cond = wm.encoder.encode_images(torch.rand(1, 3, 64, 64))[:, :, None]
    ctx, mask = wm.text_context(["reach the stone"], torch.device("cpu"))
    a, b = (wm.features(cond, 1, ctx, mask, generator=torch.Generator().manual_seed(7)) for _ in range(2))
    assert torch.equal(a.tokens, b.tokens)
    c = wm.features(cond, 1, ctx, mask, generator=torch.Generator().manual_seed(8))
    assert not torch.equal(a.tokens, c.tokens)


def test_dct_encoder_is_parameter_free_and_invertible_on_its_frequencies():
    enc = BlockDCTEncoder()
    assert list(enc.parameters()) == [] and enc.state_dict() == {}
    enc.train()
    assert not enc.training  # frozen: stays in eval mode
    z = enc.encode_images(torch.rand(3, 3, 64, 64))
    assert z.shape == (3, 16, 8, 8)
    # A picture made only of the kept frequencies comes back exactly (the decoder is for pictures only).
    low = enc.decode_images(z)
    assert torch.allclose(enc.decode_images(enc.encode_images(low)), low, atol=1e-4)
    future = enc.encode_future(torch.rand(3, 3, 64, 64), torch.rand(3, 2, 3, 64, 64))
    assert future.shape == (3, 16, 2, 8, 8)
    assert enc.future_frame_offsets(2, 4) == [4, 8]


def test_wan_vae_encoder_is_frozen_and_causal():
    torch.manual_seed(0)
    enc = WanVAEEncoder(AutoencoderKLWan(**TINY_VAE))
    assert not any(p.requires_grad for p in enc.parameters())
    assert (enc.z_dim, enc.spatial_factor, enc.temporal_factor) == (16, 8, 4)
    current, future = torch.rand(1, 3, 32, 32), torch.rand(1, 4, 3, 32, 32)
    z_now = enc.encode_images(current)
    assert z_now.shape == (1, 16, 4, 4)
    # The first latent of [current, 4 future frames] is the current frame's own latent: the
    # conditioning latent is the same in training (future known) and at inference.
    video = torch.cat([current[:, None], future], 1).transpose(1, 2)
    assert torch.allclose(enc._encode_video(video)[:, :, 0], z_now, atol=1e-5)
    assert enc.encode_future(current, future).shape == (1, 16, 1, 4, 4)
    assert enc.future_frame_offsets(2, 4) == [1, 2, 3, 4, 5, 6, 7, 8]


def test_hashed_text_embeddings_are_fixed_and_cached():
    emb = HashedTextEmbedder(dim=32, max_tokens=8)
    (a, ma), (b, mb) = emb(["Reach the stone."], "cpu"), HashedTextEmbedder(32, 8)(["reach the STONE"], "cpu")
    assert torch.equal(a, b) and torch.equal(ma, mb)  # case and punctuation do not matter
    assert ma.tolist() == [[True] * 3 + [False] * 5]
    c, _ = emb(["reach the papilla"], "cpu")
    assert not torch.equal(a, c)
    emb(["Reach the stone.", "reach the papilla"], "cpu")
    assert len(emb._cache) == 2  # computed once per instruction
