"""One training config per shipped model: `lerobot-train --config_path=configs/<model>.json` gives
the policy config that `checkpoints/<model>/config.json` holds, provenance aside.

Each file is parsed as `lerobot-train` parses it (LeRobot's `parser.wrap` on the argv, draccus
decoding `TrainPipelineConfig`, then `cfg.validate()`), without training, and its policy fields are
compared with the checkpoint's. Left out of the comparison (`PROVENANCE`):

- `pretrained_path`, `pretrained_revision`: where a fine-tuned stage started (a run's outputs/
  folder); the recipe (`endowam-recipe`) passes it per stage.
- `device`: the machine the run trained on; LeRobot picks the available one when it is unset.
- `input_features`, `output_features`: `make_policy` fills them from the dataset (the camera, the
  state, the action) and `set_dataset_feature_metadata` drops the supervision labels.
- `action_class_weights` of a model trained from scratch whose config leaves them to
  `balance_action_classes`: computed from its training dataset when training starts. A fine-tuned
  model's config states them, because a fine-tune on other data would compute others.
"""

# No `from __future__ import annotations`: `parser.wrap` reads the real annotation type.

import json
import sys

import draccus
import lerobot.policies  # noqa: F401  (registers LeRobot's policy configs, as lerobot-train's imports do)
import pytest
from endowam_fixtures import REPO
from lerobot.configs import parser
from lerobot.configs.train import TrainPipelineConfig

import lerobot_policy_endowam  # noqa: F401  (our plugin: the endowam policy and the endoscope env)

CHECKPOINTS = REPO / "checkpoints"
CONFIGS = REPO / "configs"
SHIPPED = sorted(p.name for p in CHECKPOINTS.iterdir() if (p / "config.json").is_file())
PROVENANCE = ("pretrained_path", "pretrained_revision", "device", "input_features", "output_features")


def parse_as_lerobot_train(config_path, *overrides: str) -> TrainPipelineConfig:
    """`lerobot-train --config_path=<config_path> <overrides>` up to and including `cfg.validate()`."""
    captured = {}

    @parser.wrap()
    def _train(cfg: TrainPipelineConfig):
        cfg.validate()  # what lerobot_train.train() does first
        captured["cfg"] = cfg

    saved = sys.argv
    sys.argv = ["lerobot-train", f"--config_path={config_path}", *overrides]
    try:
        _train()
    finally:
        sys.argv = saved
    return captured["cfg"]


def policy_differences(cfg: TrainPipelineConfig, checkpoint: dict) -> dict[str, tuple]:
    """{field: (from the config file, in the checkpoint)} for every policy field that differs."""
    parsed = json.loads(json.dumps(draccus.encode(cfg.policy)))
    skip = set(PROVENANCE) | {"type"}
    from_scratch = checkpoint.get("pretrained_path") is None
    if from_scratch and parsed.get("action_class_weights") is None and parsed.get("balance_action_classes"):
        skip.add("action_class_weights")  # the training dataset gives them
    fields = (set(parsed) | set(checkpoint)) - skip
    absent = "<absent>"
    return {
        k: (parsed.get(k, absent), checkpoint.get(k, absent))
        for k in sorted(fields)
        if parsed.get(k, absent) != checkpoint.get(k, absent)
    }


def test_every_shipped_checkpoint_is_tested():
    assert {
        "endowam_small",
        "endowam_small_dagger",
        "endowam_small_map_dagger",
        "endowam_small_map_dagger3",
    } <= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_config_file_gives_the_shipped_policy_config(name):
    path = CONFIGS / f"{name}.json"
    assert path.is_file(), f"checkpoints/{name} has no training config: add configs/{name}.json"
    cfg = parse_as_lerobot_train(path)
    checkpoint = json.loads((CHECKPOINTS / name / "config.json").read_text())
    assert cfg.policy.type == checkpoint["type"] == "endowam"
    diff = policy_differences(cfg, checkpoint)
    assert not diff, f"configs/{name}.json differs from checkpoints/{name}/config.json in " + "; ".join(
        f"{k}: config {json.dumps(a)[:80]} vs checkpoint {json.dumps(b)[:80]}" for k, (a, b) in diff.items()
    )
    assert f"`{name}.json`" in (CONFIGS / "README.md").read_text(), (
        f"configs/README.md does not list {name}.json"
    )


def test_a_differing_field_is_named():
    """The comparison is not vacuous: one overridden field and the class weights of a fine-tuned
    model left to the dataset both show up."""
    checkpoint = json.loads((CHECKPOINTS / "endowam_small_map_dagger3" / "config.json").read_text())
    cfg = parse_as_lerobot_train(
        CONFIGS / "endowam_small_map_dagger3.json", "--policy.map_teacher_forcing=0.25", "--policy.device=cpu"
    )
    assert policy_differences(cfg, checkpoint) == {"map_teacher_forcing": (0.25, 0.5)}
    cfg.policy.action_class_weights = None
    assert set(policy_differences(cfg, checkpoint)) == {"map_teacher_forcing", "action_class_weights"}
