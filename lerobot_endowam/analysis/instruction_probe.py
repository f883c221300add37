"""Does a policy go where its instruction says? Counterfactual instructions in ureteroscopy.

Ureteroscopy is the procedure whose instruction picks a branch: three calyces leave the renal
pelvis, one holds the stone ("... the kidney stone in the {where} calyx."). The probe runs
lerobot-eval once per calyx on the same development seeds with `--env.instruction_target=<calyx>`
(the instruction names that calyx whatever the seed draws; lumen, stone and success rule unchanged)
and reads from the env's outcome log which calyx the tip entered (`tubes`). A policy that reads its
instruction enters the calyx it is told; one that ignores it enters the same calyx whatever it is
told (or the one whose stone it sees).

The table per told calyx: how many episodes entered each calyx (the last one the tip was in) or
none (lost in the pelvis, or never got there), and how many entered the told one. The success rule
is the env's, on the stone, wherever the policy was told to go; the episodes told the drawn calyx
are exactly a plain evaluation's.

    endowam-analyze instruction_probe --checkpoint DIR --out results/analysis/instruction/NAME.json \
        [--episodes 32] [--seed 3000]
    endowam-analyze instruction_probe --policy-type lumen_servo --out ...   # a policy built as is
    endowam-analyze instruction_probe --checkpoint DIR --policy-option use_amp=false --out ...

Writes <out> (JSON) and <out> with .md; each lerobot-eval run lands in --work-dir (a finished one
is kept and reused, so an interrupted probe resumes).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
from pathlib import Path

from lerobot_endowam.cli.args import policy_option, positive_int
from lerobot_env_endoscope.procedures import TARGET_CHOICES

from ..benchmark.catalog import PolicySpec
from ..benchmark.runner import EvalRun, Job, eval_job
from .onpolicy import check_dev_seeds

TASK = "ureteroscopy"
CALYCES: tuple[str, ...] = tuple(TARGET_CHOICES[TASK])
NONE = "none"  # no calyx entered


def probe_runs(
    work: Path, episodes: int, seed: int, batch_size: int, policy_options: tuple[str, ...] = ()
) -> list[EvalRun]:
    """One lerobot-eval run per told calyx, each in its own folder under `work` (policy_options:
    KEY=VALUE overrides of the policy's config, the same in every run)."""
    check_dev_seeds(seed, episodes)
    return [
        EvalRun(
            "probe",
            None,
            work / f"told_{c}",
            episodes,
            (TASK,),
            seed=seed,
            batch_size=batch_size,
            instruction_target=c,
            policy_options=policy_options,
        )
        for c in CALYCES
    ]


def claim_work_dir(work: Path, stamp: dict) -> None:
    """A work folder serves one probe (policy, its options, device, seeds, batch): its finished runs are reused only by
    the same probe, so a second policy never gets the first one's table."""
    path = work / "probe.json"
    if path.is_file():
        theirs = json.loads(path.read_text())
        if theirs != stamp:
            raise ValueError(
                f"{work} holds the runs of another probe ({theirs}); this one is {stamp}: "
                "choose another --work-dir or delete that folder"
            )
        return
    work.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(stamp, indent=1) + "\n")


def probe_jobs(
    runs: list[EvalRun], spec: PolicySpec, checkpoint: Path | None, device: str, work: Path
) -> list[Job]:
    return [eval_job(run, spec, checkpoint, device, work) for run in runs]


def entered(record: dict) -> str:
    """The last calyx the tip was in (a scope can leave one and enter another), or NONE."""
    branches = [t for t in record["tubes"] if t in CALYCES]
    return branches[-1] if branches else NONE


def tabulate(records_by_told: dict[str, list[dict]], seeds: list[int] | None = None) -> dict:
    """The probe's table from each told calyx's outcome-log records (one per seed, the same seeds:
    `seeds` when given, and the same drawn target for a seed in every run)."""
    table, by_drawn, drawn = {}, {}, {}
    for told, records in records_by_told.items():
        if told not in CALYCES:
            raise ValueError(f"told calyx {told!r} is not one of {CALYCES}")
        bad = [r["seed"] for r in records if r.get("instruction_target") != told]
        if bad:
            raise ValueError(f"the run for {told!r} holds episodes told something else (seeds {bad[:5]})")
        mine = [r["seed"] for r in records]
        if None in mine or len(set(mine)) != len(mine):
            raise ValueError(f"the run for {told!r} holds episodes without a seed or a seed twice")
        mine = sorted(mine)
        if seeds is not None and mine != sorted(seeds):
            raise ValueError(f"the told calyces were run on different seeds ({told!r}: {mine[:3]}...)")
        seeds = mine
        for r in records:
            if drawn.setdefault(r["seed"], r["target"]) != r["target"]:
                raise ValueError(
                    f"seed {r['seed']} drew {drawn[r['seed']]!r} in one run and {r['target']!r} in "
                    "another: not the same lumens"
                )
        counts = collections.Counter(entered(r) for r in records)
        table[told] = {
            "episodes": len(records),
            "entered": {c: counts[c] for c in (*CALYCES, NONE)},
            "followed": counts[told],
            "entered_stone_calyx": sum(entered(r) == r["target"] for r in records),
            "successes": sum(bool(r["is_success"]) for r in records),
        }
        for r in records:
            row = by_drawn.setdefault(r["target"], {}).setdefault(told, collections.Counter())
            row[entered(r)] += 1
    first = next(iter(records_by_told.values()), [])
    lumens = lumen_kinds(records_by_told, seeds or [])
    return {
        "task": TASK,
        "seeds": [seeds[0], seeds[-1]] if seeds else [],
        "told": table,
        "by_drawn_target": {
            d: {t: {c: row[c] for c in (*CALYCES, NONE)} for t, row in v.items()}
            for d, v in sorted(by_drawn.items())
        },
        "drawn_targets": dict(collections.Counter(r["target"] for r in first)),
        "lumens": lumens,
        "followed_all": sum(t["followed"] for t in table.values()),
        "episodes_all": sum(t["episodes"] for t in table.values()),
    }


# What one lumen does over the told calyces, each lumen counted once, in this order of precedence.
LUMEN_KINDS = {
    "same_calyx_whatever_told": "enter the same calyx whatever they are told",
    "one_calyx_under_two_instructions": "enter one calyx under two of the instructions (so at least one is wrong)",
    "only_the_told_calyx": "enter only the told calyx, when they enter one (the rest: no calyx)",
    "other": "enter a different calyx under each instruction that gets them into one, not always the told one",
    "no_calyx_ever": "enter no calyx whatever they are told",
}


def lumen_kinds(records_by_told: dict[str, list[dict]], seeds: list[int]) -> dict[str, int]:
    """Lumens (seeds) by what the calyces they enter under the told calyces say about the
    instruction (LUMEN_KINDS): a lumen that enters one calyx under two instructions ignores at
    least one of them; one that only ever enters the told calyx follows it where it gets anywhere."""
    by_seed = {s: dict.fromkeys(records_by_told, NONE) for s in seeds}
    for told, records in records_by_told.items():
        for r in records:
            by_seed[r["seed"]][told] = entered(r)
    counts = dict.fromkeys(LUMEN_KINDS, 0)
    for calyx_by_told in by_seed.values():
        got = [c for c in calyx_by_told.values() if c != NONE]
        repeats = collections.Counter(got)
        if not got:
            kind = "no_calyx_ever"
        elif len(got) == len(calyx_by_told) and len(repeats) == 1:
            kind = "same_calyx_whatever_told"
        elif max(repeats.values()) >= 2:
            kind = "one_calyx_under_two_instructions"
        elif all(c in (NONE, told) for told, c in calyx_by_told.items()):
            kind = "only_the_told_calyx"
        else:
            kind = "other"
        counts[kind] += 1
    return counts


def markdown(result: dict, title: str) -> str:
    cols = (*CALYCES, NONE)
    lines = [
        f"# {title}",
        "",
        f"Ureteroscopy dev seeds {result['seeds'][0]}-{result['seeds'][1]} (drawn: "
        + ", ".join(f"{k} {v}" for k, v in sorted(result["drawn_targets"].items()))
        + "), each told every calyx"
        + (
            f"; the policy run with {', '.join(result['policy_options'])}"
            if result.get("policy_options")
            else ""
        )
        + "."
        + (f" Run on {result['machine']}." if result.get("machine") else ""),
        "",
        "| told | "
        + " | ".join(f"entered {c}" if c != NONE else "no calyx" for c in cols)
        + " | followed | entered the stone's calyx | successes (the stone reached, wherever it was) |",
        "|---|" + "---:|" * (len(cols) + 3),
    ]
    for told, row in result["told"].items():
        lines.append(
            f"| {told} | "
            + " | ".join(str(row["entered"][c]) for c in cols)
            + f" | **{row['followed']}** of {row['episodes']} | {row['entered_stone_calyx']} | {row['successes']} |"
        )
    lines += [
        "",
        f"Followed the instruction in {result['followed_all']} of {result['episodes_all']} episodes. "
        "The lumens (each counted once): "
        + "; ".join(f"{n} {LUMEN_KINDS[k]}" for k, n in result["lumens"].items())
        + ".",
        "",
        "Per drawn target (rows: told; entered " + " / ".join(cols) + "):",
        "",
    ]
    for drawn, rows in result["by_drawn_target"].items():
        lines.append(
            f"- stone in the {drawn} calyx: "
            + "; ".join(f"told {t}: " + " / ".join(str(row[c]) for c in cols) for t, row in rows.items())
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="endowam-analyze instruction_probe",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", type=Path, help="a pretrained_model folder (lerobot-eval --policy.path)")
    who.add_argument(
        "--policy-type", help="a registered policy type built without weights (lerobot-eval --policy.type)"
    )
    p.add_argument(
        "--out", type=Path, required=True, help="writes <out> (JSON) and <out> with .md (the table)"
    )
    p.add_argument(
        "--work-dir",
        type=Path,
        default=Path("outputs/instruction_probe"),
        help="lerobot-eval's output folders, one per told calyx (default outputs/instruction_probe)",
    )
    p.add_argument("--episodes", type=positive_int, default=32, help="seeds per told calyx")
    p.add_argument("--seed", type=int, default=3000, help="first development seed (3000+)")
    p.add_argument("--batch-size", type=positive_int, default=8, help="lerobot-eval --eval.batch_size")
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--policy-option",
        type=policy_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="lerobot-eval --policy.KEY=VALUE in every run, recorded in the table (repeatable; e.g. "
        "use_amp=false: float32 where the CPU only emulates bfloat16)",
    )
    p.add_argument(
        "--threads",
        type=positive_int,
        default=os.cpu_count() or 1,
        help="torch/OpenMP threads of the lerobot-eval runs (one at a time)",
    )
    args = p.parse_args(argv)
    if args.out.suffix != ".json":
        p.error(f"--out must name a .json file, got {args.out}")
    if args.checkpoint is not None and not (args.checkpoint / "model.safetensors").is_file():
        p.error(f"--checkpoint {args.checkpoint} holds no model.safetensors (a pretrained_model folder)")
    from lerobot_endowam.benchmark.runner import cpu_description, log_tail, run_jobs

    name = str(args.checkpoint) if args.checkpoint is not None else args.policy_type
    try:
        options = tuple(args.policy_option)
        runs = probe_runs(args.work_dir, args.episodes, args.seed, args.batch_size, options)
        if options:  # checked by LeRobot's parser now, not in each of the three runs
            from lerobot_endowam.policies.loading import policy_config

            policy_type = args.policy_type or json.loads((args.checkpoint / "config.json").read_text()).get(
                "type"
            )
            policy_config(policy_type, args.checkpoint, options)
        stamp = {
            "policy": os.path.abspath(name) if args.checkpoint is not None else name,
            "episodes": args.episodes,
            "seed": args.seed,
            "batch_size": args.batch_size,
            "device": args.device,
            "policy_options": list(options),
        }
        claim_work_dir(args.work_dir, stamp)
    except ValueError as e:
        p.error(str(e))
    spec = PolicySpec("probe", name, None, args.policy_type or "", "baseline")
    jobs = probe_jobs(runs, spec, args.checkpoint, args.device, args.work_dir)
    run_jobs(jobs, parallel=1, desc="instruction probe", cpus=args.threads)
    failed = [j for j in jobs if j.status == "failed"]
    if failed:
        for j in failed:
            print(f"{j.name} failed; the end of {j.log}:\n{log_tail(j.log)}")
        return 1
    result = tabulate(
        {run.instruction_target: run.episodes() for run in runs},
        seeds=list(range(args.seed, args.seed + args.episodes)),
    )
    # Named as given, an absolute path relative to here (no machine paths in results).
    result["policy"] = (
        os.path.relpath(name) if args.checkpoint is not None and args.checkpoint.is_absolute() else name
    )
    who = f"--checkpoint {result['policy']}" if args.checkpoint is not None else f"--policy-type {name}"
    result["policy_options"] = list(options)
    # Outcomes of the same seeds differ between CPUs; runs reused from the work folder were made
    # wherever that folder's probe ran.
    result["machine"] = cpu_description() if args.device == "cpu" else f"device {args.device}"
    result["command"] = (
        f"endowam-analyze instruction_probe {who} --episodes {args.episodes} --seed {args.seed}"
        + "".join(f" --policy-option {o}" for o in options)
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    md = markdown(result, f"Which calyx {result['policy']} enters when told each one")
    args.out.with_suffix(".md").write_text(md)
    print(md, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
