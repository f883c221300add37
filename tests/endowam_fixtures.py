"""Test helpers of the EndoWAM tests: a mini EndoMotion dataset, written with LeRobot's own writer.

Until the real builder (`endowam-build-dataset`) is used here, `build_mini_endomotion` renders a
couple of short expert rollouts in the real env and labels them crudely: action bins =
steering.to_bins(expert command), the target box = the env's task region projected to pixels
(axis-aligned, side = its apparent diameter), valid when the region is visible. It follows
`lerobot_endowam.endomotion.schema` exactly, which is what the policy depends on.

Imported by the test modules as `from endowam_fixtures import ...`: pytest puts tests/ on the
import path (`pythonpath` in pyproject's [tool.pytest.ini_options]); there is no tests/__init__.py.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot.configs import FeatureType, PolicyFeature  # noqa: E402

import lerobot_policy_endowam  # noqa: E402,F401  (registers the policy and env configs)
from lerobot_endowam.endomotion import schema  # noqa: E402
from lerobot_endowam.policies.endowam.configuration_endowam import EndoWAMConfig  # noqa: E402

REPO = Path(__file__).resolve().parents[1]  # the checkout (tests/ sits at its top level)
BIN = Path(sys.executable).parent
# One thread per process: the test machine's two cores are shared, and contended threads are slower.
CLI_ENV = {
    "OMP_NUM_THREADS": "1",
    **os.environ,
    "MUJOCO_GL": "egl",
    "HF_HUB_OFFLINE": "1",
    "WANDB_MODE": "disabled",
}
PHASES = {"entrance": 0.0, "traversal": 1.0, "localization": 2.0}
# Two short episodes of different procedures and seeds: two instructions, a few dozen frames.
EPISODES = (("ureteroscopy", 0), ("esophagoscopy", 1))


def region_obb(region: dict) -> tuple[np.ndarray, float]:
    """Env task region (normalised, y up, FOV radius 1) -> schema OBB (image fractions, y down)."""
    cx, cy = 0.5 + region["dx"] / 2.0, 0.5 - region["dy"] / 2.0
    side = float(np.clip(region["radius"], 0.05, 1.0))
    obb = np.array([cx, cy, side, side, 0.0], dtype=np.float32)
    inside = 0.0 <= cx <= 1.0 and 0.0 <= cy <= 1.0
    return obb, float(region["visible"] and inside)


def build_mini_endomotion(root: Path, image_size: int = 64, frames_per_episode: int = 36, episodes=EPISODES):
    """LeRobotDataset v3 at `root` (created; must not exist) from expert rollouts."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_env_endoscope.env import EndoscopeEnv
    from lerobot_env_endoscope.expert import Expert
    from lerobot_env_endoscope.steering import to_bins

    ds = LeRobotDataset.create(
        repo_id="local/mini_endomotion",
        fps=10,
        features=schema.features(image_size),
        root=root,
        robot_type="endoscope",
    )
    for task, seed in episodes:
        env = EndoscopeEnv(task=task, image_size=image_size)
        obs, _ = env.reset(seed=seed)
        expert = Expert(env)
        for _ in range(frames_per_episode):
            region = env.task_region()
            obb, valid = region_obb(region)
            action = expert.act()
            ds.add_frame(
                {
                    schema.IMAGE: obs["pixels"],
                    schema.STATE: obs["agent_pos"].astype(np.float32),
                    schema.ACTION: action.astype(np.float32),
                    schema.ACTION_BINS: to_bins(action).astype(np.float32),
                    schema.ACTION_VALID: np.ones(3, dtype=np.float32),
                    schema.TARGET_OBB: obb,
                    schema.TARGET_VALID: np.array([valid], dtype=np.float32),
                    schema.PHASE: np.array([PHASES[region["phase"]]], dtype=np.float32),
                    "task": env.task_description,
                }
            )
            obs, _, term, trunc, _ = env.step(action)
            if term or trunc:
                break
        ds.save_episode()
        env.close()
    ds.finalize()
    return root


def mini_endomotion_root(tmp_path_factory, image_size: int = 64) -> Path:
    """The session's mini dataset, built once per session (shared by every test module)."""
    root = tmp_path_factory.getbasetemp() / f"mini_endomotion_{image_size}"
    done = root / ".complete"
    if not done.exists():
        shutil.rmtree(root, ignore_errors=True)
        build_mini_endomotion(root, image_size)
        done.touch()
    return root


def load_dataset(root: Path, cfg: EndoWAMConfig):
    """The dataset as lerobot-train loads it for this policy config (delta timestamps included)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/mini_endomotion", root=root)
    return LeRobotDataset(
        "local/mini_endomotion",
        root=root,
        delta_timestamps=resolve_delta_timestamps(cfg, meta),
        video_backend="pyav",
    )


def env_features(image_size: int) -> tuple[dict, dict]:
    inputs = {
        schema.IMAGE: PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size)),
        schema.STATE: PolicyFeature(type=FeatureType.STATE, shape=(3,)),
    }
    return inputs, {schema.ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(3,))}


def small_config(image_size: int = 64, **kw) -> EndoWAMConfig:
    """A small-preset config with the features set (as make_policy would), ready for EndoWAMPolicy."""
    inputs, outputs = env_features(image_size)
    return EndoWAMConfig(
        device="cpu", image_size=image_size, input_features=inputs, output_features=outputs, **kw
    )


def save_tiny_endowam(out: Path, image_size: int = 64, **kw) -> Path:
    """A random-weight small EndoWAM saved as lerobot-train saves it: weights, config, processors."""
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy

    cfg = small_config(image_size, **kw)
    EndoWAMPolicy(cfg).save_pretrained(out)
    for processor in make_pre_post_processors(cfg):
        processor.save_pretrained(out)
    return out


def batch_from(dataset, indices, preprocessor=None) -> dict:
    """Collate dataset items like LeRobot's DataLoader (default collate) and preprocess them."""
    items = [dataset[int(i)] for i in indices]
    batch = torch.utils.data.default_collate(items)
    return preprocessor(batch) if preprocessor is not None else batch


def run_cli(*args: str, timeout: int = 600, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BIN / args[0]), *args[1:]],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=CLI_ENV,
        cwd=cwd or "/tmp",
    )


class FakeHub:
    """huggingface_hub.HfApi stand-in: repos are folders under `root` (nothing leaves the machine)."""

    def __init__(self, root: Path):
        self.root = root

    def __call__(self, *args, **kwargs):  # HfApi(token=...) -> this
        return self

    def create_repo(self, repo_id: str, **kwargs):
        from types import SimpleNamespace

        (self.root / repo_id).mkdir(parents=True, exist_ok=True)
        return SimpleNamespace(repo_id=repo_id)

    def upload_folder(self, *, repo_id: str, folder_path, allow_patterns=None, **kwargs):
        import fnmatch
        import shutil
        from types import SimpleNamespace

        for f in Path(folder_path).rglob("*"):
            if f.is_file() and (
                allow_patterns is None or any(fnmatch.fnmatch(f.name, p) for p in allow_patterns)
            ):
                dest = self.root / repo_id / f.relative_to(folder_path)
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(f, dest)
        return SimpleNamespace(
            repo_url=SimpleNamespace(url=f"https://huggingface.co/{repo_id}"),
            oid="0" * 40,
            commit_url=f"https://huggingface.co/{repo_id}/commit/0",
        )

    def create_branch(self, *, repo_id: str, branch: str, **kwargs):
        self.branches = [*getattr(self, "branches", []), (repo_id, branch)]

    def create_tag(self, repo_id: str, *, tag: str, **kwargs):
        self.tags = [*getattr(self, "tags", []), (repo_id, tag)]

    def delete_tag(self, repo_id: str, *, tag: str, **kwargs):
        self.deleted_tags = [*getattr(self, "deleted_tags", []), (repo_id, tag)]


def save_biased_probe(path: Path, bins, image_size: int = 64, n_bins: int = 5) -> Path:
    """A pixel probe whose head always picks `bins` (insertion, roll, bending), saved at `path`
    (pixel_probe.save_probe): a controller whose commands a test knows in advance."""
    from lerobot_endowam.analysis.pixel_probe import PixelProbeNet, save_probe

    net = PixelProbeNet(image_size, torch.zeros(3), torch.ones(3), n_bins)
    with torch.no_grad():
        net.head[-1].weight.zero_()
        bias = torch.full((3, n_bins), -10.0)
        bias[range(3), list(bins)] = 10.0
        net.head[-1].bias.copy_(bias.flatten())
    save_probe(net, path)
    return path
