"""The paper's Tables 1-4 from the benchmark's evaluation folders, and the results file they merge into.

`table1[name]` is success % per procedure and their mean, the failure counts summed over the
procedures and `trials` (episodes per procedure). Table 2 is the full model against its two
ablations, Table 3 zero-shot success per shift, Table 4 parameters and control frequency. Their
Markdown and figures are report.py's and figures.py's.
"""

from __future__ import annotations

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
            out[name] = {
                **table1[name],
                "delta_average": round(table1[name]["average"] - table1[FULL]["average"], 1),
            }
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


# ------------------------------------------------------------------------------- results file
def merge(previous: dict, new: dict) -> dict:
    """`new` results on top of `previous` ones: the rows of the policies `new` ran replace theirs,
    every other row stays (with its own `meta.rows` entry: commit, dataset, budget, commands)."""
    if not previous:
        return new
    old_tasks, new_tasks = previous.get("meta", {}).get("tasks"), new["meta"]["tasks"]
    if old_tasks is not None and list(old_tasks) != list(new_tasks):
        raise ValueError(
            f"it holds rows for the procedures {old_tasks}, this run has {new_tasks}; "
            "write this run to another --output-dir"
        )
    old_version = previous.get("meta", {}).get("env_version", "v0")
    new_version = new["meta"].get("env_version", "v0")
    if old_version != new_version:
        raise ValueError(
            f"it holds rows evaluated on the env's {old_version}, this run is on {new_version}; "
            "write this run to another --output-dir"
        )
    out = dict(new)
    for key in ("table1", "per_policy", "table3", "table4"):
        out[key] = {**previous.get(key, {}), **new.get(key, {})}
    old_rows = _rows_of(previous)
    # A learned policy re-evaluated from another checkpoint: its old zero-shot row was the other one's.
    for name in new.get("table1", {}):
        learned = BY_NAME.get(name) is not None and BY_NAME[name].config is not None
        same = old_rows.get(name, {}).get("checkpoint") == new["meta"].get("rows", {}).get(name, {}).get(
            "checkpoint"
        )
        if learned and name not in new.get("table3", {}) and not (same and old_rows[name].get("checkpoint")):
            out["table3"].pop(name, None)
    rows = {**old_rows, **new["meta"].get("rows", {})}
    for name, row in new["meta"].get("rows", {}).items():  # the same checkpoint keeps its recorded lineage
        old = old_rows.get(name, {})
        if "lineage" in old and "lineage" not in row and old.get("checkpoint") == row.get("checkpoint"):
            rows[name] = {**row, "lineage": old["lineage"]}
    # Table 2 compares the ablations with the full model at the same budget only.
    budget = {n: (r.get("steps"), r.get("batch_size")) for n, r in rows.items()}
    out["table2"] = {
        n: r for n, r in table2(out["table1"]).items() if n == FLOOR or budget.get(n) == budget.get(FULL)
    }
    out["reference"] = {
        **previous.get("reference", {}),
        **{k: v for k, v in new.get("reference", {}).items() if v},
    }
    out["meta"] = {**new["meta"], "rows": rows}
    return out


def _rows_of(results: dict) -> dict:
    """`meta.rows` of a results file; one written before rows existed gets them from its run's meta."""
    meta = results.get("meta", {})
    rows = dict(meta.get("rows", {}))
    for name in results.get("table1", {}):
        if name not in rows:
            commands = [
                c for job, c in meta.get("commands", {}).items() if job in (f"train {name}", f"eval {name}")
            ]
            rows[name] = {
                k: meta.get(k) for k in ("commit", "date", "profile", "steps", "batch_size", "trials")
            }
            rows[name].update(commands=commands, dataset=meta.get("dataset"))
    return rows
