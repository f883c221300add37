"""The result tables and figures a reader sees, generated from results/benchmark.json.

The README and docs/benchmark.md hold the tables between markers (`<!-- endowam:NAME -->` ...
`<!-- /endowam:NAME -->`); `python -m lerobot_endowam.benchmark.report` rewrites them from the JSON
and `--check` fails where a committed table differs from what the JSON gives. Nothing in them is
typed by hand.

Table 1 holds only the rows evaluated under the whole viewpoint protocol (the same trials, seeds
and roll offsets over 360 degrees for every row); other rows go to a separate, labelled table.
Each row says what the policy uses beyond the frame and the instruction, and its budget is its
whole lineage (`meta.rows.<name>.lineage`: every training stage's steps, the wall time of data and
training, the CPU). Every rate carries its 95 % Wilson score interval.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

from .catalog import BY_NAME, EVAL_SEED
from .runner import CONFIGS

PROTOCOL_TRIALS = 32  # episodes per procedure: the viewpoint protocol's roll offsets span 360 degrees
Z95 = 1.959963984540054  # the two-sided 95 % normal quantile
MARKER = re.compile(
    r"(<!-- endowam:(?P<name>[a-z0-9_]+) -->\n)(?P<body>.*?)(<!-- /endowam:(?P=name) -->)", re.S
)
GENERATED_FILES = ("README.md", "docs/benchmark.md")
TASK_NAMES = {"ureteroscopy": "ureteroscopy", "esophagoscopy": "esophagoscopy", "ercp": "ERCP"}


def wilson(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a success rate, in percent."""
    if trials <= 0:
        raise ValueError(f"a rate needs at least one trial, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must lie in 0..{trials}, got {successes}")
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return 100 * max(0.0, centre - half), 100 * min(1.0, centre + half)


def _counts(results: dict, name: str, tasks: tuple[str, ...]) -> dict[str, tuple[int, int]]:
    per = results["per_policy"][name]
    return {t: (per[t]["success"], per[t]["trials"]) for t in tasks}


def _pooled(counts: dict[str, tuple[int, int]]) -> tuple[int, int]:
    """Successes and trials over every procedure (the average's episodes)."""
    return sum(k for k, _ in counts.values()), sum(n for _, n in counts.values())


def on_protocol(results: dict, name: str) -> bool:
    """Whether `name` was evaluated on the whole protocol: the same 32 seeds per procedure from the
    protocol's first seed (their roll offsets span 360 degrees)."""
    per = results.get("per_policy", {}).get(name)
    if not per:
        return False
    want = list(range(EVAL_SEED, EVAL_SEED + PROTOCOL_TRIALS))
    return all(per.get(t, {}).get("seeds") == want for t in results["meta"]["tasks"])


def _rate(k: int, n: int) -> str:
    lo, hi = wilson(k, n)
    return f"{100 * k / n:.1f} ({lo:.0f}-{hi:.0f})"


def _lineage(results: dict, name: str) -> dict | None:
    """The row's lineage: its own record, else its checkpoint card's (endowam_recipe.json, which
    endowam-benchmark copies to `meta.rows.<name>.recipe`), completed where a card leaves a field out."""
    row = results["meta"].get("rows", {}).get(name, {})
    lineage = row.get("lineage") or (row.get("recipe") or {}).get("lineage")
    return None if lineage is None else complete_lineage(lineage, row)


def complete_lineage(lineage: dict, row: dict) -> dict:
    """A lineage with every field the tables read. A card written by endowam-recipe records seconds
    per stage and the beta of each on-policy build; what the policy reads comes from its config."""
    out = dict(lineage)
    stages = [dict(s) for s in lineage.get("stages", [])]
    for s in stages:
        if "minutes" not in s:
            s["minutes"] = round((s.get("train_seconds") or s.get("build_seconds") or 0.0) / 60, 1)
    out["stages"] = stages
    out.setdefault("expert_in_data_loop", any(s["kind"] == "data" and s.get("beta") for s in stages))
    if "uses" not in out:
        config = Path(str(row.get("checkpoint", ""))) / "config.json"
        if not config.is_file():
            return {**out, "uses": ["?"], "wall_minutes": sum(s["minutes"] for s in stages)}
        uses = config_uses(json.loads(config.read_text()))
        out["uses"] = uses + (["privileged expert in the data loop"] if out["expert_in_data_loop"] else [])
    out.setdefault("wall_minutes", round(sum(s["minutes"] for s in stages), 1))
    out.setdefault("cpu", (row.get("recipe") or {}).get("cpu"))
    return out


def label(results: dict, name: str) -> str:
    """The row's name; a checkpoint evaluated in another env version than its data's says so."""
    lineage = _lineage(results, name)
    if lineage and lineage.get("label"):
        text = lineage["label"]
    else:
        text = BY_NAME[name].label if name in BY_NAME else name
    trained = results["meta"].get("rows", {}).get(name, {}).get("trained_env_version")
    if trained is not None and trained != results["meta"].get("env_version", "v0"):
        text += f" (trained on {trained} data)"
    return text


def uses(results: dict, name: str) -> str:
    """What the policy uses beyond the frame and the instruction: its lineage's record, else what its
    training config reads ("?" when neither says)."""
    lineage = _lineage(results, name)
    if lineage is not None:
        return ", ".join(lineage["uses"]) or "nothing"
    spec = BY_NAME.get(name)
    if spec is None or spec.made_by:
        return "?"  # a checkpoint made outside the benchmark: its data loop is not recorded here
    if spec.config is None:
        return "state" if spec.policy_type == "lumen_servo" else "?"
    return ", ".join(config_uses(json.loads((CONFIGS / spec.config).read_text())["policy"])) or "nothing"


def config_uses(policy: dict) -> list[str]:
    """The inputs beyond the frame and the instruction a policy config reads, and its training aids."""
    out = []
    if policy.get("use_state") or "observation.state" in policy.get("input_features", {}):
        out.append("state")
    if policy.get("map_conditioning"):
        out.append("own region map at inference")
    if policy.get("map_teacher_forcing"):
        out.append("teacher forcing")
    return out


def budget(results: dict, name: str) -> str:
    """The whole lineage's training steps x batch, its stages and its wall time (data + training),
    and the --policy.KEY=VALUE options the row was evaluated with."""
    options = results["meta"].get("rows", {}).get(name, {}).get("policy_options")
    text = _budget(results, name)
    return f"{text}; evaluated with {', '.join(options)}" if options else text


def _budget(results: dict, name: str) -> str:
    lineage = _lineage(results, name)
    if lineage is None:
        row = results["meta"].get("rows", {}).get(name, {})
        if not row.get("steps"):
            spec = BY_NAME.get(name)
            return "no training" if spec is not None and spec.config is None else "—"
        fine_tune = (row.get("recipe") or {}).get("fine_tuned_from")
        return f"{row['steps']:,} x {row['batch_size']}" + (" (last stage only)" if fine_tune else "")
    if not lineage["steps"]:
        return "no training"
    trains = [s for s in lineage["stages"] if s["kind"] == "train"]
    stages = f", {len(trains)} stages" if len(trains) > 1 else ""
    return f"{lineage['steps']:,} x {lineage['batch_size']}{stages}; {_hours(lineage['wall_minutes'])}"


def _hours(minutes: float) -> str:
    h, m = divmod(round(minutes), 60)
    return f"{h} h {m:02d} min" if h else f"{m} min"


def table1(results: dict) -> str:
    """The rows on the whole protocol, best average first, and the privileged expert for reference."""
    tasks = tuple(results["meta"]["tasks"])
    names = [n for n in results["table1"] if on_protocol(results, n)]
    names.sort(key=lambda n: -_pooled(_counts(results, n, tasks))[0])
    head = [
        "policy",
        "uses beyond frame + instruction",
        *(TASK_NAMES.get(t, t) for t in tasks),
        "average",
        "lumen loss / wall / timeout",
        "training (whole lineage)",
    ]
    lines = [_row(head), "|---|---|" + "---:|" * (len(tasks) + 1) + "---|---|"]
    for n in names:
        counts = _counts(results, n, tasks)
        k, trials = _pooled(counts)
        f = results["table1"][n]["failures"]
        lines.append(
            _row(
                [
                    label(results, n),
                    uses(results, n),
                    *(_rate(*counts[t]) for t in tasks),
                    f"**{_rate(k, trials)}**",
                    f"{f['lumen_loss']} / {f['wall_impaction']} / {f['timeout']}",
                    budget(results, n),
                ]
            )
        )
    expert = results.get("reference", {}).get("expert")
    if expert:
        oc = expert["outcomes"]
        k = sum(oc[t]["success"] for t in tasks)
        lines.append(
            _row(
                [
                    "*privileged expert (reference)*",
                    "the centreline and the target's pose",
                    *(_rate(oc[t]["success"], expert["trials"]) for t in tasks),
                    _rate(k, expert["trials"] * len(tasks)),
                    "",
                    "scripted",
                ]
            )
        )
    return "\n".join(lines) + "\n"


def off_protocol(results: dict) -> str:
    """The rows not evaluated on the whole protocol, which Table 1 does not hold."""
    tasks = tuple(results["meta"]["tasks"])
    names = [n for n in results["table1"] if not on_protocol(results, n)]
    if not names:
        return "Every row is on the whole protocol.\n"
    lines = [
        _row(
            [
                "policy",
                *(TASK_NAMES.get(t, t) for t in tasks),
                "average",
                "trials per procedure (seeds)",
                "training (last stage)",
            ]
        ),
        "|---|" + "---:|" * (len(tasks) + 1) + "---|---|",
    ]
    for n in names:
        counts = _counts(results, n, tasks)
        k, trials = _pooled(counts)
        seeds = results["per_policy"][n][tasks[0]]["seeds"]
        lines.append(
            _row(
                [
                    label(results, n),
                    *(_rate(*counts[t]) for t in tasks),
                    _rate(k, trials),
                    f"{len(seeds)} ({seeds[0]}-{seeds[-1]})",
                    budget(results, n),
                ]
            )
        )
    return "\n".join(lines) + "\n"


def table2(results: dict) -> str:
    """The full model against its ablations, where both were trained at one budget on the protocol."""
    from .tables import FULL, NO_AUGMENTATION, NO_GROUNDING

    if not on_protocol(results, FULL):
        return "Not measured: the full model has no row on the whole protocol.\n"
    full = _lineage(results, FULL)
    matched = [
        n
        for n in (NO_GROUNDING, NO_AUGMENTATION)
        if on_protocol(results, n)
        and full is not None
        and (_lineage(results, n) or {}).get("steps") == full["steps"]
    ]
    if not matched:
        return (
            "Not measured at a matched budget: no ablation has a row on the whole protocol at the full "
            "model's budget (the ablation rows above are from a 300-step run on 12 trials).\n"
        )
    tasks = tuple(results["meta"]["tasks"])
    lines = [
        _row(["model", *(TASK_NAMES.get(t, t) for t in tasks), "average", "change (points)"]),
        "|---|" + "---:|" * (len(tasks) + 2),
    ]
    base = results["table1"][FULL]["average"]
    for n in (FULL, *matched):
        counts = _counts(results, n, tasks)
        k, trials = _pooled(counts)
        lines.append(
            _row(
                [
                    label(results, n),
                    *(_rate(*counts[t]) for t in tasks),
                    _rate(k, trials),
                    f"{results['table1'][n]['average'] - base:+.1f}",
                ]
            )
        )
    return "\n".join(lines) + "\n"


def table3(results: dict) -> str:
    """Zero-shot success (mean over procedures, %) under each shift, with its 95 % interval."""
    shifts, tasks = list(results["meta"]["shifts"]), tuple(results["meta"]["tasks"])
    lines = [
        _row(["policy", *(s.replace("_", " ") for s in shifts), "average"]),
        "|---|" + "---:|" * (len(shifts) + 1),
    ]
    for n, by_shift in results.get("table3", {}).items():
        cells = []
        for s in shifts:
            r = by_shift.get(s)
            k = None if r is None else sum(round(r[t] * r["trials"] / 100) for t in tasks)
            cells.append("—" if r is None else _rate(k, len(tasks) * r["trials"]))
        lines.append(_row([label(results, n), *cells, f"{by_shift.get('average', 0.0):.1f}"]))
    expert = results.get("reference", {}).get("expert_zero_shot") or {}
    if expert:
        cells = []
        for s in shifts:
            r = expert.get(s)
            cells.append(
                "—"
                if r is None
                else _rate(
                    sum(r["outcomes"][t]["success"] for t in r["outcomes"]), r["trials"] * len(r["outcomes"])
                )
            )
        lines.append(_row(["*privileged expert (reference)*", *cells, f"{expert.get('average', 0.0):.1f}"]))
    return "\n".join(lines) + "\n"


def table4(results: dict) -> str:
    """Parameters and control frequency, each row as the run that evaluated it timed it."""
    lines = [
        _row(["policy", "parameters", "trainable", "actions/s", "inference (ms)", "threads"]),
        "|---|---:|---:|---:|---:|---:|",
    ]
    for n, r in results.get("table4", {}).items():
        lines.append(
            _row(
                [
                    label(results, n),
                    f"{r['params'] / 1e6:.2f}M",
                    f"{r['trainable_params'] / 1e6:.2f}M",
                    f"{r['actions_per_s']:.0f}",
                    f"{r['inference_ms']:.1f}",
                    str(r["threads"]),
                ]
            )
        )
    return "\n".join(lines) + "\n"


def lineages(results: dict) -> str:
    """Every Table 1 row's stages, in order: what it trained on, for how long, where."""
    lines = [
        _row(["policy", "stages (steps x batch, minutes)", "CPU", "privileged expert drives data"]),
        "|---|---|---|---|",
    ]
    for n in results["table1"]:
        lineage = _lineage(results, n)
        if lineage is None or not on_protocol(results, n):
            continue
        stages = []
        for st in lineage["stages"]:
            if st["kind"] == "train":
                extra = f", {'; '.join(st['overrides'])}" if st.get("overrides") else ""
                pick = f"; {st['pick']}" if st.get("pick") else ""
                stages.append(
                    f"{st['name']}: {st['steps']:,} x {st['batch_size']} from {st['from']}{extra} "
                    f"({st['minutes']:g}{pick})"
                )
            else:
                stages.append(f"data {st['name']} ({st['minutes']:g})")
        lines.append(
            _row(
                [
                    label(results, n),
                    " → ".join(stages) or "none",
                    lineage["cpu"] or "—",
                    "yes" if lineage["expert_in_data_loop"] else "no",
                ]
            )
        )
    return "\n".join(lines) + "\n"


def data_header(results: dict) -> str:
    """What the Table 1 rows were trained on and how they were evaluated."""
    rows = [n for n in results["table1"] if on_protocol(results, n)]
    first = {}
    for n in rows:
        for s in (_lineage(results, n) or {}).get("stages", []):
            if s["kind"] == "data" and s["name"].startswith("EndoMotion"):
                first.setdefault(s.get("fingerprint"), (s, []))[1].append(label(results, n))
                break
    data = (
        "; ".join(
            (f"`{fp}` ({s['frames']:,} frames, {s['source']})" if fp else s["source"]) + f": {', '.join(who)}"
            for fp, (s, who) in first.items()
        )
        or "each row's `meta.rows.<name>.dataset`"
    )
    meta = results["meta"]
    version = meta.get("env_version", "v0")
    return (
        f"Evaluation: `lerobot-eval` on Endoscope-{version}, {PROTOCOL_TRIALS} episodes per procedure (env seeds "
        f"{EVAL_SEED}-{EVAL_SEED + PROTOCOL_TRIALS - 1}, roll offsets over 360 degrees), rates in % with "
        f"95 % Wilson intervals. Expert data of the rows (EndoMotion build fingerprint): {data}. "
        "DAgger rows add on-policy builds; every stage is in `meta.rows.<name>.lineage` of "
        f"`results/benchmark.json` (results as of {meta['date'][:10]}).\n"
    )


def markdown(results: dict) -> str:
    """A benchmark run's tables.md: every table of this module under its heading."""
    meta = results["meta"]
    machine = meta.get("machine", "?")
    parts = [
        f"# EndoWAM benchmark ({meta.get('profile', '?')} profile)",
        "",
        f"Machine: {machine}; date {meta.get('date', '?')}.",
        "",
        data_header(results),
        "## Table 1: success under the viewpoint protocol",
        "",
        table1(results),
        "## Rows not on the whole protocol",
        "",
        off_protocol(results),
        "## Table 2: ablations",
        "",
        table2(results),
    ]
    if results.get("table3"):
        parts += ["## Table 3: zero-shot shifts", "", table3(results)]
    if results.get("table4"):
        parts += ["## Table 4: parameters and control frequency", "", table4(results)]
    return "\n".join(parts)


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


SECTIONS = {
    "table1": table1,
    "table1_header": data_header,
    "lineages": lineages,
    "off_protocol": off_protocol,
    "table2": table2,
    "table3": table3,
    "table4": table4,
}


def sections(results: dict) -> dict[str, str]:
    return {name: make(results) for name, make in SECTIONS.items()}


def fill(text: str, generated: dict[str, str], source: str = "the file") -> str:
    """`text` with every marked section replaced by its generated body; an unknown marker name is
    refused (a typo would otherwise leave a hand-typed table in place)."""
    unknown = sorted({m["name"] for m in MARKER.finditer(text)} - set(generated))
    if unknown:
        raise ValueError(f"{source} has markers for unknown tables {unknown}; known: {sorted(generated)}")
    return MARKER.sub(lambda m: m[1] + generated[m["name"]] + m[4], text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lerobot_endowam.benchmark.report",
        description="Rewrite the result tables in the README and docs from results/benchmark.json "
        "(between <!-- endowam:NAME --> markers), or check that they match it.",
    )
    parser.add_argument("--results", type=Path, default=Path("results/benchmark.json"))
    parser.add_argument(
        "--files",
        type=Path,
        nargs="*",
        default=[Path(f) for f in GENERATED_FILES],
        help="pages whose marked tables to rewrite (none: only the tables.md beside --results)",
    )
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 where a table differs")
    parser.add_argument(
        "--figures",
        type=Path,
        default=Path("results"),
        help="where to draw table1.png and learning_curve.png (not with --check)",
    )
    parser.add_argument(
        "--curves",
        type=Path,
        default=Path("results/learning_curve.json"),
        help="the learning curves the shipped lineages are drawn from",
    )
    args = parser.parse_args(argv)
    if not args.results.is_file():
        parser.error(f"{args.results} does not exist; run endowam-benchmark first or pass --results")
    results = json.loads(args.results.read_text())
    generated = sections(results)
    stale = []
    for path in args.files:
        if not path.is_file():
            parser.error(f"{path} does not exist")
        text = path.read_text()
        if not MARKER.search(text):
            parser.error(f"{path} holds no <!-- endowam:NAME --> markers")
        new = fill(text, generated, str(path))
        if new != text:
            stale.append(path)
            if not args.check:
                path.write_text(new)
    tables_md = args.results.parent / "tables.md"  # the benchmark's own Markdown beside its results
    if tables_md.is_file() and tables_md.read_text() != markdown(results):
        stale.append(tables_md)
        if not args.check:
            tables_md.write_text(markdown(results))
    if args.check:
        for path in stale:
            print(
                f"{path}: its tables differ from {args.results}; run python -m lerobot_endowam.benchmark.report"
            )
        return 1 if stale else 0
    from .figures import lineage_figure, table1_figure

    drawn = [table1_figure(results, args.figures / "table1.png")]
    if args.curves.is_file():
        drawn.append(lineage_figure(json.loads(args.curves.read_text()), args.figures / "learning_curve.png"))
    print(f"updated {', '.join(map(str, stale)) or 'nothing'}; drew {', '.join(map(str, drawn))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
