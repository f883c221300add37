"""The shipped checkpoints: they load as LeRobot loads them, and they steer by the image and the instruction.

A policy whose actions ignore the image (the label prior of each chunk position) passes every
shape test and fails in closed loop. Here the trained policy sees frames on which the labelling
rule bends the tip hard one way with the roll held, and the same frames turned by 180 degrees:
rotating the view puts the lumen on the other side of the bending axis, so the rule (and a policy
that reads the image) bends the other way, with the same roll. Likewise a policy blind to its
instruction: in the renal pelvis the same frames told each calyx must give other commands.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from endowam_fixtures import REPO, FakeHub

SHIPPED = REPO / "checkpoints" / "endowam_small"


def _load(path: Path, **overrides):
    """A shipped folder as lerobot-eval loads it: (policy in eval mode, pre-, post-processor).
    `overrides` set saved config fields directly (not through LeRobot's parser, which
    `policy_speed.load_saved_policy` uses and which costs seconds a parse): `compile_model=False`
    (the same weights, without torch.compile's minute), `use_amp=False` (the float32 weights in
    float32: on a CPU without bfloat16 arithmetic torch emulates the checkpoints' autocast, 5-7x
    slower here)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy

    cfg = None
    if overrides:
        cfg = PreTrainedConfig.from_pretrained(path)
        for key, value in overrides.items():
            assert hasattr(cfg, key), key
            setattr(cfg, key, value)
    policy = EndoWAMPolicy.from_pretrained(path, config=cfg).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(path))
    return policy, pre, post


@pytest.fixture(scope="module")
def shipped():
    return _load(SHIPPED)


@pytest.fixture(scope="module")
def best():
    """Table 1's best row (map + 3 DAgger iterations) in float32, compiled off. Its behaviour tests
    measure the same fractions in float32 as under its bfloat16 autocast (checked on an AVX2 CPU):
    0.61-0.65 for the instruction, 0.75 for the rotation."""
    return _load(REPO / "checkpoints" / "endowam_small_map_dagger3", compile_model=False, use_amp=False)


def test_shipped_checkpoint_is_a_small_lerobot_pretrained_model(shipped):
    policy, _, _ = shipped
    files = {p.name for p in SHIPPED.iterdir()}
    assert {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    } <= files
    assert not any("optimizer" in f or f == "training_state" for f in files)
    assert sum(p.stat().st_size for p in SHIPPED.iterdir()) <= 25 * 2**20
    cfg = policy.config
    assert (cfg.preset, cfg.variant, cfg.use_state, cfg.n_bins, cfg.n_action_steps) == (
        "small",
        "fg",
        True,
        5,
        1,
    )


@pytest.mark.parametrize("name", sorted(p.name for p in (REPO / "checkpoints").iterdir() if p.is_dir()))
def test_shipped_checkpoints_are_in_the_current_format_and_load_every_tensor_as_saved(name):
    """Every shipped checkpoint is written in CHECKPOINT_FORMAT: every tensor of the file is the
    loaded policy's, and nothing else is."""
    from safetensors import safe_open

    from lerobot_endowam.policies.endowam.modeling_endowam import CHECKPOINT_FORMAT

    path = REPO / "checkpoints" / name
    with safe_open(str(path / "model.safetensors"), "pt") as f:
        fmt = f.metadata()["endowam.format"]
        saved = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    assert fmt == CHECKPOINT_FORMAT
    state = _load(path, compile_model=False)[0].state_dict()
    assert set(state) == set(saved) and all(k.startswith("model.") for k in state)
    for k, v in saved.items():
        assert torch.equal(state[k], v), k


@pytest.mark.parametrize("name", sorted(p.name for p in (REPO / "checkpoints").iterdir() if p.is_dir()))
def test_shipped_checkpoints_keep_the_per_token_modulation_they_were_evaluated_with(name):
    """Their results were measured with diffusers' per-token AdaLN modulation. The per-frame path
    (the default for new runs) is the same function, but under bfloat16 and compiled blocks it rounds
    differently and closed-loop outcomes follow, so each config pins the path its numbers came from."""
    import json

    from lerobot.configs.policies import PreTrainedConfig

    assert json.loads((REPO / "checkpoints" / name / "config.json").read_text())["frame_modulation"] is False
    cfg = PreTrainedConfig.from_pretrained(REPO / "checkpoints" / name)
    assert cfg.frame_modulation is False


@pytest.mark.parametrize(
    "name,steps", [("endowam_small_map_dagger", 2400), ("endowam_small_map_dagger3", 3600)]
)
def test_shipped_map_dagger_checkpoints_load_with_their_map_and_recipe_card(name, steps):
    """The map + DAgger checkpoints (Table 1's rows): LeRobot pretrained_model folders of at most
    25 MB without optimizer state, loading with the region map fed to the action expert, and a
    recipe card whose steps are the checkpoint's own (step 3,600 of a 4,800-step run for the third)."""
    import json

    path = REPO / "checkpoints" / name
    files = {p.name for p in path.iterdir()}
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "endowam_recipe.json"} <= files
    assert not any("optimizer" in f or f == "training_state" for f in files)
    assert sum(p.stat().st_size for p in path.iterdir()) <= 25 * 2**20
    cfg = _load(path, compile_model=False)[0].config
    assert cfg.map_conditioning and cfg.map_teacher_forcing == 0.5 and cfg.n_bins == 5
    card = json.loads((path / "endowam_recipe.json").read_text())
    assert card["steps"] == steps and card["batch_size"] == 16 and card["dataset"]["bins"] == cfg.n_bins


def _teacher_frames(task: str, seeds: list[int]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, str]]:
    """(frame, state, rule command, instruction) along closed-loop runs of the labelling rule
    (development seeds)."""
    from lerobot_endowam.endomotion.annotate import Annotator, procedure_args
    from lerobot_endowam.endomotion.labels import LabelRule, command
    from lerobot_env_endoscope.env import EndoscopeEnv

    env = EndoscopeEnv(task, image_size=128)
    rule = LabelRule.for_task(task)
    out = []
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            annotator = Annotator(
                env.image_size, np.random.default_rng([seed, 0xC105]), **procedure_args(task)
            )
            for _ in range(80):
                a = annotator.update(*env.scene.render_annotations())
                cmd = command(
                    a.kind, a.obb, a.depth_mm, a.near_mm, a.tracked, float(obs["agent_pos"][2]), rule
                )
                out.append(
                    (obs["pixels"].copy(), obs["agent_pos"].astype(np.float32), cmd, env.task_description)
                )
                obs, _, term, trunc, _ = env.step(cmd)
                if term or trunc:
                    break
    finally:
        env.close()
    return out


def _bending(policy, pre, frames: np.ndarray, states: np.ndarray, tasks: list[str]) -> np.ndarray:
    """The executed (first) bending command of each frame, through LeRobot's pre-processor."""
    batch = {
        "observation.images.endoscope": torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0,
        "observation.state": torch.from_numpy(states),
        "task": tasks,
    }
    with torch.no_grad():
        return policy.predict_action_chunk(pre(batch))[:, 0, 2].numpy()


def test_actions_follow_the_image_rotated_by_180_degrees(shipped):
    policy, pre, _ = shipped
    _assert_bends_with_the_image(policy, pre)  # 0.70 on its 37 frames


def test_the_best_shipped_policy_follows_the_image_rotated_by_180_degrees(best):
    """The same check on the map + 3 DAgger checkpoint (Table 1's best row): 0.75 on its 36 frames."""
    policy, pre, _ = best
    _assert_bends_with_the_image(policy, pre)


def _assert_bends_with_the_image(policy, pre) -> None:
    from lerobot_env_endoscope.steering import to_bins

    task = "esophagoscopy"
    n = policy.config.n_bins
    picked = [
        (f, s, c, t)
        for f, s, c, t in _teacher_frames(task, [3100, 3101, 3102, 3103])
        if to_bins(c, n)[2] in (0, n - 1) and to_bins(c, n)[1] == n // 2 and abs(s[2]) < 0.15
    ]
    assert len(picked) >= 6, f"only {len(picked)} frames with a hard bend and the roll held"
    frames = np.stack([p[0] for p in picked])
    states = np.stack([p[1] for p in picked])
    want = np.sign([p[2][2] for p in picked])
    tasks = [p[3] for p in picked]
    bend = _bending(policy, pre, frames, states, tasks)
    turned = _bending(policy, pre, np.ascontiguousarray(frames[:, ::-1, ::-1]), states, tasks)
    # A frame counts when the policy bends the rule's way on it AND the other way on its 180-degree
    # turn. A policy blind to the image sends the same command for both (same state and task), so
    # it scores 0 here whatever its prior.
    both = (np.sign(bend) == want) & (np.sign(turned) == -want)
    assert both.mean() >= 0.6, (
        both.mean(),
        np.mean(np.sign(bend) == want),
        np.mean(np.sign(turned) == -want),
    )


def _populate_hub_cache(cache: Path, repo_id: str, files: Path) -> None:
    """huggingface_hub's cache layout (models--<org>--<name>/snapshots/<rev>, refs/main) holding `files`."""
    import shutil

    rev = "0" * 40
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(rev)
    shutil.copytree(files, repo / "snapshots" / rev)


def test_push_then_pull_by_repo_id_offline(tmp_path, monkeypatch):
    """endowam-push-checkpoint goes through LeRobot's push_model_to_hub and the processors' push_to_hub;
    what it uploads loads back by repo id from a Hub cache with HF_HUB_OFFLINE=1."""
    import huggingface_hub.repocard
    import lerobot.policies.pretrained
    import lerobot.utils.hub

    from lerobot_endowam.cli import endowam_push_checkpoint as push_checkpoint
    from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy

    hub = FakeHub(tmp_path / "hub")
    monkeypatch.setattr(lerobot.policies.pretrained, "HfApi", hub)  # the policy's push_model_to_hub
    monkeypatch.setattr(lerobot.utils.hub, "HfApi", hub)  # the processors' push_to_hub (LeRobot's HubMixin)
    # LeRobot's generate_model_card validates the card against huggingface.co: not here.
    monkeypatch.setattr(huggingface_hub.repocard.RepoCard, "validate", lambda self, *a, **k: None)
    monkeypatch.setattr(
        push_checkpoint, "hub_problem", lambda: None
    )  # the fake Hub needs no network or token
    assert push_checkpoint.main(["--checkpoint", str(SHIPPED), "--repo-id", "someone/endowam_small"]) == 0
    pushed = tmp_path / "hub" / "someone" / "endowam_small"
    assert {
        "config.json",
        "model.safetensors",
        "train_config.json",
        "README.md",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    } <= {p.name for p in pushed.iterdir()}

    cache = tmp_path / "cache"
    _populate_hub_cache(cache, "someone/endowam_small", pushed)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))
    pulled = EndoWAMPolicy.from_pretrained("someone/endowam_small", cache_dir=cache)
    ours = EndoWAMPolicy.from_pretrained(SHIPPED)
    for (k, a), (_, b) in zip(
        sorted(pulled.state_dict().items()), sorted(ours.state_dict().items()), strict=True
    ):
        assert torch.equal(a, b), k


def test_push_refuses_a_folder_without_train_config(tmp_path):
    from lerobot_endowam.cli import endowam_push_checkpoint as push_checkpoint

    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(SystemExit):
        push_checkpoint.main(["--checkpoint", str(tmp_path), "--repo-id", "someone/x"])


def _pelvis_frames(seeds: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Frames and states where the expert enters the renal pelvis, before any calyx (dev seeds):
    where the instruction decides which mouth to steer to."""
    from lerobot_env_endoscope.env import EndoscopeEnv
    from lerobot_env_endoscope.expert import Expert

    env = EndoscopeEnv("ureteroscopy", image_size=128)
    frames, states = [], []
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            first_mouth = min(env.lumen.tubes[c].parent_s for c in ("upper", "middle", "lower"))
            expert, k = Expert(env), 0
            for _ in range(300):
                if env.path_position() > first_mouth - 8.0 and env.tip_tube() == "main":
                    if k % 3 == 0:
                        frames.append(obs["pixels"].copy())
                        states.append(obs["agent_pos"].astype(np.float32))
                    k += 1
                    if k >= 18:
                        break
                obs, _, term, trunc, _ = env.step(expert.act())
                if term or trunc:
                    break
    finally:
        env.close()
    return np.stack(frames), np.stack(states)


def test_the_best_shipped_policy_steers_by_its_instruction(best):
    """In the renal pelvis the instruction names the calyx to turn to. The same frames and states
    with the instruction naming each calyx: the executed bins change with it (0.61-0.65 of the 23 frames
    for every pair, measured), and the same instruction twice gives the same commands, so the
    difference is the instruction's. A policy blind to its text scores 0 here.
    (`endowam-instruction-probe` measures the same in closed loop, where it matters less: 32 of 96
    dev episodes enter the told calyx.)"""
    from lerobot_env_endoscope.procedures import SPECS
    from lerobot_env_endoscope.steering import to_bins

    policy, pre, _ = best
    frames, states = _pelvis_frames([3100, 3101, 3102, 3103])
    assert len(frames) >= 12, f"only {len(frames)} pelvis frames"

    def bins(calyx: str) -> np.ndarray:
        batch = {
            "observation.images.endoscope": torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0,
            "observation.state": torch.from_numpy(states),
            "task": [SPECS["ureteroscopy"].instruction.format(where=calyx)] * len(frames),
        }
        with torch.no_grad():
            actions = policy.predict_action_chunk(pre(batch))[:, 0].numpy()
        return np.array([to_bins(a, policy.config.n_bins) for a in actions])

    told = {c: bins(c) for c in ("upper", "middle", "lower")}
    assert np.array_equal(bins("lower"), told["lower"])  # the noise draw is the same each call
    for a, b in (("lower", "upper"), ("lower", "middle"), ("middle", "upper")):
        differ = (told[a] != told[b]).any(axis=1).mean()
        assert differ >= 0.4, (a, b, differ)
