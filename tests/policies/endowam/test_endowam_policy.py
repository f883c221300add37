"""EndoWAM (small preset) as a LeRobot policy on a mini EndoMotion dataset: discovery, supervision
kept out of the inputs, overfitting, inference never touching the grounding branch, checkpoints,
bad input, variants."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from endowam_fixtures import batch_from, load_dataset, small_config  # noqa: E402
from lerobot.configs import PreTrainedConfig  # noqa: E402
from lerobot.policies.factory import get_policy_class, make_policy, make_pre_post_processors  # noqa: E402
from safetensors import safe_open  # noqa: E402
from safetensors.torch import save_file  # noqa: E402

from lerobot_endowam.endomotion import schema  # noqa: E402
from lerobot_endowam.policies.endowam.configuration_endowam import EndoWAMConfig  # noqa: E402
from lerobot_endowam.policies.endowam.grounding import (  # noqa: E402
    GroundingDiT,
    OBBHead,
    annotated_map_logits,
    box_occupancy,
    crop_obb,
    map_centre,
    map_summary,
)
from lerobot_endowam.policies.endowam.modeling_endowam import CHECKPOINT_FORMAT, EndoWAMPolicy  # noqa: E402
from lerobot_env_endoscope.steering import to_bins

SIZE = 64
FRAMES = [0, 6, 12, 18, 24, 36, 42, 48, 54, 60]  # a handful of frames from both episodes
OVERFIT_FRAMES = [0, 12, 24, 42, 54, 60]  # three of each episode: 70 steps fit them (0.98 / 1 / 1 at step 60)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def root(mini_endomotion) -> Path:
    return mini_endomotion  # 64 px = SIZE


def _trained_setup(root: Path, **kw):
    """Policy + processors exactly as lerobot-train builds them from a dataset."""
    cfg = EndoWAMConfig(device="cpu", image_size=SIZE, **kw)
    ds = load_dataset(root, cfg)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    return policy, pre, post, ds


def _observation(batch: dict) -> dict:
    """What lerobot-eval hands the policy: the current image, state and task only."""
    return {
        schema.IMAGE: batch[schema.IMAGE][:, 0],
        schema.STATE: batch[schema.STATE][:, 0],
        "task": list(batch["task"]),
    }


def test_registered_and_discovered():
    assert PreTrainedConfig.get_choice_class("endowam") is EndoWAMConfig
    assert get_policy_class("endowam") is EndoWAMPolicy
    pre, post = make_pre_post_processors(small_config(SIZE))  # resolved by naming convention
    assert pre is not None and post is not None


def test_supervision_is_neither_input_nor_normalised(root):
    policy, pre, _, ds = _trained_setup(root)
    cfg = policy.config
    assert set(cfg.input_features) == {schema.IMAGE, schema.STATE}
    raw = batch_from(ds, FRAMES[:3])
    batch = pre(dict(raw))
    for key in schema.SUPERVISION_KEYS:
        assert torch.equal(batch[key], raw[key]), key  # passed through, unnormalised
    assert not torch.equal(batch[schema.STATE], raw[schema.STATE])  # the state input is normalised
    # Dataset-derived class weights were written back into the config (so checkpoints keep them).
    w = torch.tensor(cfg.action_class_weights)
    assert w.shape == (3, cfg.n_bins) and (w >= 0.25).all() and (w <= 4.0).all()


def _fit(root: Path, steps: int):
    """`steps` AdamW steps of the small preset on OVERFIT_FRAMES: (policy, batch, action losses, last info)."""
    torch.manual_seed(0)
    policy, pre, _, ds = _trained_setup(root, optimizer_lr=1e-3)
    batch = batch_from(ds, OVERFIT_FRAMES, pre)
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    policy.train()
    losses = []
    for _ in range(steps):
        loss, info = policy(batch)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        losses.append(info["action_loss"])
    return policy, batch, losses, info


def test_a_few_steps_lower_the_action_loss(root):
    """20 steps on six frames: the action loss falls to well under 0.7 of its start (measured 0.35
    and 0.5 of it for torch seeds 0 and 1); a policy whose gradients do not reach its weights stays
    at the start. The full fit is the slow test below."""
    _, _, losses, info = _fit(root, 20)
    assert set(info) >= {
        "action_loss",
        "video_loss",
        "ground_loss",
        "acc_insertion",
        "acc_roll",
        "acc_bending",
    }
    assert sum(losses[-5:]) / 5 < 0.7 * sum(losses[:5]) / 5, losses


@pytest.mark.slow
def test_overfits_a_handful_of_frames(root):
    policy, batch, losses, _ = _fit(root, 70)
    assert sum(losses[-5:]) / 5 < 0.3 * sum(losses[:5]) / 5
    # Accuracy of the inference path (fixed noise seed, bin centres back to bins) on those frames.
    policy.eval()
    chunk = policy.predict_action_chunk(_observation(batch))  # (B, K, 3) bin centres
    pred = torch.round((chunk + 1.0) * (policy.config.n_bins - 1) / 2.0).long()
    labels = torch.from_numpy(to_bins(batch[schema.ACTION].numpy(), policy.config.n_bins))
    valid = ~batch[f"{schema.ACTION}_is_pad"][..., None].expand_as(labels)
    acc = ((pred == labels) & valid).sum((0, 1)).float() / valid.sum((0, 1))
    assert (acc >= 0.95).all(), acc


class _Calls:
    def __init__(self, module: torch.nn.Module):
        self.n = 0
        module.register_forward_hook(self._hook)

    def _hook(self, *_):
        self.n += 1


def test_inference_never_runs_grounding_decoder_or_late_blocks(root, monkeypatch):
    policy, pre, _, ds = _trained_setup(root)
    assert isinstance(policy.model.grounding, GroundingDiT)
    batch = batch_from(ds, FRAMES[:2], pre)
    t = policy.model.world_model.backbone.transformer
    grounding, expert = _Calls(policy.model.grounding), _Calls(policy.model.action_expert)
    late = [_Calls(b) for b in t.transformer_blocks[policy.config.feature_block + 1 :]] + [_Calls(t.proj_out)]
    decodes = []
    monkeypatch.setattr(policy.model.world_model.encoder, "decode_images", lambda z: decodes.append(z))

    policy.eval()
    policy.reset()
    for _ in range(policy.config.n_action_steps + 1):  # two chunk inferences through the queue
        action = policy.select_action(_observation(batch))
    assert action.shape == (2, 3)
    assert expert.n == 2 and grounding.n == 0 and all(c.n == 0 for c in late) and not decodes

    policy.train()
    policy(batch)
    assert grounding.n == 1 and all(c.n == 1 for c in late)  # the video loss runs the full DiT


def test_checkpoint_roundtrip_is_exact(root, tmp_path):
    policy, pre, _, ds = _trained_setup(root)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))  # not the init: a load that skipped a tensor shows
    obs = _observation(batch_from(ds, FRAMES[:4], pre))
    policy.eval()
    before = policy.predict_action_chunk(obs)
    feats_before = policy.features(obs)[0].tokens
    policy.save_pretrained(tmp_path)
    loaded = EndoWAMPolicy.from_pretrained(tmp_path)
    assert torch.equal(loaded.predict_action_chunk(obs), before)
    assert torch.equal(loaded.features(obs)[0].tokens, feats_before)
    with safe_open(str(tmp_path / "model.safetensors"), "pt") as f:
        assert f.metadata()["endowam.preset"] == '"small"'


@pytest.mark.parametrize(
    "change, match",
    [
        ({"variant": "cg"}, "variant"),
        ({"use_state": True}, "use_state"),
        (
            {
                "preset": "cosmos-predict2.5-2b",
                "text_encoder": "hashed",
                "lora_rank": 0,
                "feature_block": 1,
                "transformer": {
                    "num_layers": 2,
                    "num_attention_heads": 2,
                    "attention_head_dim": 16,
                    "text_embed_dim": 32,
                    "crossattn_proj_in_channels": 32,
                    "encoder_hidden_states_channels": 32,
                    "adaln_lora_dim": 8,
                },
                "vae": {"base_dim": 8, "dim_mult": [1, 1, 1, 1], "num_res_blocks": 1},
            },
            "preset",
        ),
    ],
    ids=["other-variant", "other-features", "other-preset"],
)
def test_mismatching_checkpoint_fails_clearly(tmp_path, change, match):
    small_config(SIZE)
    EndoWAMPolicy(small_config(SIZE)).save_pretrained(tmp_path)
    other = small_config(SIZE, **change)
    with pytest.raises(RuntimeError, match=f"another EndoWAM architecture.*{match}"):
        EndoWAMPolicy.from_pretrained(tmp_path, config=other)


def test_foreign_or_partial_checkpoint_fails_clearly(tmp_path):
    policy = EndoWAMPolicy(small_config(SIZE))
    save_file({"w": torch.zeros(1)}, str(tmp_path / "model.safetensors"))
    policy.config._save_pretrained(tmp_path)
    with pytest.raises(RuntimeError, match="not an EndoWAM checkpoint"):
        EndoWAMPolicy.from_pretrained(tmp_path)
    state = {k: v for k, v in policy.state_dict().items() if not k.startswith("model.action_expert.")}
    arch = {f"endowam.{k}": v for k, v in policy.config.architecture().items()}
    save_file(state, str(tmp_path / "model.safetensors"), metadata=arch)  # no format: the first layout
    older = (
        "model.safetensors is in EndoWAM checkpoint format 1, an older or unknown one.*reads format 3 only"
    )
    with pytest.raises(RuntimeError, match=older + ".*Download the checkpoint again.*or retrain it"):
        EndoWAMPolicy.from_pretrained(tmp_path)
    save_file(
        state, str(tmp_path / "model.safetensors"), metadata={**arch, "endowam.format": CHECKPOINT_FORMAT}
    )
    with pytest.raises(RuntimeError, match="missing keys"):
        EndoWAMPolicy.from_pretrained(tmp_path)


def _rewrite(path: Path, state: dict, metadata: dict, fmt: str) -> None:
    save_file(state, str(path), metadata={**metadata, "endowam.format": fmt})


def test_other_checkpoint_formats_are_refused_with_what_to_do(tmp_path):
    """Only CHECKPOINT_FORMAT loads: an older format (2 stored the same tensors without the core's
    `model.` prefix) or a newer one is refused before any weight is read, naming the file and both
    formats; the format decides the keys, so format-2 keys under format 3 do not fit either."""
    policy = EndoWAMPolicy(small_config(SIZE, use_state=True))
    policy.save_pretrained(tmp_path)
    path = tmp_path / "model.safetensors"
    with safe_open(str(path), "pt") as f:
        metadata, state = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    assert metadata["endowam.format"] == CHECKPOINT_FORMAT == "3"
    assert set(state) == set(policy.state_dict()) and all(k.startswith("model.") for k in state)
    old = {k.removeprefix("model."): v for k, v in state.items()}

    _rewrite(path, old, metadata, "2")
    with pytest.raises(
        RuntimeError,
        match=r"model\.safetensors is in EndoWAM checkpoint format 2, an older.*format 3 "
        r"only\. Download the checkpoint again .*retrain it",
    ):
        EndoWAMPolicy.from_pretrained(tmp_path)
    _rewrite(path, old, metadata, CHECKPOINT_FORMAT)
    with pytest.raises(RuntimeError, match=r"missing keys \['model\..*unexpected \['action_expert\."):
        EndoWAMPolicy.from_pretrained(tmp_path)
    _rewrite(path, state, metadata, "4")
    with pytest.raises(
        RuntimeError,
        match="model.safetensors is in EndoWAM checkpoint format 4, newer than the "
        "format 3 this lerobot-endowam reads: update lerobot-endowam",
    ):
        EndoWAMPolicy.from_pretrained(tmp_path)
    _rewrite(path, state, metadata, CHECKPOINT_FORMAT)
    loaded = EndoWAMPolicy.from_pretrained(tmp_path)
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in state.items())


@pytest.mark.parametrize("keep", [0, 7, 100, -4096])
def test_a_damaged_model_file_is_refused_with_how_to_get_it_again(tmp_path, keep):
    """A truncated model.safetensors (cut inside its length field, its header or its tensors) is
    named as damaged, with how to get it again, instead of safetensors' header traceback."""
    policy = EndoWAMPolicy(small_config(SIZE))
    policy.save_pretrained(tmp_path / "good")
    data = (tmp_path / "good" / "model.safetensors").read_bytes()
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_bytes((tmp_path / "good" / "config.json").read_bytes())
    (bad / "model.safetensors").write_bytes(data[:keep])
    with pytest.raises(RuntimeError) as info:
        EndoWAMPolicy.from_pretrained(bad)
    msg = str(info.value)
    assert (
        str(bad / "model.safetensors") in msg
        and "is damaged: it is truncated or not a safetensors file" in msg
    )
    assert "hf download" in msg and "re-clone" in msg and "retrain" in msg
    # The intact file loads, so the message is about the file, not the model.
    EndoWAMPolicy.from_pretrained(tmp_path / "good")


def test_core_is_a_plain_module_behind_the_policy():
    """The model is an nn.Module, not a policy: no queue, no checkpoint code; the policy's
    inference and training paths are the core's, after the batch checks."""
    from lerobot.policies.pretrained import PreTrainedPolicy

    from lerobot_endowam.policies.endowam.core import EndoWAM

    policy = EndoWAMPolicy(small_config(SIZE)).eval()
    assert isinstance(policy.model, EndoWAM) and not isinstance(policy.model, PreTrainedPolicy)
    assert {n.split(".")[0] for n, _ in policy.named_parameters()} == {"model"}
    batch = {schema.IMAGE: torch.rand(2, 3, SIZE, SIZE), "task": "reach the stone"}
    with torch.no_grad():
        feats, state = policy.model.features(batch)
        assert state is None
        assert torch.equal(policy.model.action_logits(feats), policy.predict_logits(batch))
        assert torch.equal(policy.actions(feats), policy.predict_action_chunk(batch))


def test_callers_use_no_private_member_of_a_policy():
    """Outside the policy packages (benchmarks, CLIs, dataset tools) nothing reads a policy's or
    its model's private attributes (issue 11: the attention code reads the public `features`)."""
    import ast

    package = Path(__file__).resolve().parents[3] / "lerobot_endowam"
    found = []
    for path in sorted(package.rglob("*.py")):
        if "policies" in path.relative_to(package).parts:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if (
                not isinstance(node, ast.Attribute)
                or not node.attr.startswith("_")
                or node.attr.endswith("__")
            ):
                continue
            owner = getattr(node.value, "attr", None) or getattr(node.value, "id", "")
            if "policy" in owner or owner == "model":
                found.append(f"{path.relative_to(package)}:{node.lineno} {owner}.{node.attr}")
    assert not found, found


def test_bad_input_fails_clearly(root):
    policy, pre, _, ds = _trained_setup(root, variant="fg")
    batch = batch_from(ds, FRAMES[:2], pre)
    obs = _observation(batch)
    policy.eval()
    with pytest.raises(ValueError, match="needs the camera 'observation.images.endoscope'"):
        policy.select_action(
            {k: v for k, v in obs.items() if k != schema.IMAGE}
            | {"observation.images.wrist": obs[schema.IMAGE]}
        )
    with pytest.raises(ValueError, match="image_size"):
        policy.select_action({**obs, schema.IMAGE: torch.rand(2, 3, 96, 96)})
    with pytest.raises(ValueError, match="language instruction"):
        policy.select_action({k: v for k, v in obs.items() if k != "task"})
    with pytest.raises(ValueError, match="non-empty instruction"):
        policy.select_action({**obs, "task": ["", ""]})
    policy.train()
    with pytest.raises(ValueError, match=r"lacks \['observation.target_obb'"):
        policy({k: v for k, v in batch.items() if k != schema.TARGET_OBB})
    with pytest.raises(ValueError, match="observation_delta_indices"):
        policy({**batch, schema.IMAGE: batch[schema.IMAGE][:, 0]})


def test_config_rejects_unusable_setups():
    features = {k: {"shape": (SIZE, SIZE, 3) if k == schema.IMAGE else (1,)} for k in schema.features(SIZE)}
    no_targets = {k: v for k, v in features.items() if k not in (schema.TARGET_OBB, schema.TARGET_VALID)}
    with pytest.raises(
        ValueError, match=r"trains on \['observation.target_obb'.*variant 'fg' \(--policy.variant=none"
    ):
        small_config(SIZE, variant="fg").set_dataset_feature_metadata(no_targets)
    small_config(SIZE, variant="none").set_dataset_feature_metadata(no_targets)  # fine without boxes
    # The current-region heads read the boxes too, whatever the variant; the message names them.
    with pytest.raises(ValueError, match=r"lambda_region_map > 0 \(--policy.lambda_region_map=0\)"):
        small_config(SIZE, variant="none", lambda_region_map=1.0).set_dataset_feature_metadata(no_targets)
    with pytest.raises(
        ValueError, match=r"map_conditioning=True reads the region map: it needs lambda_region_map > 0"
    ):
        small_config(SIZE, map_conditioning=True)
    with pytest.raises(ValueError, match="set --policy.image_size=64"):
        small_config(128).set_dataset_feature_metadata(features)
    with pytest.raises(ValueError, match="needs the camera"):
        EndoWAMConfig(
            device="cpu", image_size=SIZE, input_features={}, output_features={}
        ).validate_features()
    for bad, message in (
        ({"variant": "xg"}, r"variant must be one of .*got 'xg'"),
        ({"n_action_steps": 9}, r"n_action_steps must be in \[1, chunk_size=8\], got 9"),
        ({"feature_block": 6}, r"feature_block must be in \[0, 5\], got 6"),
        ({"tau_v": 0.0}, r"tau_v must be in \(0, 1\], got 0.0"),
        ({"preset": "big"}, r"Unknown EndoWAM preset 'big'"),
        ({"action_decoding": "mean"}, r"action_decoding must be one of .*got 'mean'"),
        ({"compile_mode": "fast"}, r"compile_mode must be one of default\|.*got 'fast'"),
    ):
        with pytest.raises(ValueError, match=message):
            small_config(SIZE, **bad)


@pytest.mark.parametrize("variant", ["fg", "cg", "fg_gen", "eg", "none"])
def test_variants_train_and_act(root, variant):
    torch.manual_seed(0)
    policy, pre, _, ds = _trained_setup(root, variant=variant)
    expected = {"fg": GroundingDiT, "cg": OBBHead}.get(variant, type(None))
    assert isinstance(policy.model.grounding, expected)
    batch = batch_from(ds, FRAMES[:4], pre)
    loss, info = policy(batch)
    loss.backward()
    assert torch.isfinite(loss)
    assert info["ground_loss"] > 0 if variant in ("fg", "cg", "fg_gen") else info["ground_loss"] == 0
    policy.eval()
    cond, _, _ = policy.conditioning(_observation(batch))
    feats, _ = policy.features(_observation(batch))
    n_cond, n_gen = (2 if variant == "eg" else 1), (2 if variant == "fg_gen" else 1)
    assert cond.shape[2] == n_cond and feats.grid[0] == n_cond + n_gen
    chunk = policy.predict_action_chunk(_observation(batch))
    centres = set(torch.linspace(-1, 1, policy.config.n_bins).tolist())
    assert chunk.shape == (4, policy.config.chunk_size, 3) and set(chunk.unique().tolist()) <= centres


def test_rotated_box_crop():
    img = torch.zeros(1, 3, 64, 64)
    img[:, 0, 8:24, 40:56] = 1.0  # a red square: x 40..56, y 8..24
    box = torch.tensor([[48 / 64, 16 / 64, 16 / 64, 16 / 64, 0.0]])
    assert crop_obb(img, box, 16)[0, 0].mean() > 0.95
    # Rotating the box by 90 degrees about its centre still covers the same square.
    box[0, 4] = torch.pi / 2
    assert crop_obb(img, box, 16)[0, 0].mean() > 0.95
    # A box elsewhere sees none of it.
    assert crop_obb(img, torch.tensor([[0.25, 0.75, 0.2, 0.2, 0.3]]), 16).abs().max() == 0


@pytest.mark.parametrize("n_bins", [3, 5])
def test_labels_derived_from_the_action_chunk_equal_the_stored_ones(n_bins):
    from lerobot_endowam.endomotion.labels import LOST_COMMAND, is_lost
    from lerobot_endowam.policies.endowam.modeling_endowam import action_labels
    from lerobot_env_endoscope.steering import bin_edges

    g = torch.Generator().manual_seed(0)
    action = torch.rand(64, 8, 3, generator=g) * 2 - 1
    action[0, :4] = torch.tensor(
        bin_edges(n_bins)[0]
    )  # exactly on an edge: digitize puts it in the upper bin
    action[1, 2] = torch.tensor(LOST_COMMAND)
    bins, valid = action_labels(action, n_bins)
    np.testing.assert_array_equal(bins.numpy(), to_bins(action.numpy(), n_bins))
    np.testing.assert_array_equal(valid.numpy(), np.repeat(~is_lost(action.numpy())[..., None], 3, -1))
    assert valid[1, 2].sum() == 0 and valid.sum() == valid.numel() - 3


def test_dataset_built_with_other_bins_is_refused_before_training(tmp_path):
    from types import SimpleNamespace

    from lerobot_endowam.policies.endowam.modeling_endowam import check_dataset_bins

    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "endomotion_build.json").write_text('{"plan": {"bins": 5}}')
    check_dataset_bins(SimpleNamespace(root=tmp_path), 5)
    with pytest.raises(ValueError, match=r"built with 5 action bins.*n_bins=3"):
        check_dataset_bins(SimpleNamespace(root=tmp_path), 3)


def test_a_sample_decodes_only_the_frames_the_model_reads():
    cfg = small_config(64)
    assert cfg.observation_delta_indices == [0, cfg.future_stride]
    assert cfg.action_delta_indices == list(range(cfg.chunk_size))


def test_policy_bins_default_to_the_label_rule_s():
    from lerobot_endowam.endomotion.build import BuildConfig
    from lerobot_endowam.endomotion.labels import LabelRule

    assert EndoWAMConfig().n_bins == LabelRule().n_bins == BuildConfig(Path("x"), "a/b", 1).bins


def test_box_loss_trains_a_head_on_the_current_region_only_when_asked(root):
    policy, pre, _, ds = _trained_setup(root, lambda_box=1.0)
    assert policy.model.box_head is not None and _trained_setup(root)[0].model.box_head is None
    batch = batch_from(ds, FRAMES, pre)
    assert batch[schema.TARGET_VALID][:, 0].sum() > 0  # some current frames have a detected region
    policy.train()
    loss, info = policy(batch)
    assert info["box_loss"] > 0
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.model.box_head.parameters())
    # Its weights are part of the architecture: a checkpoint with the head does not load without it.
    assert policy.config.architecture()["box_head"] == "true"


def test_box_occupancy_covers_the_rotated_box_and_the_map_centre_finds_it():
    left_half = box_occupancy(torch.tensor([[0.25, 0.5, 0.5, 1.0, 0.0]]), (4, 4))[0]
    assert torch.equal(left_half, torch.tensor([[1.0, 1.0, 0.0, 0.0]]).expand(4, 4))
    # Turned by 90 degrees the box's width runs down the image: a 0.25-wide column, half of two cells.
    column = box_occupancy(torch.tensor([[0.5, 0.5, 1.0, 0.25, math.pi / 2 - 1e-6]]), (4, 4))[0]
    assert torch.allclose(column, torch.tensor([[0.0, 0.5, 0.5, 0.0]]).expand(4, 4))
    # The share of the image a box covers is its area, also when turned.
    box = torch.tensor([[0.4, 0.6, 0.3, 0.2, 0.7]])
    assert box_occupancy(box, (16, 16)).mean().item() == pytest.approx(0.06, abs=0.004)
    logits = torch.logit(box_occupancy(box, (16, 16)).clamp(1e-4, 1 - 1e-4))
    assert torch.allclose(map_centre(logits), box[:, :2], atol=0.01)
    # Counter-clockwise in the image (y down, schema.py): a long thin box at +45 degrees runs from
    # the bottom left to the top right, as crop_obb reads it.
    diagonal = box_occupancy(torch.tensor([[0.5, 0.5, 1.2, 0.1, math.pi / 4]]), (4, 4))[0]
    assert diagonal[0, 3] > 0.2 and diagonal[3, 0] > 0.2 and diagonal[0, 0] == diagonal[3, 3] == 0
    image = box_occupancy(torch.tensor([[0.5, 0.5, 1.2, 0.1, math.pi / 4]]), (32, 32))[None]
    assert crop_obb(image, torch.tensor([[0.5, 0.5, 1.0, 0.08, math.pi / 4]]), 16).mean() > 0.9
    # The map's centre is its peak's: a background probability of 0.01 everywhere and a second,
    # fainter blob elsewhere do not pull it (a whole-map mean would land near the image centre).
    small = torch.tensor([[0.8, 0.8, 0.1, 0.1, 0.0]])
    p = (
        0.01
        + 0.98 * box_occupancy(small, (16, 16))
        + 0.5 * box_occupancy(torch.tensor([[0.2, 0.3, 0.1, 0.1, 0.0]]), (16, 16))
    )
    assert torch.allclose(map_centre(torch.logit(p.clamp(max=0.999))), small[:, :2], atol=0.02)


def test_region_map_loss_trains_a_dense_head_that_inference_never_runs(root):
    policy, pre, _, ds = _trained_setup(root, lambda_region_map=1.0)
    head = policy.model.region_map_head
    assert head is not None and _trained_setup(root)[0].model.region_map_head is None
    batch = batch_from(ds, FRAMES, pre)
    policy.train()
    loss, info = policy(batch)
    assert info["map_loss"] > 0 and info["box_loss"] == 0
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())
    # A map over the current frame at the latent grid (H's tokens un-patchified).
    feats, _ = policy.model.features(batch)
    assert head.predict(feats).shape == (len(batch[schema.ACTION]), SIZE // 8, SIZE // 8)
    # Training only: select_action never reads it; and its weights are part of the architecture.
    calls = []
    head.predict = lambda *a: calls.append(1)
    policy.eval().reset()
    policy.select_action(_observation(batch))
    assert calls == [] and policy.config.architecture()["region_map_head"] == "true"
    assert "region_map_head" not in EndoWAMConfig(device="cpu").architecture()


def test_region_map_head_learns_where_the_box_is(root):
    """A few steps on one batch move the map's centre towards the annotated boxes: the loss reaches
    the head's weights with the right sign (a wrong box convention or flipped map would not)."""
    torch.manual_seed(0)
    policy, pre, _, ds = _trained_setup(root, lambda_region_map=1.0, lambda_video=0.0, variant="none")
    batch = batch_from(ds, FRAMES, pre)
    seen = batch[schema.TARGET_VALID][:, 0].reshape(-1) > 0.5
    assert seen.sum() > 0
    obb = batch[schema.TARGET_OBB][:, 0]

    def error() -> float:
        with torch.no_grad():
            feats, _ = policy.model.features(batch)
            centre = map_centre(policy.model.region_map_head.predict(feats))
        return float((centre - obb[:, :2]).norm(dim=-1)[seen].mean())

    before = error()
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    policy.train()
    for _ in range(30):
        loss, _ = policy(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    policy.eval()
    assert error() < 0.5 * before


def test_map_summary_reads_offset_size_and_confidence_of_the_peak_blob():
    """dx, dy in view radii (x right, y down), the blob's size as the side of a square of its mass,
    its peak; a fainter second blob changes none of them."""
    boxes = torch.tensor([[0.75, 0.25, 0.25, 0.25, 0.0], [0.5, 0.5, 0.5, 0.5, 0.0]])
    p = 0.01 + 0.98 * box_occupancy(boxes, (16, 16))
    p[0] += 0.4 * box_occupancy(torch.tensor([[0.2, 0.8, 0.1, 0.1, 0.0]]), (16, 16))[0]
    s = map_summary(torch.logit(p.clamp(max=0.999)))
    assert torch.allclose(s[:, :2], torch.tensor([[0.5, -0.5], [0.0, 0.0]]), atol=1e-3)
    assert torch.allclose(s[:, 2], torch.tensor([0.5, 1.0]), atol=0.01)
    assert torch.allclose(s[:, 3], torch.tensor([0.99, 0.99]), atol=1e-3)
    faint = map_summary(torch.logit(0.3 * box_occupancy(boxes[:1], (16, 16)) + 0.01))
    assert faint[0, 3] < 0.32 and torch.allclose(faint[0, :2], s[0, :2], atol=1e-3)


def test_map_conditioning_hands_the_expert_the_detached_region_map(root, tmp_path):
    """With map_conditioning the map head runs at inference and the actions depend on what it found; the
    action loss does not reach the map head (detached), the token's projection does; checkpoints
    carry it in their architecture and reload exactly."""
    torch.manual_seed(0)
    policy, pre, _, ds = _trained_setup(root, lambda_region_map=1.0, map_conditioning=True, use_state=True)
    model = policy.model
    batch = batch_from(ds, FRAMES[:4], pre)
    feats, state = model.features(batch)
    region = model.region_summary(feats)
    assert region.shape == (4, 4) and not region.requires_grad
    # The embedding's last layer starts at zero: the expert starts as it would without the map.
    shifted = torch.roll(model.region_map_head.predict(feats), shifts=(5, 5), dims=(1, 2))
    base = model.action_logits(feats, state)
    assert torch.equal(model.action_logits(feats, state, shifted), base)
    model.action_logits(feats, state).sum().backward()
    assert all(p.grad is None for p in model.region_map_head.parameters())
    assert model.action_expert.region_proj[-1].weight.grad.abs().sum() > 0
    # Trained (here: random) embedding weights: the actions follow the map.
    with torch.no_grad():
        model.action_expert.region_proj[-1].weight.normal_(0, 0.1)
    base = model.action_logits(feats, state)
    assert (model.action_logits(feats, state, shifted) - base).abs().max() > 1e-3
    # Inference runs the head (select_action), and the architecture says so.
    calls = []
    real = model.region_map_head.predict
    model.region_map_head.predict = lambda *a: calls.append(1) or real(*a)
    policy.eval().reset()
    policy.select_action(_observation(batch))
    assert calls and policy.config.architecture()["map_conditioning"] == "true"
    assert "map_conditioning" not in small_config(SIZE, lambda_region_map=1.0).architecture()
    model.region_map_head.predict = real
    obs = _observation(batch)
    before = policy.predict_action_chunk(obs)
    policy.save_pretrained(tmp_path)
    assert torch.equal(EndoWAMPolicy.from_pretrained(tmp_path).predict_action_chunk(obs), before)


def test_map_teacher_forcing_reads_the_annotated_region_in_training_only(root):
    """map_teacher_forcing=1: in training the action expert reads the annotated box's coverage on
    every sample whose region is annotated and the predicted map on the others; the map's loss still
    scores the prediction; inference reads the prediction. 0 reads the prediction everywhere."""
    torch.manual_seed(0)
    policy, pre, _, ds = _trained_setup(
        root, lambda_region_map=1.0, map_conditioning=True, use_state=True, map_teacher_forcing=1.0
    )
    model = policy.model
    batch = batch_from(ds, FRAMES[:4], pre)
    valid = batch[schema.TARGET_VALID].clone()
    valid.view(4, -1)[0] = 0.0  # sample 0: no annotated region
    valid.view(4, -1)[1:, 0] = 1.0
    batch[schema.TARGET_VALID] = valid
    seen, maps = [], []
    real, real_predict = model.action_expert.forward, model.region_map_head.predict
    model.action_expert.forward = lambda feats, state, region: (
        seen.append(region) or real(feats, state, region)
    )
    model.region_map_head.predict = lambda feats: maps.append(real_predict(feats).detach()) or maps[-1]
    map_losses = []
    for p in (1.0, 0.0):
        policy.config.map_teacher_forcing = p
        policy.train()
        map_losses.append(policy(batch)[1]["map_loss"])
    policy.eval()
    with torch.no_grad():
        feats, state = model.features(batch)
        model.action_logits(feats, state)
    model.action_expert.forward, model.region_map_head.predict = real, real_predict
    (forced, plain, at_inference), predicted = seen, [map_summary(m) for m in maps]
    annotated = map_summary(annotated_map_logits(batch[schema.TARGET_OBB][:, 0], tuple(maps[0].shape[-2:])))
    assert torch.allclose(forced[1:], annotated[1:], atol=1e-5) and torch.allclose(forced[0], predicted[0][0])
    assert not torch.allclose(annotated[1:], predicted[0][1:], atol=1e-2)  # the test can tell them apart
    assert torch.allclose(plain, predicted[1]) and torch.allclose(at_inference, predicted[2])
    # The map's loss scores the prediction either way (the two training passes draw their own noise).
    assert map_losses[0] == pytest.approx(
        model.region_map_head.loss(
            maps[0], batch[schema.TARGET_OBB][:, 0].float(), valid.view(4, -1)[:, 0]
        ).item(),
        rel=1e-4,
    )
    with pytest.raises(ValueError, match=r"map_teacher_forcing is a share .* in \[0, 1\]; got 1.5"):
        small_config(SIZE, lambda_region_map=1.0, map_conditioning=True, map_teacher_forcing=1.5)
    with pytest.raises(ValueError, match="map_teacher_forcing replaces .* it needs map_conditioning=True"):
        small_config(SIZE, lambda_region_map=1.0, map_teacher_forcing=0.5)


def test_state_in_world_model_lets_h_read_the_state(root):
    """H is the world model's: with state_in_world_model the insertion reading changes it (the
    grounding and region-map heads read H only); without, only the action expert sees the state."""
    for on in (True, False):
        torch.manual_seed(0)
        policy, pre, _, ds = _trained_setup(root, use_state=True, state_in_world_model=on)
        policy.eval()
        batch = batch_from(ds, FRAMES[:2], pre)
        moved = dict(batch, **{schema.STATE: batch[schema.STATE] + 1.0})
        h, h_moved = (policy.model.features(b)[0].tokens for b in (batch, moved))
        assert (not torch.allclose(h, h_moved)) == on
        assert (policy.model.state_context is not None) == on
        assert ("state_in_world_model" in policy.config.architecture()) == on
        if on:  # what the DiT reads is checked before it is read
            no_state = {k: v for k, v in batch.items() if k != schema.STATE}
            with pytest.raises(ValueError, match=schema.STATE):
                policy.conditioning(no_state)
    with pytest.raises(ValueError, match="state_in_world_model=True .* needs use_state=True"):
        EndoWAMConfig(device="cpu", state_in_world_model=True)


@pytest.mark.parametrize("variant", ["fg", "fg_gen", "eg"])
def test_video_loss_on_a_batch_fraction(root, variant):
    """video_batch_fraction < 1: the video pass sees only the first ceil(fraction * B) samples, with
    their conditioning (the EG crop, fg_gen's target crops) cut to match."""
    policy, pre, _, ds = _trained_setup(root, variant=variant, video_batch_fraction=0.5)
    batch = batch_from(ds, FRAMES[:4], pre)
    policy.train()
    seen = []
    real = policy.model.velocity_error
    policy.model.velocity_error = lambda x0, *c: seen.append(x0.shape[0]) or real(x0, *c)
    loss, info = policy(batch)
    assert seen == [2] and torch.isfinite(loss) and info["video_loss"] > 0


def test_action_decoding_argmax_or_expectation():
    """argmax executes the likeliest bin's centre; expectation the probability-weighted centre."""
    from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy

    logits = torch.log(torch.tensor([[0.0, 0.0, 0.5, 0.4, 0.1], [0.1, 0.7, 0.2, 0.0, 0.0]]).clamp_min(1e-12))
    centres = torch.linspace(-1, 1, 5)  # steering.bin_centres(5)
    argmax = EndoWAMPolicy(small_config(SIZE)).eval()
    assert torch.allclose(argmax.decode(logits), torch.tensor([0.0, -0.5]))
    expectation = EndoWAMPolicy(small_config(SIZE, action_decoding="expectation")).eval()
    want = (logits.softmax(-1) * centres).sum(-1)
    assert torch.allclose(expectation.decode(logits), want, atol=1e-6)
    assert torch.allclose(want, torch.tensor([0.5 * 0.4 + 1.0 * 0.1, -1 * 0.1 - 0.5 * 0.7]), atol=1e-6)


def test_fine_tokens_let_the_expert_and_box_head_read_the_current_latent(root, tmp_path):
    """fine_tokens: the action expert and the box head also read the current frame's clean latent
    at the latent grid (twice H's resolution per side), at positions in H's token units; the
    grounding branch does not. A change confined to one latent cell reaches the actions through
    them, and a checkpoint with them does not load into a config without them."""
    from lerobot_endowam.policies.endowam.action_expert import grid_positions, latent_positions

    policy, pre, _, ds = _trained_setup(root, fine_tokens=True, lambda_box=1.0, use_state=True)
    model = policy.model.eval()
    feats, state = model.features(batch_from(ds, FRAMES[:2], pre))
    t, h, w = feats.grid
    assert feats.latent is not None and feats.latent.shape[-2:] == (2 * h, 2 * w)
    memory = model.action_expert.memory(feats, state)
    assert memory.shape[1] == t * h * w + 4 * h * w + 1  # H, the fine tokens, the state token
    assert (
        model.grounding.resampler.context.fine is None and model.box_head.resampler.context.fine is not None
    )
    # A fine cell's code sits between the codes of the H tokens around it, nearest its own.
    fine, coarse = (
        latent_positions((2 * h, 2 * w), feats.grid, 96, memory.device),
        grid_positions(feats.grid, 96, "cpu"),
    )
    nearest = torch.cdist(fine, coarse[: h * w]).argmin(-1).view(2 * h, 2 * w)
    rows, cols = torch.arange(2 * h)[:, None] // 2, torch.arange(2 * w)[None] // 2
    assert torch.equal(nearest, rows * w + cols)
    # One latent cell changed, H kept: the logits change only through the fine tokens.
    base = model.action_logits(feats, state)
    poked = type(feats)(feats.tokens, feats.grid, feats.latent.clone())
    poked.latent[:, :, 3, 5] += 3.0
    assert (model.action_logits(poked, state) - base).abs().max() > 1e-4
    # EG conditions on [crop, current frame]: the fine tokens are coded as H's second frame.
    eg = _trained_setup(root, fine_tokens=True, variant="eg")[0].model.eval()
    eg_feats = eg.features(batch_from(ds, FRAMES[:2], pre))[0]
    assert eg_feats.latent_frame == 1 and eg_feats.grid[0] == 3
    eg_fine = latent_positions((2 * h, 2 * w), eg_feats.grid, 96, "cpu", eg_feats.latent_frame)
    eg_coarse = grid_positions(eg_feats.grid, 96, "cpu")
    assert torch.equal(torch.cdist(eg_fine, eg_coarse).argmin(-1).view(2 * h, 2 * w), h * w + rows * w + cols)
    without = _trained_setup(root, lambda_box=1.0, use_state=True)[0].model.eval()
    assert torch.equal(without.action_logits(poked, state), without.action_logits(feats, state))
    policy.save_pretrained(tmp_path)
    other = dataclasses.replace(policy.config, fine_tokens=False)
    with pytest.raises(RuntimeError, match="another EndoWAM architecture.*fine_tokens"):
        EndoWAMPolicy.from_pretrained(tmp_path, config=other)


def _linear_output_dtypes(policy: EndoWAMPolicy, run) -> set[torch.dtype]:
    """dtypes of every nn.Linear output (world model, expert, heads) while run() runs."""
    seen: set[torch.dtype] = set()
    hooks = [
        m.register_forward_hook(lambda _m, _i, out: seen.add(out.dtype))
        for m in policy.modules()
        if isinstance(m, torch.nn.Linear)
    ]
    try:
        run()
    finally:
        for h in hooks:
            h.remove()
    return seen


def test_use_amp_runs_bfloat16_with_float32_weights_and_matches_float32(root):
    torch.manual_seed(0)
    fp32, pre, _, ds = _trained_setup(root, use_state=True, lambda_box=1.0)
    amp, *_ = _trained_setup(root, use_state=True, lambda_box=1.0, use_amp=True)
    amp.load_state_dict(fp32.state_dict())
    batch = batch_from(ds, FRAMES[:6], pre)
    obs = _observation(batch)
    for p in (fp32, amp):
        p.eval()
    assert _linear_output_dtypes(fp32, lambda: fp32.predict_logits(obs)) == {torch.float32}
    assert _linear_output_dtypes(amp, lambda: amp.predict_logits(obs)) == {torch.bfloat16}
    ref, low = fp32.predict_logits(obs), amp.predict_logits(obs)
    assert low.dtype == torch.float32  # decode and the losses read float32 logits
    assert (low - ref).abs().max() < 0.05 * ref.abs().max()
    assert (low.argmax(-1) == ref.argmax(-1)).float().mean() > 0.9
    # lerobot-eval runs select_action inside its own bfloat16 autocast when use_amp is on and hands
    # the action to numpy: both decodings return float32 there (expectation once returned bfloat16).
    for decoding in ("argmax", "expectation"):
        amp.config.action_decoding = decoding
        amp.reset()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            action = amp.select_action(obs)
        assert action.dtype == torch.float32 and action.numpy().shape == (len(obs["task"]), 3)
    amp.config.action_decoding = "argmax"
    # What reads H outside the policy's own passes (the learning curve's box head, the attention
    # overlay) runs under the same precision and returns float32 close to float32's.
    from lerobot_endowam.benchmark.attention import attention_map
    from lerobot_endowam.benchmark.learning_curve import heldout_frames

    f32, f16 = (heldout_frames(p, pre, root, max_samples=4) for p in (fp32, amp))
    assert f16["pred"].dtype == np.float32 and np.abs(f16["pred"] - f32["pred"]).max() < 0.05
    one = {k: (v[:1] if isinstance(v, (torch.Tensor, list)) else v) for k, v in obs.items()}
    map32, map16 = attention_map(fp32, one)[0], attention_map(amp, one)[0]
    assert np.abs(map16 - map32).max() < 0.05 * map32.max()
    # Training: bfloat16 activations, float32 weights and gradients, the loss close to float32's.
    for p in (fp32, amp):
        p.train()
    torch.manual_seed(1)
    loss_ref, _ = fp32(batch)
    torch.manual_seed(1)
    seen = _linear_output_dtypes(amp, lambda: amp(batch)[0].backward())
    torch.manual_seed(1)
    loss_low, _ = amp(batch)
    assert seen == {torch.bfloat16}
    assert abs(float(loss_low) - float(loss_ref)) < 0.05 * float(loss_ref)
    assert all(
        p.dtype == torch.float32 and p.grad is not None and p.grad.dtype == torch.float32
        for p in amp.get_optim_params()
        if p.grad is not None
    )
    assert sum(p.grad is not None for p in amp.get_optim_params()) > 0.9 * len(amp.get_optim_params())


def test_compile_model_compiles_the_transformer_blocks_in_place(root, tmp_path):
    from diffusers.models.transformers.transformer_cosmos import CosmosTransformerBlock

    torch.manual_seed(0)
    eager, pre, _, ds = _trained_setup(root)
    compiled, *_ = _trained_setup(root, compile_model=True)
    blocks = [m for m in compiled.modules() if isinstance(m, CosmosTransformerBlock)]
    n_world = compiled.config.transformer_kwargs["num_layers"]
    n_ground = compiled.config.grounding_dit_kwargs["num_layers"]
    assert len(blocks) == n_world + n_ground and all(b._compiled_call_impl is not None for b in blocks)
    assert not any(
        b._compiled_call_impl is not None for b in eager.modules() if isinstance(b, CosmosTransformerBlock)
    )
    assert list(compiled.state_dict()) == list(eager.state_dict())  # same keys: checkpoints interchange
    compiled.save_pretrained(tmp_path)
    reloaded = EndoWAMPolicy.from_pretrained(
        tmp_path, config=dataclasses.replace(compiled.config, compile_model=False)
    )
    assert all(
        torch.equal(a, b)
        for a, b in zip(reloaded.state_dict().values(), compiled.state_dict().values(), strict=True)
    )
    # The compiled blocks compute what the eager ones do (dynamo's eager backend: the graph
    # capture without inductor's C++ build, which takes a minute on a CPU).
    traced, *_ = _trained_setup(root)
    traced.load_state_dict(eager.state_dict())
    assert traced.model.compile_blocks(backend="eager") == n_world + n_ground
    obs = _observation(batch_from(ds, FRAMES[:4], pre))
    for p in (eager, traced):
        p.eval()
    assert torch.allclose(traced.predict_logits(obs), eager.predict_logits(obs), atol=1e-5)


@pytest.mark.parametrize("native", [True, False])
def test_use_amp_warns_on_a_cpu_that_emulates_bfloat16(monkeypatch, caplog, native):
    from lerobot_endowam.policies.endowam import modeling_endowam

    monkeypatch.setattr(modeling_endowam, "cpu_has_bfloat16", lambda: native)
    with caplog.at_level("WARNING"):
        EndoWAMPolicy(small_config(SIZE, use_amp=True))
        EndoWAMPolicy(small_config(SIZE))  # no amp: never a warning
    warned = [r for r in caplog.records if "use_amp on a CPU without bfloat16" in r.getMessage()]
    assert len(warned) == (0 if native else 1)
    if warned:
        assert "--policy.use_amp=false" in warned[0].getMessage()
