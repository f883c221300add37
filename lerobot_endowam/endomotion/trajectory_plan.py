"""Which trajectories a build makes: tasks x slots, their seeds, and the shard that owns each.

Seeds. The evaluation protocol owns env seeds 1000-1999 (`lerobot-eval --seed 1000`,
`endowam-expert --seed 1000`; protocol.py gives seed n the roll offset of n mod 32). Training data
never uses them. Slot j (0 <= j < N, N = episodes per task) of every task tries the env seeds
S + j, S + j + N, S + j + 2N, ... (at most MAX_ATTEMPTS), keeping the first rollout the expert
completes successfully, so a build with seed S and N slots uses seeds in [S, S + MAX_ATTEMPTS N)
and refuses any overlap with the evaluation range. The default S = 0 allows up to N = 250.
Each task reads the same seed numbers; the procedures make different lumens of them.

Shards. The slots are ordered (slot 0 of every task, then slot 1, ...) and slot i belongs to shard
i mod n of "--shard I/n" (0 <= I < n). Shards are disjoint, independent builds whose union is the
unsharded build; LeRobot's merge tool joins them.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_env_endoscope.procedures import PROCEDURES, TARGET_CHOICES, check_task

EVAL_SEEDS = range(1000, 2000)
MAX_ATTEMPTS = 4


@dataclass(frozen=True)
class Slot:
    task: str
    index: int  # j: the slot within its task
    seeds: tuple[int, ...]  # the env seeds to try, in order
    target: str | None = None  # the target placed in the seed's lumen (None: the seed's own draw)

    @property
    def name(self) -> str:
        return f"{self.task}-{self.index:05d}" + (f"-{self.target}" if self.target else "")


def parse_shard(spec: str | None) -> tuple[int, int]:
    """'I/N' -> (I, N) with 0 <= I < N; None -> (0, 1)."""
    if spec is None:
        return 0, 1
    try:
        i, n = (int(v) for v in spec.split("/"))
    except ValueError:
        raise ValueError(f"--shard must look like I/N (e.g. 0/4), got {spec!r}") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard I/N needs N >= 1 and 0 <= I < N, got {spec!r}")
    return i, n


def check_seeds(seed: int, episodes_per_task: int) -> range:
    """The seed range a build uses; raises if it touches the evaluation seeds."""
    if seed < 0:
        raise ValueError(f"--seed must be >= 0, got {seed}")
    used = range(seed, seed + MAX_ATTEMPTS * episodes_per_task)
    if used.start < EVAL_SEEDS.stop and EVAL_SEEDS.start < used.stop:
        raise ValueError(
            f"seeds {used.start}-{used.stop - 1} (seed {seed}, {episodes_per_task} episodes per task, up to "
            f"{MAX_ATTEMPTS} attempts each) overlap the evaluation seeds {EVAL_SEEDS.start}-{EVAL_SEEDS.stop - 1}; "
            f"use a seed with seed + {MAX_ATTEMPTS} * episodes <= {EVAL_SEEDS.start}, or >= {EVAL_SEEDS.stop}"
        )
    return used


def slots(
    tasks: list[str],
    episodes_per_task: int,
    seed: int,
    shard: tuple[int, int] = (0, 1),
    every_target: bool = False,
) -> list[Slot]:
    """The slots of one shard, in build order. `every_target`: each slot once per target of its
    procedure (TARGET_CHOICES: the three calyces, the two lesions, the one papilla), the same seeds
    each time, so one anatomy is recorded with each instruction."""
    if episodes_per_task < 1:
        raise ValueError(f"--episodes-per-task must be >= 1, got {episodes_per_task}")
    if not tasks:
        raise ValueError(f"no tasks given; choose from {', '.join(PROCEDURES)}")
    for t in tasks:
        check_task(t)
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"duplicate tasks in {tasks}")
    check_seeds(seed, episodes_per_task)
    n = episodes_per_task
    targets = {t: TARGET_CHOICES[t] if every_target else (None,) for t in tasks}
    ordered = [
        Slot(t, j, tuple(seed + j + a * n for a in range(MAX_ATTEMPTS)), target)
        for j in range(n)
        for t in tasks
        for target in targets[t]
    ]
    i, count = shard
    return [s for k, s in enumerate(ordered) if k % count == i]
