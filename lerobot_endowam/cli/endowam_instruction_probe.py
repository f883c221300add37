"""`endowam-instruction-probe`: does a policy go into the calyx its instruction names?

    endowam-instruction-probe --checkpoint DIR --out results/instruction/NAME.json [--episodes 32] [--seed 3000]
    endowam-instruction-probe --policy-type lumen_servo --out ...   # a policy built as is, no checkpoint
    endowam-instruction-probe --checkpoint DIR --policy-option use_amp=false --out ...   # float32 on a CPU
                                                                  # without bfloat16 arithmetic

Runs lerobot-eval on the same ureteroscopy development seeds once per calyx, each time with the
instruction naming that calyx (`--env.instruction_target`), and tabulates from the env's outcome
log which calyx the tip entered. Writes <out> (JSON) and <out> with .md; each lerobot-eval run
lands in --work-dir (a finished one is kept and reused, so an interrupted probe resumes). See
lerobot_endowam/benchmark/instruction_probe.py.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from lerobot_endowam.cli.args import policy_option, positive_int


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--checkpoint", type=Path, help="a pretrained_model folder (lerobot-eval --policy.path)")
    who.add_argument("--policy-type", help="a registered policy type built without weights (lerobot-eval --policy.type)")
    p.add_argument("--out", type=Path, required=True, help="writes <out> (JSON) and <out> with .md (the table)")
    p.add_argument("--work-dir", type=Path, default=Path("outputs/instruction_probe"),
                   help="lerobot-eval's output folders, one per told calyx (default outputs/instruction_probe)")
    p.add_argument("--episodes", type=positive_int, default=32, help="seeds per told calyx")
    p.add_argument("--seed", type=int, default=3000, help="first development seed (3000+)")
    p.add_argument("--batch-size", type=positive_int, default=8, help="lerobot-eval --eval.batch_size")
    p.add_argument("--device", default="cpu")
    p.add_argument("--policy-option", type=policy_option, action="append", default=[], metavar="KEY=VALUE",
                   help="lerobot-eval --policy.KEY=VALUE in every run, recorded in the table (repeatable; e.g. "
                        "use_amp=false: float32 where the CPU only emulates bfloat16)")
    p.add_argument("--threads", type=positive_int, default=os.cpu_count() or 1,
                   help="torch/OpenMP threads of the lerobot-eval runs (one at a time)")
    args = p.parse_args(argv)
    if args.out.suffix != ".json":
        p.error(f"--out must name a .json file, got {args.out}")
    if args.checkpoint is not None and not (args.checkpoint / "model.safetensors").is_file():
        p.error(f"--checkpoint {args.checkpoint} holds no model.safetensors (a pretrained_model folder)")
    from lerobot_endowam.benchmark import instruction_probe as ip
    from lerobot_endowam.benchmark.catalog import PolicySpec
    from lerobot_endowam.benchmark.runner import cpu_description, log_tail, run_jobs

    name = str(args.checkpoint) if args.checkpoint is not None else args.policy_type
    try:
        options = tuple(args.policy_option)
        runs = ip.probe_runs(args.work_dir, args.episodes, args.seed, args.batch_size, options)
        if options:  # checked by LeRobot's parser now, not in each of the three runs
            from lerobot_endowam.benchmark.policy_speed import policy_config

            policy_type = args.policy_type or json.loads((args.checkpoint / "config.json").read_text()).get("type")
            policy_config(policy_type, args.checkpoint, options)
        stamp = {"policy": os.path.abspath(name) if args.checkpoint is not None else name,
                 "episodes": args.episodes, "seed": args.seed, "batch_size": args.batch_size,
                 "device": args.device, "policy_options": list(options)}
        ip.claim_work_dir(args.work_dir, stamp)
    except ValueError as e:
        p.error(str(e))
    spec = PolicySpec("probe", name, None, args.policy_type or "", "baseline")
    jobs = ip.probe_jobs(runs, spec, args.checkpoint, args.device, args.work_dir)
    run_jobs(jobs, parallel=1, desc="instruction probe", cpus=args.threads)
    failed = [j for j in jobs if j.status == "failed"]
    if failed:
        for j in failed:
            print(f"{j.name} failed; the end of {j.log}:\n{log_tail(j.log)}")
        return 1
    result = ip.tabulate({run.instruction_target: run.episodes() for run in runs},
                         seeds=list(range(args.seed, args.seed + args.episodes)))
    # Named as given, an absolute path relative to here (no machine paths in results).
    result["policy"] = os.path.relpath(name) if args.checkpoint is not None and args.checkpoint.is_absolute() else name
    who = f"--checkpoint {result['policy']}" if args.checkpoint is not None else f"--policy-type {name}"
    result["policy_options"] = list(options)
    # Outcomes of the same seeds differ between CPUs; runs reused from the work folder were made
    # wherever that folder's probe ran.
    result["machine"] = cpu_description() if args.device == "cpu" else f"device {args.device}"
    result["command"] = f"endowam-instruction-probe {who} --episodes {args.episodes} --seed {args.seed}" + "".join(
        f" --policy-option {o}" for o in options)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    md = ip.markdown(result, f"Which calyx {result['policy']} enters when told each one")
    args.out.with_suffix(".md").write_text(md)
    print(md, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
