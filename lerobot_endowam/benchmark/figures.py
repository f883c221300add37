"""The figures a user compares: Table 1 with its 95 % intervals, and the shipped models' lineages.

`table1_figure` draws the rows of Table 1 (report.table1: the whole protocol only);
`lineage_figure` draws the learning curves of the runs each shipped checkpoint descends from,
stage after stage on one step axis, with the dev-seed success's 95 % interval as error bars.
The record of every run is `learning_curve.plot` (docs/experiments.md shows it).
"""

from __future__ import annotations

from pathlib import Path

from .report import TASK_NAMES, label, on_protocol, wilson

# Each shipped checkpoint and the learning-curve runs (results/learning_curve.json) of its lineage,
# in training order; the last run's checkpoint at `step` is the shipped one.
SHIPPED_LINEAGES: dict[str, tuple[tuple[str, ...], int]] = {
    "checkpoints/endowam_small": (("endowam_clean",), 6000),
    "checkpoints/endowam_small_dagger": (("endowam", "endowam_dagger"), 8400),
    "checkpoints/endowam_small_map_dagger": (
        ("endowam_map_cond", "endowam_map_teacher", "endowam_map_dagger"),
        10400,
    ),
    "checkpoints/endowam_small_map_dagger3": (
        (
            "endowam_map_cond",
            "endowam_map_teacher",
            "endowam_map_dagger",
            "endowam_map_dagger2",
            "endowam_map_dagger3",
        ),
        16400,
    ),
}


def _figure(size: tuple[float, float]):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)  # no pyplot: no global backend state
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


def table1_figure(results: dict, path: Path, names: list[str] | None = None) -> Path:
    """Success per procedure and on average for each Table 1 row (or each of `names`), with 95 %
    Wilson intervals."""
    import numpy as np

    tasks = tuple(results["meta"]["tasks"])
    on = all(on_protocol(results, n) for n in names) if names else True
    names = list(names) if names else [n for n in results["table1"] if on_protocol(results, n)]
    per = results["per_policy"]
    names.sort(key=lambda n: sum(per[n][t]["success"] for t in tasks))
    cols = [*tasks, "average"]
    fig = _figure((9.5, 0.55 * len(names) + 1.8))
    ax = fig.subplots()
    height = 0.8 / len(cols)
    y = np.arange(len(names))
    for i, col in enumerate(cols):
        k = [
            sum(per[n][t]["success"] for t in tasks) if col == "average" else per[n][col]["success"]
            for n in names
        ]
        trials = [
            sum(per[n][t]["trials"] for t in tasks) if col == "average" else per[n][col]["trials"]
            for n in names
        ]
        rate = [100 * a / b for a, b in zip(k, trials, strict=True)]
        lo_hi = [wilson(a, b) for a, b in zip(k, trials, strict=True)]
        err = np.clip(
            [
                [r - lo for r, (lo, _) in zip(rate, lo_hi, strict=True)],
                [hi - r for r, (_, hi) in zip(rate, lo_hi, strict=True)],
            ],
            0,
            None,
        )
        ax.barh(
            y + (i - (len(cols) - 1) / 2) * height,
            rate,
            height,
            xerr=err,
            capsize=2,
            label=TASK_NAMES.get(col, col),
            edgecolor="black" if col == "average" else None,
            linewidth=0.6,
        )
    ax.set_yticks(y, [label(results, n) for n in names], fontsize=8)
    title = (
        "Table 1: success under the viewpoint protocol (32 episodes per procedure)"
        if on
        else ("success (rows not on the whole protocol)")
    )
    ax.set(xlabel="success % (95 % Wilson interval)", xlim=(0, 100), title=title)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def lineage_figure(curves: dict, path: Path) -> Path:
    """Held-out action accuracy and dev-seed success along each shipped checkpoint's lineage."""
    import numpy as np

    fig = _figure((13, 4.6))
    ax_acc, ax_dev = fig.subplots(1, 2)
    items = list(SHIPPED_LINEAGES.items())
    for i, (ship, (runs, step)) in enumerate(items):
        missing = [r for r in runs if r not in curves]
        if missing:
            raise ValueError(f"the learning curves hold no run {missing} of {ship}'s lineage")
        points = []
        for run in runs:
            for s, row in sorted((int(s), row) for s, row in curves[run]["checkpoints"].items()):
                if points and s <= points[-1][0]:
                    continue  # a later stage's run starts where its base stopped
                points.append((s, row))
        points = [(s, row) for s, row in points if s <= step]
        steps = [s for s, _ in points]
        acc = [
            sum(row["offline"][f"acc_{a}"] for a in ("insertion", "roll", "bending")) / 3 for _, row in points
        ]
        k = [sum(t["success"] for t in row["closed_loop"]["per_task"].values()) for _, row in points]
        n = [sum(t["trials"] for t in row["closed_loop"]["per_task"].values()) for _, row in points]
        rate = [100 * a / b for a, b in zip(k, n, strict=True)]
        bounds = [wilson(a, b) for a, b in zip(k, n, strict=True)]
        err = np.clip(
            [
                [r - lo for r, (lo, _) in zip(rate, bounds, strict=True)],
                [hi - r for r, (_, hi) in zip(rate, bounds, strict=True)],
            ],
            0,
            None,
        )
        name, color = ship.split("/")[-1], f"C{i}"
        # A lineage that another one continues is drawn by that one; its checkpoint keeps its star.
        continued = any(other[: len(runs)] == runs and len(other) > len(runs) for _, (other, _) in items)
        if not continued:
            ax_acc.plot(steps, acc, "-o", ms=3, color=color)
            ax_dev.errorbar(steps, rate, yerr=err, fmt="-o", ms=3, capsize=2, color=color)
        ax_acc.plot([steps[-1]], [acc[-1]], "*", ms=13, color=color, label=name, zorder=3)
        ax_dev.plot([steps[-1]], [rate[-1]], "*", ms=13, color=color, label=name, zorder=3)
    ax_acc.set(
        xlabel="training step (whole lineage)",
        ylabel="accuracy, mean of the 3 axes",
        title="offline: held-out episodes",
        ylim=(0, 1),
    )
    ax_dev.set(
        xlabel="training step (whole lineage)",
        ylabel="success % (95 % Wilson interval)",
        title="closed loop: development seeds (stars: the shipped checkpoints)",
        ylim=(0, 100),
    )
    for ax in (ax_acc, ax_dev):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    return _save(fig, path)


def rollout_strip(video: Path, path: Path, frames: int = 8) -> Path:
    """`frames` evenly spaced frames of a rollout video side by side (the picture at the top of the README)."""
    import av
    import numpy as np

    video = Path(video)
    if not video.is_file():
        raise FileNotFoundError(
            f"{video} does not exist; endowam-benchmark writes one rollout video per "
            "procedure and policy to its results' videos/"
        )
    with av.open(str(video)) as container:
        images = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    if len(images) < frames:
        raise ValueError(f"{video} holds {len(images)} frames, fewer than the {frames} asked for")
    picks = np.linspace(0, len(images) - 1, frames).round().astype(int)
    fig = _figure((1.6 * frames, 1.9))
    for ax, i in zip(fig.subplots(1, frames), picks, strict=True):
        ax.imshow(images[i])
        ax.set_title(f"step {i}", fontsize=8)
        ax.axis("off")
    fig.tight_layout(pad=0.3)
    return _save(fig, path)
