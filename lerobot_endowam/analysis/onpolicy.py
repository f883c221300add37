"""Why a policy misses its target: its own rollouts, each visited frame labelled by the annotator + rule.

Offline accuracy (learning_curve.py) is computed on the states the expert visits; in closed loop a
policy visits its own. This report drives the env with a saved policy on development seeds, fed
exactly as lerobot-eval feeds it (policies.loading.PolicyDriver), and labels every frame it visits with the
camera-side annotator + rule that labels EndoMotion (closed_loop.LiveRule, observing only). It says:

- per procedure and phase, per axis: how often the policy's bin is the rule's (`exact`), at most one
  bin off (`within_one`), or on the other side of hold (`opposite`: a roll or a bend the wrong way,
  a retraction where the rule advances);
- per episode: the outcome and the closest approach to the target, read from the env's success
  geometry (`EndoscopeEnv.target_geometry`): the distance to its surface and its image offset at the
  closest step, the steps spent within the env's reach distance, and within it while centred.

An episode with `steps_reached` 0 never got near; one with steps reached and few `steps_centred`
got near without centring the target; `Rules.hold_steps` consecutive centred steps in sight are a
success (`longest_centred_run` counts the recorded frames, which stop before the step that ends the
episode, and ignores the line of sight).

    endowam-analyze onpolicy --checkpoint DIR --out results/analysis/onpolicy/NAME.json [--episodes 8] \
        [--seed 3000] [--oracle-axes roll]

DIR is a pretrained_model folder, or a frame CNN saved by `endowam-analyze pixel_probe --save-net`.
The evaluation protocol's seeds 1000-1999 are refused. Writes <out>.json and <out>.md.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from lerobot_endowam.cli.args import add_rule_options, image_size, positive_int, rule_options
from lerobot_env_endoscope.env import OUTCOMES, PHASES, EndoscopeEnv
from lerobot_env_endoscope.procedures import PROCEDURES
from lerobot_env_endoscope.steering import AXES, from_bins, to_bins

from ..benchmark.learning_curve import DEV_SEED
from ..endomotion.annotate import AnnotatorConfig
from ..endomotion.closed_loop import LiveRule
from ..endomotion.labels import LabelRule

Act = Callable[[dict, str], np.ndarray]  # (observation, task description) -> command in [-1, 1]^3


@dataclass
class Rollout:
    """One episode driven by a policy; arrays are per step (the frame before each command)."""

    task: str
    seed: int
    outcome: str
    phases: np.ndarray  # (T,) index into env.PHASES
    rule_bins: np.ndarray  # (T, 3) the rule's bins for the frame
    policy_bins: np.ndarray  # (T, 3) the bins of the command the policy executed
    distance_mm: np.ndarray  # (T,) tip to the target's surface
    offset: np.ndarray  # (T,) the target's normalised image offset (0 when it is behind the camera)
    in_view: np.ndarray  # (T,) bool, the target in the field of view
    approach: dict  # closest_approach() under the env's Rules


def rollout(
    env: EndoscopeEnv,
    seed: int,
    act: Act,
    n_bins: int,
    config: AnnotatorConfig = AnnotatorConfig(),
    oracle_axes: tuple[str, ...] = (),
    rule_options: dict | None = None,
) -> Rollout:
    """Drive one episode with `act` (its `reset()` first, if it has one), labelling each frame it
    sees with the rule (`n_bins` per axis; `rule_options`: LabelRule fields beyond the bins, those a
    policy's labels were built with). On `oracle_axes` the env executes the rule's bins instead of
    the policy's (the policy's own are still recorded): which axis's errors cost the episodes."""
    oracle = check_oracle_axes(oracle_axes)
    if hasattr(act, "reset"):
        act.reset()
    obs, info = env.reset(seed=seed)
    live = LiveRule(env, seed, LabelRule.for_task(env.task, n_bins, **(rule_options or {})), config)
    phases, rule_bins, policy_bins, dist, offset, in_view = [], [], [], [], [], []
    while True:
        phases.append(PHASES.index(info["phase"]))
        rule_bins.append(to_bins(live(obs), n_bins))
        d, o, v = env.target_geometry()
        dist.append(d)
        offset.append(o)
        in_view.append(v)
        cmd = np.asarray(act(obs, env.task_description), dtype=np.float64)
        if cmd.shape != (3,) or not np.isfinite(cmd).all():
            raise ValueError(
                f"the policy returned {cmd!r}; expected 3 finite numbers (insertion, roll, bending)"
            )
        policy_bins.append(to_bins(np.clip(cmd, -1.0, 1.0), n_bins))
        cmd[oracle] = from_bins(rule_bins[-1], n_bins)[oracle]
        obs, _, term, trunc, info = env.step(cmd.astype(np.float32))
        if term or trunc:
            break
    dist, offset, in_view = np.asarray(dist), np.asarray(offset), np.asarray(in_view)
    return Rollout(
        env.task,
        seed,
        info["outcome"],
        np.asarray(phases),
        np.stack(rule_bins),
        np.stack(policy_bins),
        dist,
        offset,
        in_view,
        closest_approach(dist, offset, in_view, env.rules),
    )


def check_oracle_axes(axes: tuple[str, ...]) -> list[int]:
    """The indices of the axes the rule drives (each named once, from AXES)."""
    unknown = sorted(set(axes) - set(AXES))
    if unknown or len(set(axes)) != len(axes):
        raise ValueError(f"oracle axes {list(axes)}: name each of {list(AXES)} at most once")
    return [AXES.index(a) for a in axes]


def agreement(rule_bins: np.ndarray, policy_bins: np.ndarray, n_bins: int) -> dict:
    """Per axis share of steps whose policy bin is the rule's, at most one bin off, or on the other
    side of the hold bin (the middle one; with an even `n_bins` there is none and `opposite` compares
    the halves)."""
    mid = (n_bins - 1) / 2
    r, p = rule_bins - mid, policy_bins - mid
    out = {"frames": int(len(rule_bins))}
    for i, axis in enumerate(AXES):
        out[axis] = {
            "exact": float(np.mean(r[:, i] == p[:, i])) if len(r) else None,
            "within_one": float(np.mean(np.abs(r[:, i] - p[:, i]) <= 1)) if len(r) else None,
            "opposite": float(np.mean(r[:, i] * p[:, i] < 0)) if len(r) else None,
        }
    return out


def confusion(rule_bins: np.ndarray, policy_bins: np.ndarray, n_bins: int) -> dict:
    """Per axis the (n_bins, n_bins) counts of steps, row = the rule's bin, column = the policy's:
    which way a policy errs (e.g. holds where the rule bends, or bends the other way)."""
    for name, b in (("rule", rule_bins), ("policy", policy_bins)):
        if len(b) and (b.min() < 0 or b.max() >= n_bins):
            raise ValueError(f"{name} bins outside 0..{n_bins - 1}: {np.unique(b).tolist()}")
    out = {}
    for i, axis in enumerate(AXES):
        m = np.zeros((n_bins, n_bins), dtype=np.int64)
        np.add.at(m, (rule_bins[:, i].astype(np.int64), policy_bins[:, i].astype(np.int64)), 1)
        out[axis] = m.tolist()
    return out


def closest_approach(distance_mm: np.ndarray, offset: np.ndarray, in_view: np.ndarray, rules) -> dict:
    """An episode's closest step to the target and its steps near it (`rules`: the env's Rules)."""
    k = int(np.argmin(distance_mm))
    reached = distance_mm < rules.reach_distance
    centred = reached & in_view & (offset < rules.centred_radius)  # behind the camera the offset reads 0
    run = longest = 0
    for c in centred:
        run = run + 1 if c else 0
        longest = max(longest, run)
    return {
        "closest_mm": round(float(distance_mm[k]), 2),
        "offset_at_closest": round(float(offset[k]), 3)
        if in_view[k]
        else None,  # None: out of the field of view
        "in_view_at_closest": bool(in_view[k]),
        "steps_reached": int(reached.sum()),
        "steps_centred": int(centred.sum()),
        "longest_centred_run": longest,
    }


def summarize(rollouts: list[Rollout], n_bins: int) -> dict:
    """Per procedure: outcomes, agreement per phase and over all steps, each episode's closest approach."""
    by_task: dict[str, list[Rollout]] = collections.defaultdict(list)
    for r in rollouts:
        by_task[r.task].append(r)
    out = {}
    for task, rs in by_task.items():
        rule = np.concatenate([r.rule_bins for r in rs])
        pol = np.concatenate([r.policy_bins for r in rs])
        ph = np.concatenate([r.phases for r in rs])
        counts = collections.Counter(r.outcome for r in rs)
        out[task] = {
            "episodes": len(rs),
            "success_rate": counts["success"] / len(rs),
            "outcomes": {k: counts.get(k, 0) for k in OUTCOMES if k != "running"},
            "agreement": agreement(rule, pol, n_bins),
            "agreement_by_phase": {
                name: agreement(rule[ph == i], pol[ph == i], n_bins)
                for i, name in enumerate(PHASES)
                if (ph == i).any()
            },
            "confusion_by_phase": {
                name: confusion(rule[ph == i], pol[ph == i], n_bins)
                for i, name in enumerate(PHASES)
                if (ph == i).any()
            },
            "episodes_detail": [
                {
                    "seed": r.seed,
                    "outcome": r.outcome,
                    "final_phase": PHASES[int(r.phases[-1])],
                    "steps": len(r.phases),
                    **r.approach,
                }
                for r in rs
            ],
        }
    return out


def markdown(report: dict) -> str:
    """The report as two tables: agreement per procedure and phase, and the near misses."""
    oracle = report.get("oracle_axes") or []
    lines = [
        f"{report['checkpoint']}, seeds {report['seeds'][0]}-{report['seeds'][1]}"
        + (f", the rule driving {' + '.join(oracle)}" if oracle else "")
        + ": success "
        + ", ".join(
            f"{task} {t['outcomes']['success']}/{t['episodes']}" for task, t in report["per_task"].items()
        ),
        "",
        "| procedure | phase | frames | exact ins/roll/bend | opposite ins/roll/bend |",
        "|---|---|---:|---|---|",
    ]
    for task, t in report["per_task"].items():
        for phase, a in t["agreement_by_phase"].items():
            lines.append(
                f"| {task} | {phase} | {a['frames']} | "
                + "/".join(f"{a[x]['exact']:.2f}" for x in AXES)
                + " | "
                + "/".join(f"{a[x]['opposite']:.2f}" for x in AXES)
                + " |"
            )
    lines += [
        "",
        "| procedure | seed | outcome | final phase | closest mm | offset there | steps reached | centred "
        "| longest centred run |",
        "|---|---:|---|---|---:|---:|---:|---:|---:|",
    ]
    for task, t in report["per_task"].items():
        for e in t["episodes_detail"]:
            lines.append(
                f"| {task} | {e['seed']} | {e['outcome']} | {e['final_phase']} | {e['closest_mm']} | "
                f"{'out of view' if e['offset_at_closest'] is None else e['offset_at_closest']} | {e['steps_reached']} | {e['steps_centred']} | "
                f"{e['longest_centred_run']} |"
            )
    if not any(t.get("confusion_by_phase") for t in report["per_task"].values()):
        return "\n".join(lines) + "\n"  # a report from before the confusion was recorded
    n_bins = report["bins"]
    lines += [
        "",
        "Bending, the rule's bin (rows) against the policy's (columns), steps per phase:",
        "",
        "| procedure | phase | rule bin | " + " | ".join(f"policy {b}" for b in range(n_bins)) + " |",
        "|---|---|---:|" + "---:|" * n_bins,
    ]
    for task, t in report["per_task"].items():
        for phase, c in t.get("confusion_by_phase", {}).items():
            for b, row in enumerate(c["bending"]):
                lines.append(f"| {task} | {phase} | {b} | " + " | ".join(str(x) for x in row) + " |")
    return "\n".join(lines) + "\n"


def check_dev_seeds(seed: int, episodes: int) -> None:
    if seed < 2000 and seed + episodes > 1000:
        raise ValueError(
            f"seeds {seed}..{seed + episodes - 1} overlap the evaluation protocol's 1000-1999; "
            f"diagnose on development seeds ({DEV_SEED}+) so that no choice reads the protocol"
        )


def check_run(seed: int, episodes: int, oracle_axes: tuple[str, ...], rule_options: dict | None) -> None:
    """A report's seeds, oracle axes and rule options, refused before any work. Raises ValueError."""
    check_dev_seeds(seed, episodes)
    check_oracle_axes(oracle_axes)
    LabelRule(**(rule_options or {}))


def report(
    checkpoint: Path,
    tasks: tuple[str, ...] = PROCEDURES,
    episodes: int = 8,
    seed: int = DEV_SEED,
    config: AnnotatorConfig = AnnotatorConfig(),
    image_size: int = 128,
    max_episode_steps: int | None = None,
    progress: bool = True,
    oracle_axes: tuple[str, ...] = (),
    rule_options: dict | None = None,
) -> dict:
    """Roll the saved policy at `checkpoint` (a pretrained_model folder, or a frame CNN saved by
    endowam-analyze pixel_probe --save-net) out on `episodes` seeds per procedure from `seed`
    (`max_episode_steps`: cut each episode short there, a timeout; None: the procedure's limit;
    `oracle_axes`: the rule drives those axes; `rule_options`: the rule's; see `rollout`)."""
    from ..policies.loading import PolicyDriver
    from .pixel_probe import ProbeDriver, is_probe_file, load_probe

    check_run(seed, episodes, oracle_axes, rule_options)  # before any weights are loaded
    if is_probe_file(checkpoint):
        net = load_probe(checkpoint)
        return drive(
            lambda task: ProbeDriver(net, task),
            str(checkpoint),
            net.n_bins,
            tasks,
            episodes,
            seed,
            config,
            image_size,
            max_episode_steps,
            progress,
            oracle_axes,
            rule_options,
        )
    driver = PolicyDriver(checkpoint)
    n_bins = int(
        getattr(driver.policy.config, "n_bins", LabelRule.n_bins)
    )  # a continuous policy: the rule's bins
    return drive(
        lambda task: driver,
        str(checkpoint),
        n_bins,
        tasks,
        episodes,
        seed,
        config,
        image_size,
        max_episode_steps,
        progress,
        oracle_axes,
        rule_options,
    )


def drive(
    make_act: Callable[[str], Act],
    name: str,
    n_bins: int,
    tasks: tuple[str, ...] = PROCEDURES,
    episodes: int = 8,
    seed: int = DEV_SEED,
    config: AnnotatorConfig = AnnotatorConfig(),
    image_size: int = 128,
    max_episode_steps: int | None = None,
    progress: bool = True,
    oracle_axes: tuple[str, ...] = (),
    rule_options: dict | None = None,
) -> dict:
    """The report of any controller: `make_act(task)` gives the one that drives that procedure."""
    from tqdm import tqdm

    check_run(seed, episodes, oracle_axes, rule_options)  # before any env is made
    unknown = sorted(set(tasks) - set(PROCEDURES))
    if unknown:
        raise ValueError(f"unknown procedures {unknown}; choose from {list(PROCEDURES)}")
    rollouts = []
    with tqdm(total=episodes * len(tasks), desc="on-policy rollouts", disable=not progress) as bar:
        for task in tasks:
            env = EndoscopeEnv(task, image_size=image_size, max_episode_steps=max_episode_steps)
            act = make_act(task)
            if hasattr(act, "attach"):  # a diagnostic controller that also reads the env (perception_probe)
                act.attach(env)
            try:
                for s in range(seed, seed + episodes):
                    rollouts.append(rollout(env, s, act, n_bins, config, oracle_axes, rule_options))
                    bar.update()
            finally:
                env.close()
    return {
        "checkpoint": name,
        "seeds": [seed, seed + episodes - 1],
        "bins": n_bins,
        "oracle_axes": list(oracle_axes),
        "rule_options": dict(rule_options or {}),
        "max_episode_steps": max_episode_steps,
        "per_task": summarize(rollouts, n_bins),
    }


def write(rep: dict, out: Path) -> None:
    """`out` (JSON) and the same name with .md (the tables)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(rep, indent=1) + "\n")
    out.with_suffix(".md").write_text(markdown(rep))


def main(argv: list[str] | None = None) -> int:
    from lerobot_endowam.endomotion.annotate import DETECTOR_NOISE
    from lerobot_env_endoscope.procedures import PROCEDURES
    from lerobot_env_endoscope.steering import AXES

    p = argparse.ArgumentParser(
        prog="endowam-analyze onpolicy",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--checkpoint",
        type=Path,
        required=True,
        help="a pretrained_model folder (config + model.safetensors) or a saved pixel probe file",
    )
    p.add_argument("--out", type=Path, required=True, help="writes <out> (JSON) and <out> with .md (tables)")
    p.add_argument("--tasks", nargs="+", default=list(PROCEDURES), choices=PROCEDURES, metavar="TASK")
    p.add_argument("--episodes", type=positive_int, default=8, help="rollouts per procedure")
    p.add_argument("--seed", type=int, default=3000, help="first development seed (3000+)")
    p.add_argument(
        "--detector-noise",
        choices=sorted(DETECTOR_NOISE),
        default="realistic",
        help="the observing annotator's detector errors (default realistic, as endowam-analyze rule_closed_loop)",
    )
    p.add_argument(
        "--image-size", type=image_size, default=128, help="the env's render size (the registered env's 128)"
    )
    p.add_argument(
        "--max-episode-steps",
        type=positive_int,
        default=None,
        help="cut each episode short (a timeout) for a quick look; default the procedure's limit",
    )
    p.add_argument(
        "--oracle-axes",
        nargs="+",
        default=[],
        choices=AXES,
        metavar="AXIS",
        help="the rule drives these axes instead of the policy (insertion, roll, bending): which "
        "axis's errors cost the episodes; the policy's own bins are still the ones compared",
    )
    add_rule_options(
        p
    )  # the rule that observes (and drives --oracle-axes): the one the policy's labels came from
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    options = rule_options(p, args)
    if args.out.suffix != ".json":
        p.error(f"--out must name a .json file, got {args.out}")
    if not (args.checkpoint.is_file() or (args.checkpoint / "model.safetensors").is_file()):
        p.error(
            f"--checkpoint {args.checkpoint} holds no model.safetensors (a pretrained_model folder) "
            "and is no file (a frame CNN saved by endowam-analyze pixel_probe --save-net)"
        )
    from lerobot_endowam.endomotion.annotate import annotator_config

    try:
        check_dev_seeds(args.seed, args.episodes)
    except ValueError as e:
        p.error(str(e))
    # The report names the checkpoint as given, relative to here when it lies below (no machine paths).
    ckpt = Path(os.path.relpath(args.checkpoint)) if args.checkpoint.is_absolute() else args.checkpoint
    try:
        rep = report(
            ckpt,
            tuple(args.tasks),
            args.episodes,
            args.seed,
            annotator_config(args.detector_noise),
            args.image_size,
            args.max_episode_steps,
            progress=not args.no_progress,
            oracle_axes=tuple(args.oracle_axes),
            rule_options=options,
        )
    except ValueError as e:  # a file that is no saved probe, or one of another image size
        p.error(str(e))
    rep["detector_noise"] = args.detector_noise
    write(rep, args.out)
    print(markdown(rep), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
