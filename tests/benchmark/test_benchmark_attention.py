"""Attention overlays (paper Fig. 5) from saved EndoWAM checkpoints, and the action expert's
explicit cross-attention pass that they read (it must reproduce `forward` exactly)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from endowam_fixtures import save_tiny_endowam, small_config  # noqa: E402
from PIL import Image  # noqa: E402

from lerobot_endowam.benchmark.attention import attention_overlays, png_size  # noqa: E402
from lerobot_endowam.policies.endowam.action_expert import ActionExpert  # noqa: E402
from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy  # noqa: E402
from lerobot_endowam.policies.endowam.world_model import Features  # noqa: E402

SIZE = 64

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("state_dim, latent_dim", [(None, None), (3, None), (3, 6)])
def test_cross_attention_reproduces_forward(state_dim, latent_dim):
    torch.manual_seed(0)
    expert = ActionExpert(
        32, chunk_size=8, n_bins=3, dim=48, n_layers=2, n_heads=4, state_dim=state_dim, latent_dim=latent_dim
    ).eval()
    feats = Features(torch.randn(2, 2 * 4 * 4, 32), (2, 4, 4), latent=torch.randn(2, 6, 8, 8))
    state = torch.randn(2, 3) if state_dim else None
    logits, maps = expert.cross_attention(feats, state)
    assert torch.allclose(logits, expert(feats, state), atol=1e-5)
    n_tokens = 32 + (64 if latent_dim else 0) + (1 if state_dim else 0)
    assert len(maps) == 2 and all(m.shape == (2, 4, 8, n_tokens) for m in maps)
    for m in maps:
        assert (m >= 0).all() and torch.allclose(m.sum(-1), torch.ones(2, 4, 8), atol=1e-5)


def test_attention_overlays_writes_grid_and_maps(tmp_path):
    torch.manual_seed(0)
    ckpts = {
        "EndoWAM": save_tiny_endowam(tmp_path / "fg", SIZE, variant="fg"),
        "w/o Grounding DiT": save_tiny_endowam(tmp_path / "none", SIZE, variant="none"),
    }
    out = attention_overlays(ckpts, tmp_path / "fig" / "attention.png", seed=1000, frames=3, image_size=SIZE)
    assert out == tmp_path / "fig" / "attention.png"
    with Image.open(out) as im:
        assert im.size == png_size(rows=2, cols=3)
        pixels = np.asarray(im.convert("RGB"))
    assert pixels.std() > 10  # not a blank canvas
    raw = np.load(out.with_suffix(".npz"))
    assert list(raw["labels"]) == list(ckpts)
    steps = raw["steps"]
    assert len(steps) == 3 and steps[0] == 0 and (np.diff(steps) > 0).all()  # evenly spaced, first to last
    assert raw["images"].shape == (3, SIZE, SIZE, 3) and raw["images"].dtype == np.uint8
    for i in range(2):
        maps, mass = raw[f"maps_{i}"], raw[f"mass_{i}"]
        # The small preset's grid: 64 px / (8 px DCT blocks x 2x2 patches) = 4 x 4 tokens per frame.
        assert maps.shape == (3, 4, 4)
        assert np.isfinite(maps).all() and (maps >= 0).all()
        np.testing.assert_allclose(maps.sum(axis=(1, 2)), 1.0, atol=1e-4)
        # The current frame is one of H's frames (conditioning + future latent): a share in (0, 1].
        assert ((mass > 0) & (mass <= 1 + 1e-6)).all()


def test_attention_overlay_of_fine_tokens_is_at_the_latent_grid(tmp_path):
    """With fine_tokens the map covers the current frame at the latent grid (8 x 8 at 64 px): H's
    current-frame weights spread over their 2 x 2 cells plus the fine tokens' own."""
    torch.manual_seed(0)
    ckpts = {"fine": save_tiny_endowam(tmp_path / "fine", SIZE, fine_tokens=True)}
    out = attention_overlays(ckpts, tmp_path / "attention.png", seed=1000, frames=2, image_size=SIZE)
    raw = np.load(out.with_suffix(".npz"))
    maps, mass = raw["maps_0"], raw["mass_0"]
    assert maps.shape == (2, 8, 8) and (maps >= 0).all()
    np.testing.assert_allclose(maps.sum(axis=(1, 2)), 1.0, atol=1e-4)
    blocks = maps[0].reshape(4, 2, 4, 2)  # each H token's 2 x 2 latent cells
    assert blocks.std(axis=(1, 3)).max() > 1e-6  # the fine tokens make it vary inside an H token
    assert ((mass > 0) & (mass <= 1 + 1e-6)).all()
    # The map is exactly the current frame's H weights spread over their cells plus the fine tokens'
    # own weights (memory order: H's frames, then the fine tokens, then the state token).
    from lerobot_endowam.benchmark import attention as att

    policy = EndoWAMPolicy.from_pretrained(ckpts["fine"]).eval()
    feats = Features(torch.randn(1, 2 * 16, 128), (2, 4, 4), latent=torch.randn(1, 16, 8, 8), latent_frame=0)
    policy.features = lambda batch: (feats, None)
    amap, got_mass = att.attention_map(policy, {})
    with torch.no_grad():
        w = policy.model.action_expert.cross_attention(feats, None)[1][-1][0].mean(dim=(0, 1)).double()
    fine = w[32:96].reshape(8, 8)
    coarse = w[:16].reshape(4, 4).repeat_interleave(2, 0).repeat_interleave(2, 1) / 4
    assert got_mass == pytest.approx(float(w[:16].sum() + fine.sum()), rel=1e-6)
    np.testing.assert_allclose(amap, ((coarse + fine) / (coarse + fine).sum()).numpy(), atol=1e-7)


def test_attention_overlays_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="at least one checkpoint"):
        attention_overlays({}, tmp_path / "a.png")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        attention_overlays({"x": tmp_path / "missing"}, tmp_path / "a.png")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no config.json"):
        attention_overlays({"x": tmp_path / "empty"}, tmp_path / "a.png")
    ckpt = save_tiny_endowam(tmp_path / "fg", SIZE, variant="fg")
    with pytest.raises(ValueError, match="takes 64x64 images"):
        attention_overlays({"x": ckpt}, tmp_path / "a.png", image_size=128)
    with pytest.raises(ValueError, match=r"\.png"):
        attention_overlays({"x": ckpt}, tmp_path / "a.jpg", image_size=SIZE)
    with pytest.raises(ValueError, match="Unknown endoscope task"):
        attention_overlays({"x": ckpt}, tmp_path / "a.png", task="colonoscopy", image_size=SIZE)


def test_public_features_are_what_the_action_expert_reads(tmp_path):
    """`EndoWAMPolicy.features` (what the attention maps read) gives exactly `predict_logits`."""
    from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy

    torch.manual_seed(0)
    policy = EndoWAMPolicy(small_config(SIZE, use_state=True)).eval()
    batch = {
        "observation.images.endoscope": torch.rand(2, 3, SIZE, SIZE),
        "observation.state": torch.randn(2, 3),
        "task": ["reach the stone", "reach the papilla"],
    }
    feats, state = policy.features(batch)
    assert state is not None and state.shape == (2, 3)
    with torch.no_grad():
        assert torch.equal(policy.model.action_logits(feats, state), policy.predict_logits(batch))
