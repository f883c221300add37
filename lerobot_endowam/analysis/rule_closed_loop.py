"""Is an EndoWAM checkpoint's region map precise enough to steer by? (`endowam-rule-closed-loop --map-policy`)

The labelling rule drives the env as in `endomotion.closed_loop`, with one change: wherever the
annotator steers to a region (the lumen, the instructed branch, the target), the region's centre
comes from the checkpoint's region map on the live frame (`grounding.map_centre`, the peak blob's
centre) instead of the annotation. Everything else the rule reads stays the annotator's (which
region, its size and distance, the track, the nearest wall), so the success rate says what the
map's localisation costs a controller that is the rule itself: if the rule cannot steer on the
map, no action expert that reads it can; if it can, what is missing is the expert's imitation of
the rule. The map also says which region it found: where it marks a look-alike, the centre is the
look-alike's, as it would be for the expert.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_endowam.endomotion.annotate import AnnotatorConfig
from lerobot_endowam.endomotion.closed_loop import LiveRule, annotated_command
from lerobot_endowam.endomotion.labels import LabelRule
from lerobot_env_endoscope.env import EndoscopeEnv

STEERED_KINDS = ("lumen", "target", "branch")  # the kinds whose command steers to the box's centre


def load_map_policy(path: str | Path) -> tuple[Any, Any]:
    """(EndoWAM policy in eval mode, its pre-processor) of a checkpoint with a region map head."""
    from .policy_speed import load_saved_policy

    policy, pre, _ = load_saved_policy(path)
    if getattr(policy.model, "region_map_head", None) is None:
        raise ValueError(f"{path} has no region map (an EndoWAM trained with lambda_region_map > 0 has one); "
                         "--map-policy needs one")
    return policy, pre


class MapCentre:
    """The checkpoint's region-map centre (x, y in image fractions) on one env observation, fed as
    lerobot-eval feeds it (`dagger.env_batch`, then the checkpoint's pre-processor)."""

    def __init__(self, policy: Any, pre: Any) -> None:
        self.policy, self.pre = policy, pre

    def __call__(self, obs: dict, task: str) -> np.ndarray:
        import torch

        from lerobot_endowam.endomotion.dagger import env_batch
        from lerobot_endowam.policies.endowam.grounding import map_centre

        with torch.inference_mode():
            feats, _ = self.policy.features(self.pre(env_batch(obs, task)))
            with self.policy.precision():
                logits = self.policy.model.region_map_head.predict(feats).float()
        return map_centre(logits)[0].numpy().astype(np.float64)


class MapRule(LiveRule):
    """`LiveRule` steering to the region map's centre (module docstring). `errors` collects, on every
    frame where the annotator detected the region it steers to, the distance from the map's centre
    to the annotated one in view radii (the learning curve's `map_err`)."""

    def __init__(self, env: EndoscopeEnv, seed: int, rule: LabelRule | None = None,
                 config: AnnotatorConfig = AnnotatorConfig(), *, centre: MapCentre) -> None:
        super().__init__(env, seed, rule, config)
        self.centre = centre
        self.errors: list[float] = []

    def __call__(self, obs: dict) -> np.ndarray:
        self.last = a = self.annotator.update(*self.env.scene.render_annotations())
        if a.tracked and a.kind in STEERED_KINDS:
            c = self.centre(obs, self.env.task_description)
            if a.detected:
                self.errors.append(float(2.0 * np.linalg.norm(c - a.obb[:2])))
            a = dataclasses.replace(a, obb=np.concatenate([c, a.obb[2:]]).astype(a.obb.dtype))
        return annotated_command(a, obs, self.rule)

    def episode_extras(self) -> dict:
        return {"centre_errors": self.errors}
