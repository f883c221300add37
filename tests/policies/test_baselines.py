"""The baseline configs (`configs/{diffusion,act,pi05}.json`) against LeRobot 0.6.1 itself, offline.

(a) each file parses through LeRobot's own `lerobot-train` config parsing (`parser.wrap` on the
    argv, then `TrainPipelineConfig.validate`) into the right policy type, and the policy inputs that
    `make_policy` derives from our EndoMotion dataset exclude the supervision-only labels
    (`schema.SUPERVISION_KEYS`), which the JSON keeps out by declaring `policy.input_features`;
(b) diffusion trains 2 steps through the real `lerobot-train --config_path=configs/diffusion.json`
    in a subprocess on a tiny EndoMotion dataset, runs one periodic eval in the endoscope env and
    writes a checkpoint;
(c) pi0.5 data plumbing without the 4B model or the gated PaliGemma tokenizer: a dataset batch and
    an env observation go through pi0.5's own pre-processor factory (`make_pi05_pre_post_processors`,
    with a tiny local tokenizer injected where it loads `google/paligemma-3b-pt-224`) and through the
    same pipeline reloaded with LeRobot's processor `overrides` (the route `lerobot-train` takes for
    `policy.pretrained_path=lerobot/pi05_base`), and the result is fed to `PI05Policy`'s own
    input-preparation methods (`_preprocess_images`, `prepare_action`) with a config-only `self`.

The tiny dataset is written with LeRobot's own writer (`LeRobotDataset.create/add_frame/
save_episode/finalize`) with `schema.features(128)` and random frames; it does not depend on
`endowam-build-dataset`.
"""

# No `from __future__ import annotations`: `parser.wrap` reads the real annotation type.

import copy
import functools
import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import lerobot.policies  # noqa: E402,F401  (registers LeRobot's policy configs, as lerobot-train's imports do)
from endowam_fixtures import REPO  # noqa: E402
from lerobot.configs import FeatureType, parser  # noqa: E402
from lerobot.configs.train import TrainPipelineConfig  # noqa: E402
from lerobot.utils.constants import (  # noqa: E402
    ACTION,
    OBS_LANGUAGE_ATTENTION_MASK,
    OBS_LANGUAGE_TOKENS,
    OBS_STATE,
)

import lerobot_policy_endowam  # noqa: E402,F401  (our plugin: the endoscope env config)
from lerobot_endowam.endomotion import schema  # noqa: E402

CONFIGS = REPO / "configs"
BIN = Path(sys.executable).parent
IMAGE_SIZE = 128  # the configs declare 3x128x128 images: the env's and EndoMotion's default
FRAMES = 24  # per episode (shorter than pi0.5's 50-step chunk, so action padding shows)
TASKS = (
    "Navigate through the ureter and reach the kidney stone in the lower calyx.",
    "Advance_through the esophagus to the distal lesion.\n",  # '_' and '\n' exercise pi0.5's prompt cleaning
)
PALIGEMMA = "google/paligemma-3b-pt-224"
PALIGEMMA_VOCAB = 257_152  # PaliGemma's embedding rows: every token id must index into them
EVAL_SEEDS = range(1000, 2000)  # the evaluation protocol's seeds (README); training never touches them
CLI_ENV = {
    **os.environ,
    "OMP_NUM_THREADS": "1",
    "MUJOCO_GL": "egl",
    "HF_HUB_OFFLINE": "1",
    "WANDB_MODE": "disabled",
}
EXPECTED_TYPE = {"diffusion.json": "diffusion", "act.json": "act", "pi05.json": "pi05"}
POLICY_INPUTS = {schema.IMAGE, schema.STATE}


# ----------------------------------------------------------------------------------------- helpers


def parse_train_config(name: str, *overrides: str) -> TrainPipelineConfig:
    """`lerobot-train --config_path=configs/<name> <overrides>` up to (and including) `cfg.validate()`.

    The same decorator `lerobot-train` uses (`lerobot.configs.parser.wrap`, reading `sys.argv`), so
    draccus decodes the JSON exactly as the CLI does, path fields and plugin configs included. Each
    test gets its own copy of one parse per arguments (draccus spends seconds on every parse,
    building the help text of every policy type).
    """
    return copy.deepcopy(_parse_train_config(name, *overrides))


@functools.cache
def _parse_train_config(name: str, *overrides: str) -> TrainPipelineConfig:
    captured: dict = {}

    @parser.wrap()
    def _train(cfg: TrainPipelineConfig):
        cfg.validate()  # as lerobot_train.train() does first (it reads sys.argv too)
        captured["cfg"] = cfg

    saved = sys.argv
    sys.argv = ["lerobot-train", f"--config_path={CONFIGS / name}", *overrides]
    try:
        _train()
    finally:
        sys.argv = saved
    return captured["cfg"]


class _NoModel(torch.nn.Module):
    """Stands in for the policy class inside LeRobot's real `make_policy` (no weights are built).

    `make_policy` derives the features, then calls `cls(config, ...)` or, with a `pretrained_path`,
    `cls.from_pretrained(path, config=...)`; both run the config's own `validate_features()` as the
    real policies' constructors do.
    """

    loaded_from: list[str] = []

    def __init__(self, config, **kwargs):
        super().__init__()
        config.validate_features()
        self.config = config

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, **kwargs):
        cls.loaded_from.append(str(pretrained_name_or_path))
        return cls(config, **kwargs)


def make_policy_features(cfg: TrainPipelineConfig, meta, monkeypatch) -> None:
    """Run LeRobot's `make_policy(cfg.policy, ds_meta=meta)` with the model class stubbed out."""
    from lerobot.policies import factory

    monkeypatch.setattr(factory, "get_policy_class", lambda name: _NoModel)
    factory.make_policy(cfg=cfg.policy, ds_meta=meta, rename_map=cfg.rename_map)


def collate(dataset, indices) -> dict:
    """A batch as lerobot-train's DataLoader makes it (default collate), camera frames as float."""
    batch = torch.utils.data.default_collate([dataset[int(i)] for i in indices])
    for key in dataset.meta.camera_keys:
        if batch[key].dtype == torch.uint8:
            batch[key] = batch[key].float() / 255.0
    return batch


def run_cli(*args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BIN / args[0]), *args[1:]],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=CLI_ENV,
        cwd=REPO,
    )


# ---------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def endomotion_root(tmp_path_factory) -> Path:
    """A tiny EndoMotion (LeRobotDataset v3, videos encoded): 2 episodes x 24 random frames."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("baselines") / "endomotion"
    features = {**schema.features(IMAGE_SIZE), **schema.EPISODE_FEATURES}
    ds = LeRobotDataset.create(
        repo_id="endowam/endomotion", fps=10, features=features, root=root, robot_type="endoscope"
    )
    rng = np.random.default_rng(0)
    for episode, task in enumerate(TASKS):
        for frame in range(FRAMES):
            ds.add_frame(
                {
                    schema.IMAGE: rng.integers(0, 256, (IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8),
                    schema.STATE: np.array([1.5 * frame, 0.1 * episode, 0.02 * frame], np.float32)
                    + rng.normal(0, 0.1, 3).astype(np.float32),
                    schema.ACTION: rng.uniform(-1, 1, 3).astype(np.float32),
                    schema.ACTION_BINS: rng.integers(0, 9, 3).astype(np.float32),
                    schema.ACTION_VALID: np.ones(3, np.float32),
                    schema.TARGET_OBB: np.array([0.5, 0.5, 0.2, 0.1, 0.3], np.float32)
                    * 7.0,  # far off any norm
                    schema.TARGET_VALID: np.array([frame % 2], np.float32),
                    schema.PHASE: np.array([min(frame // 8, 2)], np.float32),
                    schema.PROCEDURE: np.array([episode], np.int64),
                    schema.SOURCE_SEED: np.array([episode], np.int64),
                    schema.ROLL_INDEX: np.array([0], np.int64),
                    schema.ROLL_DEG: np.array([0.0], np.float32),
                    "task": task,
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


@pytest.fixture(scope="module")
def meta(endomotion_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata("endowam/endomotion", root=endomotion_root)


@pytest.fixture(scope="module")
def local_tokenizer_dir(tmp_path_factory) -> Path:
    """A tiny byte-level BPE tokenizer saved as a transformers fast tokenizer (no Hub, no PaliGemma).

    Byte-level, so any prompt round-trips; PaliGemma's special-token ids (pad 0, eos 1, bos 2) and
    its BOS prefix, so the sequences have the layout pi0.5's model expects.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400,
        special_tokens=["<pad>", "<eos>", "<bos>", "<unk>"],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator([f"Task: {t.strip()}, State: 12 200 3;\nAction: " for t in TASKS] * 4, trainer)
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, bos_token="<bos>", eos_token="<eos>", pad_token="<pad>", unk_token="<unk>"
    )
    path = tmp_path_factory.mktemp("tokenizer")
    fast.save_pretrained(path)
    return path


@pytest.fixture
def local_tokenizer(local_tokenizer_dir):
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(local_tokenizer_dir)


@pytest.fixture
def paligemma_resolves_locally(monkeypatch, local_tokenizer_dir):
    """Where pi0.5's factory loads `AutoTokenizer.from_pretrained("google/paligemma-3b-pt-224")`
    (`lerobot.processor.tokenizer_processor`), resolve that id to the local tokenizer instead.
    Records the ids asked for; any other id fails."""
    from lerobot.processor import tokenizer_processor
    from transformers import AutoTokenizer

    asked: list[str] = []

    class _LocalAutoTokenizer:
        @staticmethod
        def from_pretrained(name, *args, **kwargs):
            asked.append(str(name))
            assert str(name) == PALIGEMMA, f"unexpected tokenizer {name!r}"
            return AutoTokenizer.from_pretrained(local_tokenizer_dir)

    monkeypatch.setattr(tokenizer_processor, "AutoTokenizer", _LocalAutoTokenizer)
    return asked


# ----------------------------------------------------------------------- (a) configs through LeRobot


@pytest.mark.parametrize("name", sorted(EXPECTED_TYPE))
def test_config_parses_to_policy_without_supervision_inputs(name, endomotion_root, meta, monkeypatch):
    cfg = parse_train_config(name, f"--dataset.root={endomotion_root}")
    policy = cfg.policy
    assert policy.type == EXPECTED_TYPE[name]
    assert (
        type(policy).__name__
        == {"diffusion": "DiffusionConfig", "act": "ACTConfig", "pi05": "PI05Config"}[policy.type]
    )
    assert cfg.dataset.repo_id == "endowam/endomotion" and cfg.dataset.root == str(endomotion_root)
    assert cfg.env.type == "endoscope" and cfg.env.image_size == IMAGE_SIZE
    assert cfg.env_eval_freq > 0 and cfg.eval.n_episodes > 0
    assert cfg.seed not in EVAL_SEEDS  # periodic eval starts at cfg.seed: never on the evaluation seeds
    assert cfg.wandb.enable is False and policy.push_to_hub is False
    assert cfg.optimizer is not None  # the policy's training preset (validate() applied it)

    # The JSON declares the inputs; LeRobot's make_policy keeps them (it only fills empty ones) and
    # sets the outputs from the dataset.
    assert set(policy.input_features) == POLICY_INPUTS
    _NoModel.loaded_from.clear()
    make_policy_features(cfg, meta, monkeypatch)
    assert set(policy.input_features) == POLICY_INPUTS
    assert not set(schema.SUPERVISION_KEYS) & set(policy.input_features)
    assert policy.input_features[schema.IMAGE].shape == (3, IMAGE_SIZE, IMAGE_SIZE)
    assert policy.input_features[schema.STATE].shape == (3,)
    assert {k: tuple(v.shape) for k, v in policy.output_features.items()} == {ACTION: (3,)}
    assert list(policy.image_features) == [schema.IMAGE]

    if policy.type == "diffusion":
        assert policy.pretrained_backbone_weights is None and policy.use_group_norm is True
        assert policy.crop_shape is not None and max(policy.crop_shape) <= IMAGE_SIZE
        assert policy.horizon % 2 ** len(policy.down_dims) == 0
    if policy.type == "act":
        assert policy.pretrained_backbone_weights is None  # offline: no torchvision download
    if policy.type == "pi05":
        raw = json.loads((CONFIGS / name).read_text())["policy"]
        assert raw["device"] == "cuda" and policy.dtype == "bfloat16"
        assert str(policy.pretrained_path) == "lerobot/pi05_base" == _NoModel.loaded_from[-1]
        assert policy.gradient_checkpointing is True


def test_without_declared_inputs_make_policy_would_feed_the_labels(endomotion_root, meta, monkeypatch):
    """Why the JSONs declare `input_features`: left empty, make_policy takes every `observation.*`
    feature of EndoMotion as a STATE input, the supervision labels included."""
    cfg = parse_train_config("diffusion.json", f"--dataset.root={endomotion_root}")
    cfg.policy.input_features = {}
    make_policy_features(cfg, meta, monkeypatch)
    assert set(schema.SUPERVISION_KEYS) <= set(cfg.policy.input_features)
    assert all(cfg.policy.input_features[k].type is FeatureType.STATE for k in schema.SUPERVISION_KEYS)


ENDOWAM_CONFIGS = {
    "endowam_small.json": "fg",
    "endowam_cg.json": "cg",
    "endowam_fg_gen.json": "fg_gen",
    "endowam_eg.json": "eg",
    "endowam_none.json": "none",
    "endowam_noaug.json": "fg",
    "endowam_cosmos2b.json": "fg",
}


def test_matched_protocol_across_baselines_and_endowam(endomotion_root):
    """The paper's matched protocol: every training config (baselines, EndoWAM presets, variants and
    ablations) uses the same data, steps, batch, seed and periodic eval; only the no-augmentation
    ablation reads the unrotated (--rolls 1) build of the same trajectories."""
    names = sorted(EXPECTED_TYPE) + sorted(ENDOWAM_CONFIGS)
    cfgs = {name: parse_train_config(name, f"--dataset.root={endomotion_root}") for name in names}
    protocol = {
        name: (c.steps, c.batch_size, c.seed, c.env.type, c.env.task, c.env_eval_freq, c.save_freq)
        for name, c in cfgs.items()
    }
    assert len(set(protocol.values())) == 1, protocol
    assert protocol["diffusion.json"][:2] == (30000, 32)
    data = {name: c.dataset.repo_id for name, c in cfgs.items()}
    assert data.pop("endowam_noaug.json") == "endowam/endomotion_rolls1"
    assert set(data.values()) == {"endowam/endomotion"}
    for name, variant in ENDOWAM_CONFIGS.items():
        assert cfgs[name].policy.type == "endowam" and cfgs[name].policy.variant == variant


@pytest.mark.parametrize("name", ["diffusion.json", "act.json"])
def test_processor_leaves_labels_out_of_normalisation(name, endomotion_root, meta, monkeypatch):
    """LeRobot's own processor for the baseline normalises the declared inputs only."""
    from lerobot.datasets.factory import make_dataset
    from lerobot.policies import make_pre_post_processors

    cfg = parse_train_config(name, f"--dataset.root={endomotion_root}", "--dataset.video_backend=pyav")
    make_policy_features(cfg, meta, monkeypatch)
    dataset = make_dataset(cfg)
    pre, _ = make_pre_post_processors(cfg.policy, dataset_stats=dataset.meta.stats)
    raw = collate(dataset, [0, 5])
    out = pre(dict(raw))
    for key in schema.SUPERVISION_KEYS:
        torch.testing.assert_close(out[key], raw[key])  # passed through untouched
    assert not torch.allclose(out[OBS_STATE], raw[OBS_STATE])  # the state is normalised


# ------------------------------------------------------------------ (b) diffusion through lerobot-train


@pytest.mark.slow
def test_diffusion_trains_two_steps_with_lerobot_train(endomotion_root, tmp_path):
    """LeRobot's own Diffusion Policy trains on an EndoMotion build through lerobot-train (the one
    test of that pairing) and is evaluated in the endoscope env at its save step."""
    out = tmp_path / "train"
    proc = run_cli(
        "lerobot-train",
        "--config_path=configs/diffusion.json",
        f"--dataset.root={endomotion_root}",
        "--dataset.video_backend=pyav",
        f"--output_dir={out}",
        "--steps=2",
        "--batch_size=2",
        "--num_workers=0",
        "--log_freq=1",
        "--save_freq=2",
        "--policy.device=cpu",
        # CPU-sized UNet for the test (the config keeps the paper's 512/1024/2048); 16 % 2**2 == 0.
        "--policy.down_dims=[32,64]",
        "--policy.num_inference_steps=4",
        # one periodic eval at step 2: one short episode in the endoscope env
        "--env_eval_freq=2",
        "--eval.n_episodes=1",
        "--eval.batch_size=1",
        "--env.episode_length=6",
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-6000:]
    log = proc.stdout + proc.stderr
    assert "End of training" in log and "Eval policy at step 2" in log

    ckpt = out / "checkpoints" / "000002"
    model_dir = ckpt / "pretrained_model"
    for f in (
        "config.json",
        "model.safetensors",
        "train_config.json",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    ):
        assert (model_dir / f).is_file(), f
    assert list(model_dir.glob("policy_preprocessor_step_*_normalizer_processor.safetensors"))
    for f in (
        "training_step.json",
        "optimizer_state.safetensors",
        "scheduler_state.json",
        "rng_state.safetensors",
    ):
        assert (ckpt / "training_state" / f).is_file(), f
    assert (out / "checkpoints" / "last").resolve() == ckpt.resolve()
    assert json.loads((ckpt / "training_state" / "training_step.json").read_text())["step"] == 2

    config = json.loads((model_dir / "config.json").read_text())
    assert config["type"] == "diffusion"
    assert set(config["input_features"]) == POLICY_INPUTS
    assert config["pretrained_backbone_weights"] is None and config["use_group_norm"] is True
    train = json.loads((model_dir / "train_config.json").read_text())
    assert train["dataset"]["repo_id"] == "endowam/endomotion" and train["env"]["type"] == "endoscope"
    assert (out / "eval" / "videos_step_000002").is_dir()


# ------------------------------------------------------------------------------ (c) pi0.5 plumbing


def _pi05(endomotion_root, meta, monkeypatch):
    cfg = parse_train_config("pi05.json", f"--dataset.root={endomotion_root}", "--dataset.video_backend=pyav")
    make_policy_features(cfg, meta, monkeypatch)  # features exactly as make_policy sets them (no model)
    return cfg


def _config_only_policy(config) -> SimpleNamespace:
    """What `PI05Policy._preprocess_images` / `prepare_action` read from `self`: the config and the
    device of the parameters."""
    return SimpleNamespace(config=config, parameters=lambda: iter([torch.zeros(1)]))


def _expected_prompt(task: str, normalised_state: torch.Tensor) -> str:
    """openpi's pi0.5 prompt (`PaligemmaTokenizer.tokenize` with discrete state), written out."""
    bins = np.digitize(normalised_state.numpy(), bins=np.linspace(-1, 1, 256 + 1)[:-1]) - 1
    text = task.strip().replace("_", " ").replace("\n", " ")
    return f"Task: {text}, State: {' '.join(map(str, bins))};\nAction: "


def _check_model_inputs(cfg, out: dict, tokenizer, tasks: list[str], raw_state: torch.Tensor, stats) -> None:
    """`out` is pi0.5's pre-processed batch: check it against the model's own input preparation."""
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    policy_cfg = cfg.policy
    batch = len(tasks)
    # State: quantile-normalised with the dataset's q01/q99, then only *written into the prompt*
    # (pi0.5 has no state projection: max_state_dim is not used to pad it).
    q01, q99 = (torch.as_tensor(stats[OBS_STATE][q], dtype=torch.float32) for q in ("q01", "q99"))
    expected_state = 2.0 * (raw_state - q01) / torch.clamp(q99 - q01, min=1e-8) - 1.0
    torch.testing.assert_close(out[OBS_STATE], expected_state, atol=1e-5, rtol=1e-5)
    assert out[OBS_STATE].shape == (batch, 3)

    # Language: token ids and a boolean mask, padded to tokenizer_max_length, BOS first.
    tokens, mask = out[OBS_LANGUAGE_TOKENS], out[OBS_LANGUAGE_ATTENTION_MASK]
    assert tokens.shape == mask.shape == (batch, policy_cfg.tokenizer_max_length)
    assert tokens.dtype == torch.long and mask.dtype == torch.bool
    assert int(tokens.max()) < PALIGEMMA_VOCAB and int(tokens.min()) >= 0
    for i, task in enumerate(tasks):
        n = int(mask[i].sum())
        assert mask[i, :n].all() and not mask[i, n:].any()  # right padding
        assert int(tokens[i, 0]) == tokenizer.bos_token_id
        assert (tokens[i, n:] == tokenizer.pad_token_id).all()
        prompt = tokenizer.decode(tokens[i, :n], skip_special_tokens=True)
        assert prompt == _expected_prompt(task, out[OBS_STATE][i])

    # Images: the model's own preparation resizes to image_resolution and maps [0, 1] -> [-1, 1].
    assert out[schema.IMAGE].shape == (batch, 3, IMAGE_SIZE, IMAGE_SIZE)
    assert out[schema.IMAGE].dtype == torch.float32
    assert float(out[schema.IMAGE].min()) >= 0.0 and float(out[schema.IMAGE].max()) <= 1.0
    images, img_masks = PI05Policy._preprocess_images(_config_only_policy(policy_cfg), out)
    assert len(images) == len(img_masks) == len(policy_cfg.image_features) == 1
    assert images[0].shape == (batch, 3, *policy_cfg.image_resolution) == (batch, 3, 224, 224)
    assert float(images[0].min()) >= -1.0 and float(images[0].max()) <= 1.0
    assert img_masks[0].dtype == torch.bool and img_masks[0].all()


def test_pi05_preprocessor_on_dataset_batch(
    endomotion_root, meta, monkeypatch, paligemma_resolves_locally, local_tokenizer
):
    from lerobot.datasets.factory import make_dataset
    from lerobot.policies import make_pre_post_processors
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    cfg = _pi05(endomotion_root, meta, monkeypatch)
    policy_cfg = cfg.policy
    dataset = make_dataset(cfg)  # delta timestamps from the pi0.5 config: 50-step action chunks
    stats = dataset.meta.stats
    assert {"q01", "q99"} <= set(stats[OBS_STATE]) and {"q01", "q99"} <= set(stats[ACTION])

    # pi0.5's own factory, resolved by name as lerobot-train does without a pretrained path.
    pre, post = make_pre_post_processors(policy_cfg, dataset_stats=stats)
    assert paligemma_resolves_locally == [PALIGEMMA]  # the factory asks for the gated tokenizer by name
    names = [type(s).__name__ for s in pre.steps]
    assert "Pi05PrepareStateTokenizerProcessorStep" in names and "TokenizerProcessorStep" in names
    assert names.index("NormalizerProcessorStep") < names.index("Pi05PrepareStateTokenizerProcessorStep")

    last = FRAMES + FRAMES - 1  # episode 1's last frame: its action chunk is mostly padding
    raw = collate(dataset, [0, last])
    tasks = list(raw["task"])
    assert tasks == [TASKS[0], TASKS[1]]
    out = pre(dict(raw))
    _check_model_inputs(cfg, out, local_tokenizer, tasks, raw[OBS_STATE], stats)

    # Actions: a chunk_size chunk, quantile-normalised, with its padding mask; the model pads the
    # action dimension to max_action_dim and truncates its loss back to 3.
    chunk = policy_cfg.chunk_size
    assert out[ACTION].shape == (2, chunk, 3) and out[f"{ACTION}_is_pad"].shape == (2, chunk)
    assert not out[f"{ACTION}_is_pad"][0, :FRAMES].any() and out[f"{ACTION}_is_pad"][0, FRAMES:].all()
    assert not out[f"{ACTION}_is_pad"][1, 0] and out[f"{ACTION}_is_pad"][1, 1:].all()
    actions = PI05Policy.prepare_action(_config_only_policy(policy_cfg), out)
    assert actions.shape == (2, chunk, policy_cfg.max_action_dim) == (2, 50, 32)
    torch.testing.assert_close(actions[..., :3], out[ACTION])
    assert (actions[..., 3:] == 0).all()

    # Supervision labels ride along untouched; the model reads none of them.
    for key in schema.SUPERVISION_KEYS:
        assert key not in policy_cfg.input_features
        torch.testing.assert_close(out[key], raw[key])

    # The post-processor maps a normalised action chunk back to the dataset's action scale.
    back = post(out[ACTION][:, 0].clone())
    torch.testing.assert_close(back, raw[ACTION][:, 0], atol=1e-4, rtol=1e-4)

    # lerobot-train's route for policy.pretrained_path=lerobot/pi05_base: the saved pipeline loaded
    # with overrides. The tokenizer override means no tokenizer is loaded by name at all.
    from lerobot.processor import PolicyProcessorPipeline, batch_to_transition, transition_to_batch

    saved = endomotion_root.parent / "pi05_processor"
    pre.save_pretrained(saved)
    asked_before = len(paligemma_resolves_locally)
    reloaded = PolicyProcessorPipeline.from_pretrained(
        saved,
        config_filename="policy_preprocessor.json",
        overrides={
            "device_processor": {"device": "cpu"},
            "normalizer_processor": {
                "features": {**policy_cfg.input_features, **policy_cfg.output_features},
                "norm_map": policy_cfg.normalization_mapping,
                "stats": stats,
            },
            "rename_observations_processor": {"rename_map": cfg.rename_map},
            "tokenizer_processor": {"tokenizer": local_tokenizer},
        },
        to_transition=batch_to_transition,
        to_output=transition_to_batch,
    )
    assert len(paligemma_resolves_locally) == asked_before
    again = reloaded(dict(raw))
    for key in (schema.IMAGE, OBS_STATE, ACTION, OBS_LANGUAGE_TOKENS, OBS_LANGUAGE_ATTENTION_MASK):
        torch.testing.assert_close(again[key], out[key])


def test_pi05_preprocessor_on_env_observation(
    endomotion_root, meta, monkeypatch, paligemma_resolves_locally, local_tokenizer
):
    """lerobot-eval's rollout path: env obs -> preprocess_observation -> task -> env processor ->
    pi0.5 pre-processor -> (model) -> post-processor -> env processor -> env.step."""
    from lerobot.envs import make_env, make_env_pre_post_processors
    from lerobot.envs.utils import preprocess_observation
    from lerobot.policies import make_pre_post_processors

    cfg = _pi05(endomotion_root, meta, monkeypatch)
    pre, post = make_pre_post_processors(cfg.policy, dataset_stats=meta.stats)
    env_pre, env_post = make_env_pre_post_processors(env_cfg=cfg.env, policy_cfg=cfg.policy)
    envs = make_env(cfg.env, n_envs=1, use_async_envs=False)
    vec = envs[cfg.env.type][0]
    try:
        obs, _ = vec.reset(seed=[cfg.seed])
        observation = preprocess_observation(obs)
        observation["task"] = list(vec.call("task_description"))
        assert set(observation) >= POLICY_INPUTS
        raw_state = observation[OBS_STATE].clone().float()
        out = pre(env_pre(observation))
        assert out.get(ACTION) is None  # observation only (transition_to_batch keeps the key, empty)
        _check_model_inputs(cfg, out, local_tokenizer, observation["task"], raw_state, meta.stats)

        # A model output (B, action_dim) in normalised units goes back to the env's [-1, 1] commands.
        action = env_post({ACTION: post(torch.zeros(1, 3))})[ACTION]
        assert action.shape == (1, 3)
        vec.step(action.numpy())
    finally:
        vec.close()
