"""EndoMotion by repo id alone (`--dataset.repo_id`, no `--dataset.root`) with HF_HUB_OFFLINE=1:
the two places LeRobot 0.6 reads a dataset from without the network, and EndoWAM built on it."""

from __future__ import annotations

import json
import shutil

import huggingface_hub
import pytest
import torch
from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset
from lerobot.policies.factory import make_policy

from lerobot_endowam.endomotion import schema
from lerobot_endowam.policies.endowam.configuration_endowam import EndoWAMConfig

REPO_ID = "someone/endomotion"
COMMIT = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture
def lerobot_home(tmp_path, monkeypatch):
    """An empty $HF_LEROBOT_HOME (and its hub/ snapshot cache), offline."""
    import lerobot.datasets.dataset_metadata as dataset_metadata

    home = tmp_path / "lerobot_home"
    monkeypatch.setattr(dataset_metadata, "HF_LEROBOT_HOME", home)
    monkeypatch.setattr(dataset_metadata, "HF_LEROBOT_HUB_CACHE", home / "hub")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    return home


def _same_frames(a: LeRobotDataset, b: LeRobotDataset) -> None:
    assert len(a) == len(b) and a.meta.total_episodes == b.meta.total_episodes
    for i in (0, len(a) // 2, len(a) - 1):
        x, y = a[i], b[i]
        assert torch.equal(x[schema.IMAGE], y[schema.IMAGE]) and torch.equal(
            x[schema.ACTION], y[schema.ACTION]
        )


def test_by_repo_id_from_the_lerobot_home(mini_endomotion, lerobot_home):
    """$HF_LEROBOT_HOME/<repo_id> (what `endowam-build-dataset --root` there, or a download with
    `--dataset.root`, leaves) loads by repo id offline, and EndoWAM reads its build record there."""
    root = mini_endomotion
    shutil.copytree(root, lerobot_home / REPO_ID)
    ds = LeRobotDataset(REPO_ID, video_backend="pyav")
    assert ds.root == lerobot_home / REPO_ID
    _same_frames(ds, LeRobotDataset("local/mini_endomotion", root=root, video_backend="pyav"))
    cfg = EndoWAMConfig(device="cpu", image_size=64)
    policy = make_policy(cfg, ds_meta=ds.meta)
    assert torch.tensor(policy.config.action_class_weights).shape == (3, cfg.n_bins)
    # The n_bins check reads meta/endomotion_build.json from the resolved root.
    (ds.root / "meta" / "endomotion_build.json").write_text(json.dumps({"plan": {"bins": 3}}))
    with pytest.raises(ValueError, match="built with 3 action bins per axis but the policy has n_bins=5"):
        make_policy(EndoWAMConfig(device="cpu", image_size=64), ds_meta=ds.meta)


def test_by_repo_id_from_the_hub_snapshot_cache(mini_endomotion, lerobot_home):
    """A Hub download lives in $HF_LEROBOT_HOME/hub as a snapshot. Offline it loads by repo id with a
    branch revision (`--dataset.revision=main`); the default revision (the codebase version,
    CODEBASE_VERSION) makes LeRobot 0.6 ask the Hub which version tags exist, which offline fails."""
    root = mini_endomotion
    repo = lerobot_home / "hub" / f"datasets--{REPO_ID.replace('/', '--')}"
    shutil.copytree(root, repo / "snapshots" / COMMIT)
    (repo / "refs").mkdir()
    for ref in ("main", CODEBASE_VERSION):
        (repo / "refs" / ref).write_text(COMMIT)
    ds = LeRobotDataset(REPO_ID, revision="main", video_backend="pyav")
    assert ds.root == repo / "snapshots" / COMMIT
    _same_frames(ds, LeRobotDataset("local/mini_endomotion", root=root, video_backend="pyav"))
    with pytest.raises(huggingface_hub.errors.OfflineModeIsEnabled, match="refs"):
        LeRobotDataset(REPO_ID, video_backend="pyav")
