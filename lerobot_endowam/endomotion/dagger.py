"""On-policy data for DAgger: a trained policy drives the recording, the labelling rule labels it.

Behaviour cloning only sees the states the expert visits; a policy that drifts (toward a wall, past
a target) meets states it never saw labelled. DAgger (Ross et al., 2011) rolls the policy out,
labels the frames it visited with the teacher, aggregates them with the data so far and retrains.
Here the teacher is the same camera-side annotator + labelling rule that labels the expert's
recordings (episodes.py), so aggregated data has one labelling; the privileged expert only takes
over a step with probability beta (rollouts.record), which keeps episodes going long enough to
visit the later phases.

`endowam-build-dataset --driver-policy CKPT --driver-beta B --base-dataset ROOT` builds it: the
policy's rollouts (kept whatever their outcome: a failure is what DAgger learns from), annotated
and roll-augmented like the expert's, merged after the base dataset into one new dataset.
CKPT is a LeRobot `pretrained_model` folder (PolicyDriver) or a file saved by `endowam-pixel-probe
--save-net` (a frame CNN, pixel_probe.ProbeDriver): a cheap learner to try an aggregation schedule on
before spending a policy's training time on it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .fingerprint import file_digest


def is_probe(path: str | Path) -> bool:
    """A driver given as one file is a saved pixel probe; a folder is a LeRobot pretrained_model."""
    return Path(path).is_file()


def check_driver(path: str | Path, image_size: int, options: tuple[str, ...] = ()) -> None:
    """Refuse a driver that cannot drive this build, or `options` its config refuses, before any
    rollout. Raises ValueError."""
    if is_probe(path):
        if options:
            raise ValueError(f"{path} is a pixel probe, which has no policy config for the options {list(options)}")
        from ..benchmark.pixel_probe import load_probe, require_current_frame

        net = load_probe(path)
        if net.image_size != image_size:
            raise ValueError(f"the probe {path} reads {net.image_size} px frames, the build renders {image_size}; "
                             f"build with --image-size {net.image_size}")  # fmt: skip
        require_current_frame(net)
        return
    from ..benchmark.policy_speed import checkpoint_dir, load_saved_policy

    try:
        checkpoint_dir(path)
    except FileNotFoundError as e:
        raise ValueError(str(e)) from None
    if options:
        # Loaded once here, as the driver will be: LeRobot's parser checks the options, and an option
        # the weights do not fit (another image_size, n_bins, ...) fails now, not in the first slot.
        try:
            load_saved_policy(path, "cpu", options)
        except RuntimeError as e:
            raise ValueError(f"the options {list(options)} do not fit {path}'s weights: {e}") from None


def driver_digest(path: str | Path) -> str:
    """The driver's weights (not where they lie): what the on-policy data depends on."""
    return file_digest(Path(path) if is_probe(path) else Path(path) / "model.safetensors")


def load_driver(path: str | Path, task: str, options: tuple[str, ...] = ()):
    """The `rollouts.Driver` saved at `path` for procedure `task` (a probe is told its procedure; a
    policy reads the env's instruction), a policy's config with `options` (`check_driver`)."""
    if is_probe(path):
        from ..benchmark.pixel_probe import ProbeDriver, load_probe

        return ProbeDriver(load_probe(path), task)
    return PolicyDriver(path, options=options)


def env_batch(obs: dict, task: str) -> dict:
    """One env observation as lerobot-eval hands it to a policy's pre-processor: the registered env's
    layout (config.NestPixels: one named camera), `preprocess_observation`, a batch of one, the
    instruction as `task`."""
    from lerobot.envs.utils import preprocess_observation

    from lerobot_env_endoscope.config import CAMERA

    batch = preprocess_observation({"pixels": {CAMERA: obs["pixels"][None]}, "agent_pos": obs["agent_pos"][None]})
    batch["task"] = [task]
    return batch


class PolicyDriver:
    """A saved LeRobot policy (EndoWAM or any other) as a `rollouts.Driver`, fed exactly as
    lerobot-eval feeds it: the vector env's observation layout, `preprocess_observation`, the task
    string, the checkpoint's own pre- and post-processors, `select_action`."""

    def __init__(self, path: str | Path, device: str = "cpu", options: tuple[str, ...] = ()) -> None:
        import torch

        from ..benchmark.policy_speed import load_saved_policy

        self.policy, self.pre, self.post = load_saved_policy(path, device, options)
        self._torch = torch

    def reset(self) -> None:
        self.policy.reset()

    def __call__(self, obs: dict, task: str) -> np.ndarray:
        with self._torch.inference_mode():
            action = self.post(self.policy.select_action(self.pre(env_batch(obs, task))))
        return np.asarray(action[0].cpu().numpy(), dtype=np.float64)
