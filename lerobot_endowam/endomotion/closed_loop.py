"""The labelling rule as a controller: annotator + rule on the live frames drive the env.

This checks the labels: if the commands the labels encode do not reach the target in closed
loop, a policy that imitates them cannot either. Nothing privileged is read: each step renders
what the annotator sees (frame segmentation and depth), annotates it (detector noise included),
and executes the rule's command (continuous, or its bins mapped back with steering.from_bins,
as a discrete policy such as EndoWAM executes them). `endowam-analyze rule_closed_loop --detector`
steers on a pixel detector's detections of the RGB frame instead (`Annotator.update_detections`).

    endowam-analyze rule_closed_loop --episodes 32 --seed 1000 [--bins N] [--continuous]

The default seeds are the evaluation protocol's (1000...), with its roll offsets: the rule must
also work for viewpoints the 8 augmentation angles never show.
"""

from __future__ import annotations

import collections
from collections.abc import Callable

import numpy as np

from lerobot_env_endoscope.env import OUTCOMES, EndoscopeEnv
from lerobot_env_endoscope.steering import from_bins, to_bins

from .annotate import Annotator, AnnotatorConfig, FrameAnnotation, procedure_args
from .labels import LabelRule, command


class LiveRule:
    """The annotator + labelling rule on an env's live frames: each call annotates the frame the env
    shows now and returns the rule's continuous command for it (the label EndoMotion would give it).
    One per episode (the annotator tracks across frames); its detector noise is seeded by the
    episode's seed. It drives here (run_episode) and observes a policy's rollout in
    analysis/onpolicy.py."""

    def __init__(
        self,
        env: EndoscopeEnv,
        seed: int,
        rule: LabelRule | None = None,
        config: AnnotatorConfig = AnnotatorConfig(),
    ) -> None:
        self.env = env
        self.rule = rule or LabelRule.for_task(env.task)
        self.annotator = Annotator(
            env.image_size, np.random.default_rng([seed, 0xC105]), config, **procedure_args(env.task)
        )
        self.last = None  # the last frame's annotation (kind, box, detected, ...)

    def __call__(self, obs: dict) -> np.ndarray:
        self.last = self.annotator.update(*self.env.scene.render_annotations())
        return annotated_command(self.last, obs, self.rule)

    def episode_extras(self) -> dict:
        """What a variant of the rule adds to run_episode's result (none here)."""
        return {}


def annotated_command(a: FrameAnnotation, obs: dict, rule: LabelRule) -> np.ndarray:
    """The rule's continuous command for one frame's annotation, at the scope's current bending
    (the env's observation `agent_pos[2]`)."""
    return command(a.kind, a.obb, a.depth_mm, a.near_mm, a.tracked, float(obs["agent_pos"][2]), rule)


def run_episode(
    env: EndoscopeEnv,
    seed: int,
    rule: LabelRule | None = None,
    discrete: bool = False,
    config: AnnotatorConfig = AnnotatorConfig(),
    live_rule: Callable[..., LiveRule] = LiveRule,
) -> dict:
    """One episode driven by `live_rule(env, seed, rule, config)` (a LiveRule, or a variant of it such
    as analysis.rule_closed_loop.MapRule)."""
    obs, info = env.reset(seed=seed)
    live = live_rule(env, seed, rule, config)
    rule = live.rule
    detected = searched = lost = coasting = 0
    while True:
        cmd = live(obs)
        detected += live.last.detected
        searched += live.last.kind == "search"
        lost += not live.last.tracked  # no live track: the rule has nothing to steer by
        coasting += live.last.tracked and not live.last.detected  # a track carried without a detection
        if discrete:
            cmd = from_bins(to_bins(cmd, rule.n_bins), rule.n_bins)
        obs, _, term, trunc, info = env.step(cmd)
        if term or trunc:
            break
    return {
        "seed": seed,
        "outcome": info["outcome"],
        "phase": info["phase"],
        "steps": env.steps,
        "detection_rate": detected / env.steps,
        "search_steps": searched,
        "lost_steps": lost,
        "coasting_steps": coasting,
        **live.episode_extras(),
    }


def evaluate(
    task: str,
    seeds: list[int],
    n_bins: int | None = None,
    discrete: bool = False,
    image_size: int = 128,
    config: AnnotatorConfig = AnnotatorConfig(),
    rule_options: dict | None = None,
    live_rule: Callable[..., LiveRule] = LiveRule,
    progress: bool = False,
    shift: str | None = None,
    viewpoint: str = "random",
) -> dict:
    """The rule (`rule_options`: LabelRule fields beyond its bins, e.g. roll_gain) driving `seeds`
    (through `live_rule`, see run_episode) in the env with `shift` and `viewpoint` (EndoscopeEnv's)."""
    rule = LabelRule.for_task(task, n_bins, **(rule_options or {}))
    env = EndoscopeEnv(task, image_size=image_size, shift=shift, viewpoint=viewpoint)
    if progress:
        from tqdm import tqdm

        seeds = tqdm(seeds, desc=task, unit="episode")
    try:
        results = [run_episode(env, s, rule, discrete, config, live_rule) for s in seeds]
    finally:
        env.close()
    counts = collections.Counter(r["outcome"] for r in results)
    errors = [e for r in results for e in r.get("centre_errors", [])]
    extra = (
        {}
        if not errors
        else {
            "centre_error_median": float(np.median(errors)),
            "centre_error_p90": float(np.percentile(errors, 90)),
            "centre_error_frames": len(errors),
        }
    )
    return {
        "task": task,
        **({"shift": shift} if shift else {}),
        **({"viewpoint": viewpoint} if viewpoint != "random" else {}),
        "episodes": len(results),
        "discrete": discrete,
        "bins": rule.n_bins,
        "rule_options": dict(rule_options or {}),
        "success_rate": counts["success"] / len(results),
        "outcomes": {k: counts.get(k, 0) for k in OUTCOMES if k != "running"},
        "failures": [(r["seed"], r["outcome"], r["phase"]) for r in results if r["outcome"] != "success"],
        "detection_rate": float(np.mean([r["detection_rate"] for r in results])),
        "mean_steps": float(np.mean([r["steps"] for r in results])),
        "lost_rate": float(np.mean([r["lost_steps"] / r["steps"] for r in results])),
        "coasting_rate": float(np.mean([r["coasting_steps"] / r["steps"] for r in results])),
        "episodes_searched": sum(r["search_steps"] > 0 for r in results),
        **extra,
    }
