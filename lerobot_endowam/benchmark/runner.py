"""The commands `endowam-benchmark` runs (LeRobot's own CLIs and ours), and how it resumes them.

Every piece of work is a `Job`: one subprocess, its log file, and a `done` test on the files it
leaves behind. A rerun of the benchmark skips the jobs whose files are complete, resumes a
training from its last LeRobot checkpoint, and starts a half-written evaluation over, so an
interruption costs at most the job in flight.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from .catalog import EVAL_SEED, TRAIN_SEED, PolicySpec, Profile

_SOURCE = Path(__file__).resolve().parents[2]
# A source checkout runs its jobs from its root; an installed package from where it is called.
REPO = _SOURCE if (_SOURCE / "pyproject.toml").is_file() else Path.cwd()
# The training configs: package data (lerobot_endowam/configs links to the checkout's configs/).
CONFIGS = (Path(__file__).resolve().parents[1] / "configs").resolve()
BIN = Path(sys.executable).parent


def cli(name: str) -> str:
    """Path of a console script of this venv (lerobot-train, endowam-expert, ...)."""
    path = BIN / name
    if not path.exists():
        raise FileNotFoundError(f"{name} is not installed in {BIN}; run ./scripts/setup.sh first.")
    return str(path)


def options_tag(options: tuple[str, ...]) -> str:
    """A folder name for a set of --policy.KEY=VALUE options: readable, one path part, and a digest
    of the exact options so that two sets the readable part writes alike never share a folder."""
    import hashlib

    text = "_".join(options)
    readable = "".join(c if c.isalnum() or c in "._=-" else "-" for c in text)
    return f"options_{readable}_{hashlib.sha1(repr(tuple(options)).encode()).hexdigest()[:8]}"


def cpu_name() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), else the platform's: speeds differ across machines."""
    try:
        with open("/proc/cpuinfo") as f:
            name = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        name = ""
    return name or platform.processor() or platform.machine()


def cpu_description() -> str:
    """cpu_name plus what decides a CPU evaluation's speed and its float rounding: the cores, torch's
    vector capability and whether bfloat16 is hardware arithmetic or emulated. Outcomes of the same
    seeds differ episode by episode between CPUs whose kernels round differently."""
    import torch

    from lerobot_endowam.policies.endowam.modeling_endowam import cpu_has_bfloat16

    bf16 = "bfloat16 arithmetic" if cpu_has_bfloat16() else "no bfloat16 arithmetic (torch emulates it)"
    return f"{cpu_name()}, {os.cpu_count()} CPU cores, torch CPU capability {torch.backends.cpu.get_cpu_capability()}, {bf16}"


@dataclass
class Job:
    name: str
    cmd: list[str]
    log: Path
    done: Callable[[], bool]
    prepare: Callable[[], None] | None = None  # called right before the command (clean up, pick resume)
    stdout_to: Path | None = None  # write stdout here (stderr goes to the log)
    seconds: float = 0.0
    status: str = "pending"  # pending | skipped (already done) | ok | failed

    def command_line(self) -> str:
        return " ".join(self.cmd)


def run_jobs(jobs: list[Job], parallel: int, desc: str, cpus: int) -> list[Job]:
    """Runs the jobs that are not done yet, `parallel` at a time, each with its share of the `cpus`
    as torch/OpenMP threads; a failed job does not stop the others."""
    todo = []
    for job in jobs:
        if job.done():
            job.status = "skipped"
        else:
            todo.append(job)
    if not todo:
        return jobs
    parallel = max(1, min(parallel, len(todo)))
    threads_per_job = max(1, cpus // parallel)
    bar = tqdm(total=len(todo), desc=desc, unit="job", file=sys.stderr)

    def one(job: Job) -> Job:
        _run(job, threads_per_job)
        bar.update(1)
        bar.write(f"  {job.status:6s} {job.name} ({job.seconds:.0f} s)  log: {job.log}", file=sys.stderr)
        return job

    with ThreadPoolExecutor(max_workers=parallel) as pool:
        list(pool.map(one, todo))
    bar.close()
    return jobs


def _run(job: Job, threads: int) -> None:
    job.log.parent.mkdir(parents=True, exist_ok=True)
    if job.prepare is not None:
        job.prepare()
    env = {
        **os.environ,
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE", "1"),
        "WANDB_MODE": "disabled",
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
    }
    t0 = time.perf_counter()
    with open(job.log, "w", encoding="utf-8") as log:
        log.write(f"$ {job.command_line()}\n")
        log.flush()
        out = open(job.stdout_to, "w", encoding="utf-8") if job.stdout_to else log  # noqa: SIM115
        try:
            rc = subprocess.run(job.cmd, stdout=out, stderr=log, env=env, cwd=REPO).returncode
        finally:
            if job.stdout_to:
                out.close()
    job.seconds = time.perf_counter() - t0
    job.status = "ok" if rc == 0 and job.done() else "failed"


def log_tail(path: Path, n: int = 15) -> str:
    if not path.exists():
        return "(no log)"
    lines = path.read_text(errors="replace").replace("\r", "\n").splitlines()
    return "\n".join(lines[-n:])


# ------------------------------------------------------------------------------------------ data
@dataclass(frozen=True)
class DatasetBuild:
    repo_id: str
    root: Path
    rolls: int

    @property
    def summary(self) -> Path:
        """The builder's JSON summary (its last stdout line), written when the build finished."""
        return self.root.parent / f"{self.root.name}.build.json"


def dataset_job(build: DatasetBuild, profile: Profile, logs: Path) -> Job:
    raw = logs / f"dataset_rolls{build.rolls}.out"
    cmd = [
        cli("endowam-build-dataset"),
        "--root",
        str(build.root),
        "--repo-id",
        build.repo_id,
        "--episodes-per-task",
        str(profile.episodes_per_task),
        "--seed",
        str(TRAIN_SEED),
        "--tasks",
        *profile.tasks,
        "--rolls",
        str(build.rolls),
        "--num-workers",
        "2",
        "--no-progress",
    ]
    # Done once the summary line is kept: a build cut short is simply rerun (the builder resumes).
    return Job(
        f"dataset {build.repo_id} (rolls {build.rolls})",
        cmd,
        logs / f"dataset_rolls{build.rolls}.log",
        done=lambda: build.summary.exists() or _keep_summary(raw, build.summary, build.root),
        stdout_to=raw,
        prepare=lambda: build.root.parent.mkdir(parents=True, exist_ok=True),
    )


def _keep_summary(raw: Path, summary: Path, root: Path) -> bool:
    if not raw.exists() or not (root / "meta" / "info.json").exists():
        return False
    lines = raw.read_text().strip().splitlines()
    try:
        last = json.loads(lines[-1])
    except (IndexError, ValueError):
        return False
    if "frames" not in last:
        return False
    summary.write_text(json.dumps(last) + "\n")
    return True


# -------------------------------------------------------------------------------------- training
def final_checkpoint(out_dir: Path, steps: int) -> Path:
    return out_dir / "checkpoints" / f"{steps:06d}" / "pretrained_model"


def train_job(spec: PolicySpec, profile: Profile, data: DatasetBuild, work: Path, device: str) -> Job:
    out_dir = work / "train" / spec.name
    ckpt = final_checkpoint(out_dir, profile.steps)
    last = out_dir / "checkpoints" / "last" / "pretrained_model"
    cmd = [
        cli("lerobot-train"),
        f"--config_path={CONFIGS / spec.config}",
        f"--dataset.repo_id={data.repo_id}",
        f"--dataset.root={data.root}",
        "--dataset.video_backend=pyav",
        f"--steps={profile.steps}",
        f"--batch_size={profile.batch_size}",
        f"--save_freq={max(1, profile.steps // 4)}",
        "--env_eval_freq=0",
        f"--num_workers={profile.num_workers}",
        f"--log_freq={max(1, min(100, profile.steps // 10))}",
        f"--policy.device={device}",
        f"--output_dir={out_dir}",
        f"--job_name=benchmark_{spec.name}",
    ]
    if device == "cpu":
        cmd += list(spec.cpu_overrides)
    job = Job(
        f"train {spec.name}",
        cmd,
        work / "logs" / f"train_{spec.name}.log",
        done=lambda: (ckpt / "model.safetensors").exists(),
    )

    def prepare() -> None:
        # Resume from LeRobot's last checkpoint when there is one (also to extend a finished run to
        # more --steps); a run that died before its first checkpoint is started over (lerobot-train
        # refuses an existing output dir otherwise).
        if (last / "train_config.json").exists():
            job.cmd = [
                cli("lerobot-train"),
                f"--config_path={last / 'train_config.json'}",
                "--resume=true",
                f"--steps={profile.steps}",
                f"--save_freq={max(1, profile.steps // 4)}",
            ]
        elif out_dir.exists():
            kept = sorted((out_dir / "checkpoints").glob("*/pretrained_model/model.safetensors"))
            if kept:
                raise RuntimeError(
                    f"{out_dir} holds checkpoints ({kept[-1].parent.parent.name}) but no 'last' link "
                    "to resume from; move the folder away (nothing is deleted) and rerun"
                )
            shutil.rmtree(out_dir)  # a run that died before its first checkpoint: nothing to keep

    job.prepare = prepare
    return job


# ------------------------------------------------------------------------------------ evaluation
@dataclass(frozen=True)
class EvalRun:
    """One lerobot-eval call: all procedures of a policy, for the nominal env or one shift."""

    policy: str
    shift: str | None
    out_dir: Path
    trials: int
    tasks: tuple[str, ...]
    seed: int = EVAL_SEED  # lerobot-eval --seed: the protocol's 1000, or development seeds (3000+)
    batch_size: int = 1  # lerobot-eval --eval.batch_size (envs stepped together, one batched inference)
    instruction_target: str | None = None  # --env.instruction_target: a counterfactual instruction
    policy_options: tuple[str, ...] = ()  # KEY=VALUE, passed as --policy.KEY=VALUE (e.g. use_amp=false)
    env_version: str = "v0"  # --env.version (lerobot_env_endoscope.config.VERSIONS)

    @property
    def outcomes(self) -> Path:
        return self.out_dir / "outcomes.jsonl"

    def episodes(self) -> list[dict]:
        """The outcome log's evaluation episodes, by seed. With several envs per batch, episodes are
        logged in the order they end, while eval_info.json lists them in env order, which is seed
        order; episodes an env starts after its own (no seed) are not evaluation episodes."""
        records = [json.loads(line) for line in self.outcomes.read_text().splitlines()]
        return sorted((r for r in records if r.get("seed") is not None), key=lambda r: r["seed"])

    def complete(self) -> bool:
        if not (self.out_dir / "eval_info.json").exists() or not self.outcomes.exists():
            return False
        return len(self.episodes()) == self.trials * len(self.tasks)


def eval_job(run: EvalRun, spec: PolicySpec, checkpoint: Path | None, device: str, work: Path) -> Job:
    policy = (
        [f"--policy.path={checkpoint}"] if checkpoint is not None else [f"--policy.type={spec.policy_type}"]
    )
    cmd = [
        cli("lerobot-eval"),
        *policy,
        f"--policy.device={device}",
        "--env.type=endoscope",
        f"--env.task={','.join(run.tasks)}",
        f"--env.outcome_log={run.outcomes}",
        f"--eval.n_episodes={run.trials}",
        f"--eval.batch_size={run.batch_size}",
        "--eval.use_async_envs=false",
        f"--seed={run.seed}",
        f"--output_dir={run.out_dir}",
    ]
    if run.shift is not None:
        cmd.append(f"--env.shift={run.shift}")
    if run.instruction_target is not None:
        cmd.append(f"--env.instruction_target={run.instruction_target}")
    if run.env_version != "v0":
        cmd.append(f"--env.version={run.env_version}")
    cmd += [f"--policy.{option}" for option in run.policy_options]
    suffix = "".join(f"_{x}" for x in (run.shift, run.instruction_target) if x)
    tag = (
        run.policy
        + (f" shift={run.shift}" if run.shift else "")
        + (f" told={run.instruction_target}" if run.instruction_target else "")
    )

    def prepare() -> None:  # a half-written evaluation is started over (the outcome log appends)
        if run.out_dir.exists():
            shutil.rmtree(run.out_dir)
        run.out_dir.mkdir(parents=True)

    return Job(
        f"eval {tag}",
        cmd,
        work / "logs" / f"eval_{run.policy}{suffix}.log",
        done=run.complete,
        prepare=prepare,
    )


def read_eval(run: EvalRun) -> dict:
    """Per procedure: lerobot-eval's successes (eval_info.json, task id i = tasks[i]) joined with the
    outcome log (failure kind). The two must agree episode by episode; otherwise the folder is corrupt."""
    info = json.loads((run.out_dir / "eval_info.json").read_text())
    successes = {
        run.tasks[t["task_id"]]: [bool(s) for s in t["metrics"]["successes"]] for t in info["per_task"]
    }
    records = run.episodes()
    result = {}
    for task in run.tasks:
        mine = [r for r in records if r["task"] == task]
        ok = successes.get(task, [])
        if len(mine) != run.trials or len(ok) != run.trials or [r["is_success"] for r in mine] != ok:
            raise ValueError(
                f"{run.out_dir}: eval_info.json and outcomes.jsonl disagree for {task} "
                f"({len(ok)} vs {len(mine)} episodes); delete the folder and rerun endowam-benchmark."
            )
        result[task] = {
            "success": sum(ok),
            "trials": len(ok),
            "seeds": [r["seed"] for r in mine],
            "outcomes": {
                k: sum(r["outcome"] == k for r in mine)
                for k in ("success", "lumen_loss", "wall_impaction", "timeout")
            },
            "mean_steps": sum(r["steps"] for r in mine) / max(1, len(mine)),
            # Where the failures ended (entrance / traversal / localization): how far a policy got.
            "failed_in_phase": {
                p: sum(not r["is_success"] and r.get("phase") == p for r in mine)
                for p in ("entrance", "traversal", "localization")
            },
        }
    return result


def expert_json(work: Path, task: str, shift: str | None = None) -> Path:
    """Where the expert's summary of one procedure (and shift) lands: expert/[<shift>/]<task>.json."""
    return work / "expert" / (shift or "") / f"{task}.json"


def read_expert(work: Path, task: str, trials: int, shift: str | None = None) -> dict | None:
    """The expert's summary (endowam-expert's last line) of one procedure and shift, or None unless it
    holds `trials` episodes of the expert with its stall detours (one without "detours" is older)."""
    try:
        summary = json.loads(expert_json(work, task, shift).read_text().strip().splitlines()[-1])
        return summary if summary["episodes"] == trials and summary.get("detours") is True else None
    except (OSError, ValueError, KeyError, IndexError):
        return None


def expert_job(task: str, trials: int, work: Path, shift: str | None = None, env_version: str = "v0") -> Job:
    """The privileged expert on the protocol seeds: Table 1's reference, or under a shift Table 3's
    (a shift that the expert cannot solve measures an infeasible task, not a policy)."""
    out = expert_json(work, task, shift)
    cmd = [cli("endowam-expert"), "--task", task, "--episodes", str(trials), "--seed", str(EVAL_SEED)]
    if shift is not None:
        cmd += ["--shift", shift]
    if env_version != "v0":
        cmd += ["--env-version", env_version]

    name = f"expert {task}" + (f" shift={shift}" if shift else "")
    log = work / "logs" / (f"expert_{task}" + (f"_{shift}" if shift else "") + ".log")
    return Job(
        name,
        cmd,
        log,
        done=lambda: read_expert(work, task, trials, shift) is not None,
        stdout_to=out,
        prepare=lambda: out.parent.mkdir(parents=True, exist_ok=True),
    )
