"""The paper's Tables 1-4 from the benchmark's evaluation folders: JSON, Markdown and a bar chart.

`table1[name]` is success % per procedure and their mean, the failure counts summed over the
procedures and `trials` (episodes per procedure). Table 2 is the full model against its two
ablations, Table 3 zero-shot success per shift, Table 4 parameters and control frequency.
"""

from __future__ import annotations

from pathlib import Path

from .catalog import BY_NAME, FLOOR, FULL, NO_AUGMENTATION, NO_GROUNDING

FAILURES = ("lumen_loss", "wall_impaction", "timeout")


def success_row(per_task: dict, tasks: tuple[str, ...]) -> dict:
    """One Table 1 row from `runner.read_eval`'s per-procedure counts."""
    row: dict = {t: round(100.0 * per_task[t]["success"] / per_task[t]["trials"], 1) for t in tasks}
    row["average"] = round(sum(row[t] for t in tasks) / len(tasks), 1)
    row["failures"] = {k: sum(per_task[t]["outcomes"][k] for t in tasks) for k in FAILURES}
    trials = {per_task[t]["trials"] for t in tasks}
    if len(trials) != 1:
        raise ValueError(f"procedures were evaluated with different trial counts {trials}")
    row["trials"] = trials.pop()
    return row


def table2(table1: dict) -> dict:
    """The full model and its ablations, with the change in average success (points), and the
    classical servo as the floor."""
    if FULL not in table1:
        return {}
    out = {FULL: {**table1[FULL], "delta_average": 0.0}}
    for name in (NO_GROUNDING, NO_AUGMENTATION, FLOOR):
        if name in table1:
            out[name] = {**table1[name], "delta_average": round(table1[name]["average"] - table1[FULL]["average"], 1)}
    return out


def table3(zero_shot: dict[str, dict[str, dict]], tasks: tuple[str, ...]) -> dict:
    """policy -> shift -> Table 1 row of that shift, plus "average": the mean over the shifts."""
    out = {}
    for policy, shifts in zero_shot.items():
        rows = {shift: success_row(per_task, tasks) for shift, per_task in shifts.items()}
        if rows:
            rows["average"] = round(sum(r["average"] for r in rows.values()) / len(rows), 1)
        out[policy] = rows
    return out


# ---------------------------------------------------------------------------------------- output
def _label(name: str) -> str:
    return BY_NAME[name].label if name in BY_NAME else name


def _fmt(value: float | None) -> str:
    return "—" if value is None else f"{value:.1f}"


def merge(previous: dict, new: dict) -> dict:
    """`new` results on top of `previous` ones: the rows of the policies `new` ran replace theirs,
    every other row stays (with its own `meta.rows` entry: commit, dataset, budget, commands)."""
    if not previous:
        return new
    old_tasks, new_tasks = previous.get("meta", {}).get("tasks"), new["meta"]["tasks"]
    if old_tasks is not None and list(old_tasks) != list(new_tasks):
        raise ValueError(f"it holds rows for the procedures {old_tasks}, this run has {new_tasks}; "
                         "write this run to another --output-dir")
    out = dict(new)
    for key in ("table1", "per_policy", "table3", "table4"):
        out[key] = {**previous.get(key, {}), **new.get(key, {})}
    for name in new.get("table1", {}):  # a re-evaluated learned policy's old zero-shot row was another checkpoint's
        learned = BY_NAME.get(name) is not None and BY_NAME[name].config is not None
        if learned and name not in new.get("table3", {}):
            out["table3"].pop(name, None)
    rows = {**_rows_of(previous), **new["meta"].get("rows", {})}
    # Table 2 compares the ablations with the full model at the same budget only.
    budget = {n: (r.get("steps"), r.get("batch_size")) for n, r in rows.items()}
    out["table2"] = {n: r for n, r in table2(out["table1"]).items() if n == FLOOR or budget.get(n) == budget.get(FULL)}
    out["reference"] = {**previous.get("reference", {}), **{k: v for k, v in new.get("reference", {}).items() if v}}
    out["meta"] = {**new["meta"], "rows": rows}
    return out


def _rows_of(results: dict) -> dict:
    """`meta.rows` of a results file; one written before rows existed gets them from its run's meta."""
    meta = results.get("meta", {})
    rows = dict(meta.get("rows", {}))
    for name in results.get("table1", {}):
        if name not in rows:
            commands = [c for job, c in meta.get("commands", {}).items() if job in (f"train {name}", f"eval {name}")]
            rows[name] = {k: meta.get(k) for k in ("commit", "date", "profile", "steps", "batch_size", "trials")}
            rows[name].update(commands=commands, dataset=meta.get("dataset"))
    return rows


def _budget(results: dict, name: str) -> str:
    """The row's training budget, where its checkpoint comes from, and the --policy.KEY=VALUE options
    it was evaluated with (e.g. float32 on a CPU that emulates bfloat16)."""
    row = results["meta"].get("rows", {}).get(name, {})
    options = row.get("policy_options")
    run_with = f"run with {', '.join(options)}" if options else ""
    if not row.get("steps"):
        return run_with or "—"
    budget = f"{row['steps']} x {row['batch_size']}"
    base = row.get("recipe", {}).get("fine_tuned_from", {}).get("recipe")
    if base:  # a fine-tune (DAgger): its base's training counts too
        budget = f"{base['steps']} x {base['batch_size']} + {budget}"
    checkpoint = str(row.get("checkpoint") or "")
    if checkpoint:  # one committed under checkpoints/ ships with the repo; another was evaluated from its run
        budget += " (shipped)" if checkpoint.startswith("checkpoints/") else " (its run's checkpoint)"
    return budget + (f", {run_with}" if run_with else "")


def markdown(results: dict) -> str:
    """results/benchmark.json as the paper's tables (GitHub Markdown)."""
    meta, tasks = results["meta"], tuple(results["meta"]["tasks"])
    lines = [f"# EndoWAM benchmark ({meta['profile']} profile)", "", _meta_lines(meta), ""]
    t1 = results["table1"]
    lines += ["## Table 1: success (%) under unseen roll offsets (viewpoint protocol)", "",
              "| policy | " + " | ".join(tasks) + " | average | lumen loss | wall impaction | timeout | trials "
              "| steps x batch |", "|---|" + "---:|" * (len(tasks) + 6)]
    for block in ("baseline", "endowam", "ablation"):
        for name, row in t1.items():
            if BY_NAME.get(name) and BY_NAME[name].block == block:
                f = row["failures"]
                lines.append(f"| {_label(name)} | " + " | ".join(_fmt(row[t]) for t in tasks)
                             + f" | **{_fmt(row['average'])}** | {f['lumen_loss']} | {f['wall_impaction']} | "
                             f"{f['timeout']} | {row['trials']} | {_budget(results, name)} |")
    if "expert" in results.get("reference", {}):
        ex = results["reference"]["expert"]
        lines.append("| *privileged expert (reference)* | " + " | ".join(_fmt(ex[t]) for t in tasks)
                     + f" | {_fmt(ex['average'])} | | | | {ex['trials']} | |")
    for name, why in meta.get("not_run", {}).items():
        lines.append(f"| {_label(name)} | not run here: needs {why} |" + " |" * (len(tasks) + 5))
    if results["table2"]:
        lines += ["", "## Table 2: ablations (average success %, change against the full model)", "",
                  "| model | " + " | ".join(tasks) + " | average | change |", "|---|" + "---:|" * (len(tasks) + 2)]
        for name, row in results["table2"].items():
            lines.append(f"| {_label(name)} | " + " | ".join(_fmt(row[t]) for t in tasks)
                         + f" | {_fmt(row['average'])} | {row['delta_average']:+.1f} |")
    if results["table3"]:
        shifts = list(meta["shifts"])
        lines += ["", "## Table 3: zero-shot success (%) under shifts outside the training ranges "
                  "(mean over procedures)", "", "| policy | " + " | ".join(shifts) + " | average |",
                  "|---|" + "---:|" * (len(shifts) + 1)]
        for name, rows in results["table3"].items():
            lines.append(f"| {_label(name)} | " + " | ".join(_fmt(rows[s]["average"]) if s in rows else "—"
                                                            for s in shifts) + f" | {_fmt(rows.get('average'))} |")
        expert = results.get("reference", {}).get("expert_zero_shot") or {}
        if expert:
            lines.append("| *privileged expert (reference)* | " + " | ".join(
                _fmt(expert[s]["average"]) if s in expert else "—" for s in shifts) + f" | {_fmt(expert['average'])} |")
            lines += ["", "The privileged expert under each shift, per procedure (% of "
                      f"{next(r['trials'] for k, r in expert.items() if k != 'average')} protocol trials): a shift "
                      "it cannot solve would measure an infeasible task, not a policy.", "",
                      "| shift | " + " | ".join(tasks) + " |", "|---|" + "---:|" * len(tasks)]
            lines += [f"| {s} | " + " | ".join(_fmt(expert[s][t]) for t in tasks) + " |" for s in shifts if s in expert]
    if results["table4"]:
        lines += ["", "## Table 4: parameters and control frequency (each row as the run that "
                  "evaluated it measured it; its machine is `meta.rows.<policy>.machine`)", "",
                  "| policy | parameters | trainable | control frequency (actions/s) | inference (ms) | device |",
                  "|---|---:|---:|---:|---:|---|"]
        for name, row in results["table4"].items():
            lines.append(f"| {_label(name)} | {row['params'] / 1e6:.2f}M | {row['trainable_params'] / 1e6:.2f}M | "
                         f"{row['actions_per_s']:.1f} | {row['inference_ms']:.1f} | {row['device']} "
                         f"({row['threads']} thread{'s' if row['threads'] != 1 else ''}) |")
    return "\n".join(lines) + "\n"


def _meta_lines(meta: dict) -> str:
    return "\n".join([
        f"- machine: {meta['machine']}; date {meta['date']}; total {meta['seconds'] / 60:.1f} min",
        f"- data: {meta['dataset']['repo_id']} at {meta['dataset']['root']} ({meta['dataset'].get('episodes', '?')} "
        f"episodes, {meta['dataset'].get('frames', '?')} frames); trajectories from env seeds "
        f"{meta['train_seed']}+, {meta['episodes_per_task']} per procedure",
        "- training: the `steps x batch` column; every row keeps the commit, dataset, budget and commands of "
        "the run that produced it in `meta.rows`",
        f"- evaluation: lerobot-eval, seeds from {meta['eval_seed']} per procedure (roll offset from the seed), "
        "the `trials` column",
        "- commands: `commands` in benchmark.json",
    ])


def bar_chart(table1: dict, tasks: tuple[str, ...], path: Path) -> Path:
    """Grouped bars: success per procedure and the average, one group per policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = list(table1)
    cols = [*tasks, "average"]
    x = np.arange(len(names))
    width = 0.8 / len(cols)
    fig, ax = plt.subplots(figsize=(max(6.0, 1.1 * len(names) + 2), 3.8), dpi=120)
    for i, col in enumerate(cols):
        ax.bar(x + (i - (len(cols) - 1) / 2) * width, [table1[n][col] for n in names], width, label=col,
               edgecolor="black" if col == "average" else None, linewidth=0.6)
    ax.set_xticks(x, [_label(n).split(" (")[0] for n in names], rotation=25, ha="right", fontsize=8)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title("Table 1: success under unseen roll offsets")
    ax.legend(fontsize=7, ncols=len(cols), loc="upper left")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
