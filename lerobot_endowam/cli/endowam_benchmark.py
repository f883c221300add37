"""`endowam-benchmark`: the paper's comparison in simulation, with LeRobot's own train and eval CLIs.

    endowam-benchmark --quick                  # the whole chain at toy size
    endowam-benchmark --profile cpu            # every policy a CPU can train, 300 steps x 16
    endowam-benchmark --profile full --device cuda   # the matched protocol of configs/README.md

For every policy the machine can run (see `lerobot_endowam.benchmark.catalog`): build EndoMotion
(8-roll and, for the ablation, 1-roll) with endowam-build-dataset, train with `lerobot-train
--config_path=configs/<policy>.json`, evaluate with `lerobot-eval` under the viewpoint protocol
(seeds 1000.., all procedures in one call, `--env.outcome_log` for the failure breakdown), the
zero-shot shifts, the privileged expert as a reference, then Table 4 (parameters, control
frequency) and the attention overlays in this process. Writes into --output-dir:
benchmark.json (table1..table4, meta with seeds, steps, dataset and every command), tables.md,
table1.png, attention.png, videos/. Rerun the same command to resume: finished jobs are skipped,
trainings continue from their last checkpoint. The last stdout line is one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import shutil
import sys
import time
from pathlib import Path

from .args import policy_option, positive_int


def _args(argv: list[str] | None) -> argparse.Namespace:
    from lerobot_endowam.benchmark.catalog import BY_NAME, PROFILES

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="same as --profile quick")
    p.add_argument("--profile", choices=sorted(PROFILES), default=None, help="run size (default cpu)")
    p.add_argument("--policies", nargs="+", metavar="NAME", help=f"subset of: {' '.join(BY_NAME)}")
    p.add_argument("--output-dir", type=Path, help="results folder (default results/ or results/quick/)")
    p.add_argument(
        "--work-dir",
        type=Path,
        help="datasets, checkpoints, eval folders, logs (default outputs/benchmark/<profile>)",
    )
    p.add_argument("--device", default=None, help="cpu | cuda (default: cuda when available)")
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=2,
        help="subprocesses at a time, >= 1 (CPU threads are split among them)",
    )
    p.add_argument("--dataset-root", type=Path, help="an EndoMotion build to use instead of building one")
    p.add_argument("--dataset-repo-id", default=None, help="its repo id (with --dataset-root)")
    p.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="NAME=PATH",
        help="evaluate this pretrained_model folder as policy NAME instead of training it "
        "(e.g. endowam=checkpoints/endowam_small); repeatable",
    )
    p.add_argument(
        "--policy-option",
        action="append",
        default=[],
        metavar="NAME:KEY=VALUE",
        help="--policy.KEY=VALUE for policy NAME's evaluations and Table 4 (a --checkpoint or a policy "
        "built as is, not one trained here), recorded in its row; e.g. "
        "endowam_map_dagger3:use_amp=false (float32 on a CPU that emulates bfloat16); repeatable",
    )
    p.add_argument(
        "--eval-batch-size",
        type=positive_int,
        default=8,
        help="lerobot-eval --eval.batch_size: envs stepped together, one batched inference (default 8)",
    )
    p.add_argument("--no-zero-shot", action="store_true", help="skip Table 3")
    p.add_argument(
        "--env-version",
        choices=("v0", "v1"),
        default="v0",
        help="the env the evaluations run in: v0 (every start at a random roll; default) or v1 (the "
        "canonical viewpoint); with v1 every learned policy comes from --checkpoint",
    )
    p.add_argument("--tasks", nargs="+", metavar="TASK", help="procedures (default all three)")
    p.add_argument("--shifts", nargs="+", metavar="SHIFT", help="zero-shot shifts (default all six)")
    p.add_argument(
        "--speed-threads",
        type=positive_int,
        default=1,
        help="torch threads for Table 4 (default 1: the same for every policy, robust to a busy machine)",
    )
    for name in ("episodes_per_task", "steps", "batch_size", "trials", "speed_steps"):
        p.add_argument(
            f"--{name.replace('_', '-')}",
            type=positive_int,
            default=None,
            help="override the profile (an int >= 1)",
        )
    p.add_argument(
        "--zero-shot-trials",
        type=positive_int,
        default=None,
        help="override the profile (an int >= 1; --no-zero-shot skips Table 3)",
    )
    args = p.parse_args(argv)
    if args.quick and args.profile not in (None, "quick"):
        p.error("--quick and --profile disagree")
    args.profile = "quick" if args.quick else (args.profile or "cpu")
    if args.dataset_root is not None and not args.dataset_repo_id:
        p.error("--dataset-root needs --dataset-repo-id (the id the dataset was built with)")
    args.checkpoints = {}
    for item in args.checkpoint:
        name, sep, path = item.partition("=")
        if not sep or name not in BY_NAME or BY_NAME[name].config is None:
            learned = " ".join(n for n, s in BY_NAME.items() if s.config is not None)
            p.error(
                f"--checkpoint {item!r}: expected NAME=PATH with NAME one of the learned policies: {learned}"
            )
        if not (Path(path) / "model.safetensors").is_file() or not (Path(path) / "config.json").is_file():
            p.error(
                f"--checkpoint {item!r}: {path} is not a pretrained_model folder (config.json, model.safetensors)"
            )
        args.checkpoints[name] = Path(path).resolve()
    args.policy_options = {}
    for item in args.policy_option:
        name, sep, option = item.partition(":")
        if not sep or name not in BY_NAME:
            p.error(
                f"--policy-option {item!r}: expected NAME:KEY=VALUE with NAME one of: {' '.join(BY_NAME)}"
            )
        try:
            policy_option(option)
        except argparse.ArgumentTypeError as e:
            p.error(f"--policy-option {item!r}: {e}")
        if BY_NAME[name].config is not None and name not in args.checkpoints:
            p.error(
                f"--policy-option {item!r}: options apply to a policy evaluated as given (--checkpoint "
                f"{name}=PATH) or built as is, not to one trained in this run (its config is the training's)"
            )
        args.policy_options.setdefault(name, []).append(option)
    args.policy_options = {n: tuple(o) for n, o in args.policy_options.items()}
    return args


def main(argv: list[str] | None = None) -> int:
    args = _args(argv)
    import torch

    from lerobot_endowam.benchmark import catalog, runner, tables
    from lerobot_endowam.endomotion.fingerprint import file_digest

    profile = catalog.PROFILES[args.profile]
    profile = dataclasses.replace(
        profile,
        **{
            k: getattr(args, k)
            for k in ("episodes_per_task", "steps", "batch_size", "trials", "zero_shot_trials", "speed_steps")
            if getattr(args, k) is not None
        },
    )
    for name in ("tasks", "shifts"):
        if getattr(args, name):
            profile = dataclasses.replace(profile, **{name: tuple(getattr(args, name))})
    _check_names(profile)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    out = args.output_dir or (Path("results") if args.profile != "quick" else Path("results/quick"))
    work = (args.work_dir or Path("outputs/benchmark") / args.profile).resolve()
    out, logs = out.resolve(), work / "logs"
    try:
        specs = catalog.select(args.policies, tuple(args.checkpoints))
    except ValueError as e:
        raise SystemExit(str(e)) from None
    _check_checkpoints(args.checkpoints, specs)
    unselected = sorted(set(args.policy_options) - {s.name for s in specs})
    if unselected:
        raise SystemExit(f"--policy-option for {' '.join(unselected)}: not among the selected --policies.")
    from lerobot_endowam.policies.loading import policy_config

    for name, opts in args.policy_options.items():
        try:
            policy_config(catalog.BY_NAME[name].policy_type, args.checkpoints.get(name), opts)
        except ValueError as e:
            raise SystemExit(f"--policy-option: {e}") from None
    not_run = {s.name: s.needs for s in specs if s.needs and device != "cuda"}
    specs = [s for s in specs if s.name not in not_run]
    learned = [s for s in specs if s.config is not None]
    cpus = os.cpu_count() or 1
    t_start = time.perf_counter()
    failed: list[runner.Job] = []

    # 1. data
    if args.dataset_root is not None:
        if not (args.dataset_root / "meta" / "info.json").exists():
            raise SystemExit(
                f"--dataset-root {args.dataset_root} is not a LeRobotDataset (no meta/info.json)."
            )
        augmented = runner.DatasetBuild(args.dataset_repo_id, args.dataset_root.resolve(), 8)
    else:
        augmented = runner.DatasetBuild("local/endomotion_benchmark", work / "data" / "endomotion", 8)
    unaugmented = runner.DatasetBuild(
        "local/endomotion_benchmark_rolls1", work / "data" / "endomotion_rolls1", 1
    )
    to_train = [s for s in learned if s.name not in args.checkpoints]
    if to_train and args.env_version != "v0":
        raise SystemExit(
            f"--env-version {args.env_version} evaluates given checkpoints only (its training builds are "
            f"made by endowam-recipe); give --checkpoint for {', '.join(s.name for s in to_train)}."
        )
    _warn_other_env_version(args.checkpoints, args.env_version)
    builds = [augmented] if args.dataset_root is None and to_train else []
    if any(s.dataset == "unaugmented" for s in to_train):
        builds.append(unaugmented)
    data_jobs = [runner.dataset_job(b, profile, logs) for b in builds]
    failed += _failed(runner.run_jobs(data_jobs, 1, "datasets", cpus))
    if failed:
        return _abort(failed)

    # 2. training (matched: same steps and batch for every learned policy)
    train = {
        s.name: runner.train_job(
            s, profile, unaugmented if s.dataset == "unaugmented" else augmented, work, device
        )
        for s in to_train
    }
    failed += _failed(runner.run_jobs(list(train.values()), args.jobs, "training", cpus))
    checkpoints = {
        name: runner.final_checkpoint(work / "train" / name, profile.steps)
        for name in train
        if train[name].status != "failed"
    }
    checkpoints.update(args.checkpoints)

    # 3. evaluation with lerobot-eval (+ zero-shot, + the expert as a reference)
    # A learned policy's evaluations are kept per training length, so extending --steps re-evaluates.
    # A given checkpoint's are kept per weights file, so another checkpoint is evaluated anew.
    tag = {s.name: s.name if s.config is None else f"{s.name}/step_{profile.steps:06d}" for s in specs}
    tag.update(
        {
            name: f"{name}/checkpoint_{file_digest(path / 'model.safetensors')}"
            for name, path in args.checkpoints.items()
        }
    )
    # Another option set is another evaluation: its own folder beside the plain run's (not inside it:
    # an unfinished run's folder is cleared before it starts again).
    tag.update(
        {name: f"{tag[name]}_{runner.options_tag(opts)}" for name, opts in args.policy_options.items()}
    )
    if args.env_version != "v0":  # another env's evaluations get their own folders
        tag = {name: f"{t}_{args.env_version}" for name, t in tag.items()}
    options = args.policy_options
    bs = args.eval_batch_size
    evals = {
        s.name: runner.EvalRun(
            s.name,
            None,
            work / "eval" / tag[s.name],
            profile.trials,
            profile.tasks,
            batch_size=min(bs, profile.trials),
            policy_options=options.get(s.name, ()),
            env_version=args.env_version,
        )
        for s in specs
        if s.config is None or s.name in checkpoints
    }
    zero = (
        {}
        if args.no_zero_shot
        else {
            (p, shift): runner.EvalRun(
                p,
                shift,
                work / "eval_zero_shot" / tag[p] / shift,
                profile.zero_shot_trials,
                profile.tasks,
                batch_size=min(bs, profile.zero_shot_trials),
                policy_options=options.get(p, ()),
                env_version=args.env_version,
            )
            for p in catalog.ZERO_SHOT_POLICIES
            if p in evals
            for shift in profile.shifts
        }
    )
    eval_jobs = [
        runner.eval_job(r, catalog.BY_NAME[r.policy], checkpoints.get(r.policy), device, work)
        for r in [*evals.values(), *zero.values()]
    ]
    ev = args.env_version
    expert_jobs = [runner.expert_job(t, profile.trials, work, env_version=ev) for t in profile.tasks]
    if zero and profile.zero_shot_trials > 0:
        expert_jobs += [
            runner.expert_job(t, profile.zero_shot_trials, work, shift, env_version=ev)
            for shift in profile.shifts
            for t in profile.tasks
        ]
    failed += _failed(runner.run_jobs([*eval_jobs, *expert_jobs], args.jobs, "evaluation", cpus))

    # 4. tables
    table1, per_policy = {}, {}
    for name, run in evals.items():
        if run.complete():
            per_policy[name] = runner.read_eval(run)
            table1[name] = tables.success_row(per_policy[name], profile.tasks)
    zero_rows: dict[str, dict] = {}
    for (policy, shift), run in zero.items():
        if run.complete():
            zero_rows.setdefault(policy, {})[shift] = runner.read_eval(run)
    torch.set_num_threads(args.speed_threads)
    table4 = _speed(specs, checkpoints, profile, device, work, tag, options)
    results = {
        "table1": table1,
        "table2": tables.table2(table1),
        "table3": tables.table3(zero_rows, profile.tasks),
        "table4": table4,
        "reference": {
            "expert": _expert(profile, work, profile.trials),
            "expert_zero_shot": {} if not zero else _expert_zero_shot(profile, work),
        },
        "per_policy": per_policy,
        "meta": _meta(
            args,
            profile,
            device,
            augmented,
            specs,
            not_run,
            train,
            eval_jobs + expert_jobs,
            failed,
            time.perf_counter() - t_start,
        ),
    }
    out.mkdir(parents=True, exist_ok=True)
    artefacts = _artefacts(out, results, evals, checkpoints, profile)
    results["meta"]["files"] = artefacts
    results["meta"]["seconds"] = round(time.perf_counter() - t_start, 1)
    results["meta"]["rows"] = _rows(
        results, args, profile, {"augmented": augmented, "unaugmented": unaugmented}, train, eval_jobs
    )
    results, md = write_results(out, results, profile, failed=bool(failed))
    print(md)
    summary = {
        "output_dir": str(out),
        "profile": profile.name,
        "seconds": results["meta"]["seconds"],
        "average_success": {n: r["average"] for n, r in table1.items()},
        "failed_jobs": [j.name for j in failed],
    }
    print(json.dumps(summary))
    return 1 if failed else 0


def write_results(out: Path, results: dict, profile, failed: bool) -> tuple[dict, str]:
    """Merge this run's `results` into <out>/benchmark.json (tables.merge) and write it with
    tables.md; -> (the merged results, the tables' Markdown). The top-level meta says how the file's
    last whole run was made: a run with failed jobs adds the rows it finished (each with its own
    meta.rows entry) and leaves the earlier meta as it was. Every table is made before any file is
    written, so a run that fails there leaves both files as they were."""
    from lerobot_endowam.benchmark import report, tables

    previous = out / "benchmark.json"
    before = json.loads(previous.read_text()) if previous.exists() else {}
    try:
        results = tables.merge(before, results)
    except ValueError as e:
        raise SystemExit(f"{previous}: {e}") from None
    if failed and before.get("meta"):
        results["meta"] = {**before["meta"], "rows": results["meta"]["rows"]}
        results["meta"]["files"] = dict(before["meta"].get("files", {}))
    results = _repo_relative(results)
    md = report.markdown(results)
    results["meta"]["files"].update(_chart(out, results, profile))
    previous.write_text(json.dumps(results, indent=2) + "\n")
    (out / "tables.md").write_text(md)
    return results, md


def _check_checkpoints(given: dict, specs: list) -> None:
    """A --checkpoint must name a selected policy and hold that policy's type (and variant)."""
    from lerobot_endowam.benchmark.runner import CONFIGS

    selected = {s.name: s for s in specs}
    for name, path in given.items():
        if name not in selected:
            raise SystemExit(
                f"--checkpoint {name}=...: {name} is not among the selected --policies "
                f"({' '.join(selected)})."
            )
        spec = selected[name]
        ours = json.loads((path / "config.json").read_text())
        want = json.loads((CONFIGS / spec.config).read_text())["policy"]
        for key in ("type", "variant"):
            if key in want and ours.get(key) != want[key]:
                raise SystemExit(
                    f"--checkpoint {name}={path}: its {key} is {ours.get(key)!r}, {name} is "
                    f"{want[key]!r} (configs/{spec.config})."
                )


def _check_names(profile) -> None:
    from lerobot_env_endoscope.procedures import PROCEDURES, SHIFTS

    for given, valid, what in ((profile.tasks, PROCEDURES, "task"), (profile.shifts, SHIFTS, "shift")):
        bad = [x for x in given if x not in valid]
        if bad:
            raise SystemExit(f"Unknown {what} {bad}; choose from {', '.join(valid)}.")


def _failed(jobs: list) -> list:
    return [j for j in jobs if j.status == "failed"]


def _abort(failed: list) -> int:
    from lerobot_endowam.benchmark.runner import log_tail

    for job in failed:
        print(
            f"FAILED: {job.name}\n  command: {job.command_line()}\n  log: {job.log}\n{log_tail(job.log)}",
            file=sys.stderr,
        )
    print(json.dumps({"failed_jobs": [j.name for j in failed]}))
    return 1


def _chart(out: Path, results: dict, profile) -> dict:
    """Table 1's chart with its intervals, drawn from the merged rows: those on the whole protocol, or
    every row where none is (a short run)."""
    from lerobot_endowam.benchmark.figures import table1_figure
    from lerobot_endowam.benchmark.report import on_protocol

    if not results["table1"]:
        return {}
    names = [n for n in results["table1"] if on_protocol(results, n)] or list(results["table1"])
    return {"bar_chart": _repo_relative(str(table1_figure(results, out / "table1.png", names)))}


def _speed(specs, checkpoints: dict, profile, device: str, work: Path, tag: dict, options: dict) -> dict:
    """Table 4, every policy timed here, one after the other (cached per policy in the work dir)."""
    from lerobot_endowam.benchmark.policy_speed import policy_speed

    out = {}
    for s in specs:
        if s.config is not None and s.name not in checkpoints:
            continue
        cache = work / "speed" / f"{tag[s.name].replace('/', '_')}.json"
        if not cache.exists():
            row = policy_speed(
                s.policy_type,
                checkpoints.get(s.name),
                task=profile.tasks[0],
                steps=profile.speed_steps,
                device=device,
                rounds=3,
                policy_options=options.get(s.name, ()),
            )
            cache.parent.mkdir(parents=True, exist_ok=True)
            cache.write_text(json.dumps(row))
        out[s.name] = json.loads(cache.read_text())
    return out


def _expert(profile, work: Path, trials: int, shift: str | None = None) -> dict:
    """The expert's reference row (success % per procedure, average, outcomes) of one shift or none."""
    from lerobot_endowam.benchmark.runner import read_expert

    rows = {t: read_expert(work, t, trials, shift) for t in profile.tasks}
    if not all(rows.values()):
        return {}
    ref = {t: round(100 * rows[t]["success_rate"], 1) for t in profile.tasks}
    ref["average"] = round(sum(ref.values()) / len(profile.tasks), 1)
    ref["trials"] = trials
    ref["outcomes"] = {t: rows[t]["outcomes"] for t in profile.tasks}
    return ref


def _expert_zero_shot(profile, work: Path) -> dict:
    """shift -> the expert's row under it, plus "average" (over the shifts); {} unless every shift ran."""
    rows = {s: _expert(profile, work, profile.zero_shot_trials, s) for s in profile.shifts}
    if not rows or not all(rows.values()):
        return {}
    return {**rows, "average": round(sum(r["average"] for r in rows.values()) / len(rows), 1)}


def _artefacts(out: Path, results: dict, evals: dict, checkpoints: dict, profile) -> dict:
    from lerobot_endowam.benchmark import catalog

    files = {}
    videos = out / "videos"  # only this run's files are (re)written; others stay
    for name in catalog.VIDEO_POLICIES:  # lerobot-eval's first rollout of each procedure (task id i)
        for i, task in enumerate(profile.tasks):
            src = (
                evals[name].out_dir / "videos" / f"endoscope_{i}" / "eval_episode_0.mp4"
                if name in evals
                else None
            )
            if src is not None and src.is_file():
                videos.mkdir(parents=True, exist_ok=True)
                shutil.copy(src, videos / f"{name}_{task}.mp4")
    if videos.exists():
        files["videos"] = sorted(str(p) for p in videos.iterdir())
    pair = {"EndoWAM": catalog.FULL, "w/o Grounding DiT": catalog.NO_GROUNDING}
    if all(n in checkpoints for n in pair.values()):
        from lerobot_endowam.benchmark.attention import attention_overlays

        files["attention"] = str(
            attention_overlays(
                {k: checkpoints[v] for k, v in pair.items()}, out / "attention.png", task=profile.tasks[0]
            )
        )
    else:  # said, not silently left out
        print(
            f"attention.png not drawn: it compares {' and '.join(pair.values())}, and this run has a "
            f"checkpoint of {', '.join(n for n in pair.values() if n in checkpoints) or 'neither'}",
            file=sys.stderr,
        )
    return files


def _rows(results: dict, args, profile, builds: dict, train: dict, eval_jobs: list) -> dict:
    """Per Table 1 row of this run: what produced it (so rows of other runs can sit beside it)."""
    from lerobot_endowam.benchmark.catalog import BY_NAME
    from lerobot_endowam.endomotion.fingerprint import dataset_fingerprint

    def fingerprint(build) -> str | None:
        return dataset_fingerprint(build.root) if (build.root / "meta" / "info.json").exists() else None

    rows = {}
    for name in results["table1"]:
        given = args.checkpoints.get(name)
        row = {
            "commit": results["meta"]["commit"],
            "date": results["meta"]["date"],
            "profile": profile.name,
            "machine": results["meta"]["machine"],  # Table 4's speeds are this machine's
            "trials": profile.trials,
            "commands": [j.command_line() for j in eval_jobs if j.name in (f"eval {name}", f"train {name}")],
        }
        if args.policy_options.get(name):
            row["policy_options"] = list(args.policy_options[name])
        if name in train:
            data = builds[BY_NAME[name].dataset]
            row.update(
                steps=profile.steps,
                batch_size=profile.batch_size,
                commands=[train[name].command_line(), *row["commands"]],
                dataset={"repo_id": data.repo_id, "fingerprint": fingerprint(data)},
            )
        elif given is not None:
            row.update(checkpoint_provenance(given))
        rows[name] = row
    return rows


def trained_env_version(checkpoint: Path) -> str:
    """The env version a checkpoint's training data was recorded in: its recipe card's dataset
    records it for a v1 build; a checkpoint without one was trained on v0 data."""
    card = checkpoint / "endowam_recipe.json"
    data = json.loads(card.read_text()).get("dataset", {}) if card.exists() else {}
    return data.get("env_version", "v0")


def _warn_other_env_version(checkpoints: dict, env_version: str) -> None:
    for name, path in checkpoints.items():
        trained = trained_env_version(path)
        if trained != env_version:
            print(
                f"warning: {name} ({path}) was trained on {trained} data and is evaluated on {env_version}; "
                f"its row says so (trained_env_version)",
                file=sys.stderr,
            )


def checkpoint_provenance(given: Path) -> dict:
    """A given checkpoint's row: its training length and data from its train_config.json, and its
    recipe card (endowam_recipe.json) where it has one. The card's steps win: a checkpoint saved
    before its run's end carries the whole run's --steps in train_config.json, the card its own."""
    row = {"checkpoint": str(given), "trained_env_version": trained_env_version(given)}
    cfg = given / "train_config.json"
    if cfg.exists():
        trained = json.loads(cfg.read_text())
        row.update(
            steps=trained.get("steps"),
            batch_size=trained.get("batch_size"),
            dataset={"repo_id": trained.get("dataset", {}).get("repo_id")},
        )
    card = given / "endowam_recipe.json"
    if card.exists():
        row["recipe"] = json.loads(card.read_text())
        row.update({k: row["recipe"][k] for k in ("steps", "batch_size") if row["recipe"].get(k)})
    return row


def _repo_relative(obj):
    """Every string of the results with this checkout's absolute path made repo-relative."""
    from lerobot_endowam.benchmark.runner import REPO

    if isinstance(obj, dict):
        return {k: _repo_relative(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_repo_relative(v) for v in obj]
    if isinstance(obj, str):
        # Also another checkout's paths in rows kept from an earlier run (.../<checkout>/configs/...).
        return _FOREIGN_CHECKOUT.sub("", "." if obj == str(REPO) else obj.replace(f"{REPO}/", ""))
    return obj


_FOREIGN_CHECKOUT = re.compile(r"(?<![\w.])/[^\s\"'=]*?/(?=(?:\.venv|configs|outputs|results)/)")


def _commit() -> str | None:
    """The code's git commit (None outside a checkout), so a table can be traced to its code."""
    import subprocess

    from lerobot_endowam.benchmark.runner import REPO

    res = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True)
    if res.returncode != 0:
        return None
    dirty = subprocess.run(
        ["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
        capture_output=True,
        text=True,
    ).stdout.strip()
    return res.stdout.strip() + ("+uncommitted changes" if dirty else "")


def _meta(args, profile, device, data, specs, not_run, train, jobs, failed, seconds) -> dict:
    import torch

    from lerobot_endowam.benchmark import runner
    from lerobot_endowam.benchmark.catalog import EVAL_SEED, TRAIN_SEED

    summary = data.summary
    built = json.loads(summary.read_text()) if summary.exists() else {}
    return {
        "profile": profile.name,
        "commit": _commit(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "seconds": round(seconds, 1),
        "machine": f"{runner.cpu_name()}, {os.cpu_count()} CPU cores, "
        f"device {device}" + (f" ({torch.cuda.get_device_name()})" if device == "cuda" else ""),
        "tasks": list(profile.tasks),
        "shifts": list(profile.shifts),
        "env_version": args.env_version,
        "steps": profile.steps,
        "batch_size": profile.batch_size,
        "trials": profile.trials,
        "zero_shot_trials": profile.zero_shot_trials,
        "episodes_per_task": profile.episodes_per_task,
        "train_seed": TRAIN_SEED,
        "eval_seed": EVAL_SEED,
        "parallel_jobs": args.jobs,
        "cpu_threads_split_among_jobs": os.cpu_count(),
        "speed_threads": args.speed_threads,
        "dataset": {
            "repo_id": data.repo_id,
            "root": str(data.root),
            "rolls": data.rolls,
            "episodes": built.get("episodes"),
            "frames": built.get("frames"),
        },
        "policies": {
            s.name: {
                "label": s.label,
                "block": s.block,
                "config": s.config,
                "cpu_overrides": list(s.cpu_overrides) if device == "cpu" else [],
            }
            for s in specs
        },
        "not_run": not_run,
        "commands": {j.name: j.command_line() for j in [*train.values(), *jobs]},
        "job_seconds": {j.name: round(j.seconds, 1) for j in [*train.values(), *jobs] if j.status == "ok"},
        "failed": {j.name: str(j.log) for j in failed},
    }


if __name__ == "__main__":
    raise SystemExit(main())
