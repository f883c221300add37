"""What `endowam-benchmark` runs: the policies of the paper's tables and the size of a run.

A policy is a `configs/<file>.json` training config (or none, for the classical servo) plus the
CPU-sizing overrides a profile applies on top of it. Every learned policy trains on the same
dataset build for the same steps and batch (the matched protocol of `configs/README.md`); the
overrides only shrink the two baselines whose default networks do not train on a CPU in hours,
and they are written into the results next to every number they produced.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot_env_endoscope.procedures import PROCEDURES, SHIFTS

EVAL_SEED = 1000  # the viewpoint protocol's first seed (lerobot-eval --seed); training never uses 1000-1999
TRAIN_SEED = 0  # first env seed of the dataset build


@dataclass(frozen=True)
class PolicySpec:
    """One row of the tables.

    name: the key in results/benchmark.json (`table1[name]`).
    config: training config under configs/ (None: nothing to train, `policy_type` is built as is).
    dataset: "augmented" (the 8-roll build) or "unaugmented" (the --rolls 1 build, ablation).
    block: "baseline" (Table 1's upper block) or "endowam" (the lower block).
    needs: what the machine must have to run it ("" = a CPU is enough).
    cpu_overrides: extra lerobot-train flags on a CPU-only machine (recorded in the results).
    made_by: a command outside the benchmark that makes its checkpoint ("" = lerobot-train of
        `config`); such a row is only evaluated, from `--checkpoint NAME=PATH`.
    """

    name: str
    label: str
    config: str | None
    policy_type: str
    block: str
    dataset: str = "augmented"
    needs: str = ""
    cpu_overrides: tuple[str, ...] = ()
    made_by: str = ""


POLICIES: tuple[PolicySpec, ...] = (
    PolicySpec("lumen_servo", "Lumen servo (classical, no training)", None, "lumen_servo", "baseline"),
    PolicySpec(
        "diffusion",
        "Diffusion Policy",
        "diffusion.json",
        "diffusion",
        "baseline",
        # LeRobot's default U-Net (263M parameters, 100 DDPM steps) is out of reach on a CPU:
        # a 3-stage 64/128/256 U-Net and 10 DDIM steps at inference keep the same policy family.
        cpu_overrides=(
            "--policy.down_dims=[64,128,256]",
            "--policy.noise_scheduler_type=DDIM",
            "--policy.num_inference_steps=10",
        ),
    ),
    PolicySpec(
        "act",
        "ACT",
        "act.json",
        "act",
        "baseline",
        cpu_overrides=(
            "--policy.dim_model=256",
            "--policy.dim_feedforward=1024",
            "--policy.n_encoder_layers=2",
        ),
    ),
    PolicySpec(
        "pi05",
        "pi0.5 (from lerobot/pi05_base)",
        "pi05.json",
        "pi05",
        "baseline",
        needs="a CUDA GPU and Hub access (lerobot/pi05_base, google/paligemma-3b-pt-224)",
    ),
    PolicySpec("endowam_cg", "EndoWAM-CG (regress future OBBs)", "endowam_cg.json", "endowam", "endowam"),
    PolicySpec(
        "endowam_fg_gen",
        "EndoWAM-FG-Gen (crops in the video target)",
        "endowam_fg_gen.json",
        "endowam",
        "endowam",
    ),
    PolicySpec(
        "endowam_eg", "EndoWAM-EG (explicit input grounding)", "endowam_eg.json", "endowam", "endowam"
    ),
    PolicySpec(
        "endowam",
        "EndoWAM FG, behaviour cloning (the paper's training)",
        "endowam_small.json",
        "endowam",
        "endowam",
    ),
    PolicySpec(
        "endowam_dagger",
        "EndoWAM FG, realistic labels + DAgger (1 iteration)",
        "endowam_small_dagger.json",
        "endowam",
        "endowam",
        made_by="endowam-recipe endowam_small_dagger",
    ),
    PolicySpec(
        "endowam_map_dagger",
        "EndoWAM FG + region map + DAgger (1 iteration)",
        "endowam_small_map_dagger.json",
        "endowam",
        "endowam",
        made_by="endowam-recipe endowam_small_map_dagger",
    ),
    PolicySpec(
        "endowam_map_dagger3",
        "EndoWAM FG + region map + DAgger (3 iterations)",
        "endowam_small_map_dagger3.json",
        "endowam",
        "endowam",
        made_by="endowam-recipe endowam_small_map_dagger3",
    ),
    PolicySpec("endowam_none", "EndoWAM w/o Grounding DiT", "endowam_none.json", "endowam", "ablation"),
    PolicySpec(
        "endowam_noaug",
        "EndoWAM w/o viewpoint augmentation",
        "endowam_noaug.json",
        "endowam",
        "ablation",
        dataset="unaugmented",
    ),
    PolicySpec(
        "endowam_cosmos2b",
        "EndoWAM, Cosmos-Predict2.5-2B preset",
        "endowam_cosmos2b.json",
        "endowam",
        "endowam",
        needs="a CUDA GPU and Hub access (nvidia/Cosmos-Predict2.5-2B)",
    ),
)
BY_NAME = {p.name: p for p in POLICIES}
# The table rows of the full model and its two ablations (Table 2), and the zero-shot policies (Table 3).
FULL, NO_GROUNDING, NO_AUGMENTATION = "endowam", "endowam_none", "endowam_noaug"
FLOOR = "lumen_servo"  # the classical baseline every learned policy must beat, in every table
BEST = "endowam_map_dagger3"  # the best shipped checkpoint (checkpoints/endowam_small_map_dagger3)
ZERO_SHOT_POLICIES = (FULL, BEST, FLOOR)
# The rows whose first rollout per procedure is copied to the results' videos/ (every row's videos
# stay in its lerobot-eval folder).
VIDEO_POLICIES = (FULL, BEST, FLOOR)


@dataclass(frozen=True)
class Profile:
    """The size of one benchmark run (every field is a flag of `endowam-benchmark`)."""

    name: str
    episodes_per_task: int  # expert trajectories per procedure in the dataset build
    steps: int  # lerobot-train steps, the same for every learned policy
    batch_size: int
    trials: int  # lerobot-eval episodes per procedure (the protocol: 32)
    zero_shot_trials: int  # per procedure and shift
    speed_steps: int  # env steps timed per policy for Table 4
    tasks: tuple[str, ...] = PROCEDURES
    shifts: tuple[str, ...] = SHIFTS
    num_workers: int = 2  # lerobot-train data-loader workers


PROFILES = {
    # The whole chain at toy size: numbers without meaning (policies barely trained).
    "quick": Profile(
        "quick",
        episodes_per_task=2,
        steps=20,
        batch_size=4,
        trials=2,
        zero_shot_trials=1,
        speed_steps=24,
        num_workers=0,
    ),
    # The demo (scripts/demo.sh names its policies and checkpoint).
    "demo": Profile(
        "demo", episodes_per_task=4, steps=300, batch_size=16, trials=8, zero_shot_trials=0, speed_steps=40
    ),
    # Every policy a CPU can train, at a size a CPU finishes in about an hour.
    "cpu": Profile(
        "cpu", episodes_per_task=6, steps=300, batch_size=16, trials=12, zero_shot_trials=3, speed_steps=120
    ),
    # The paper's matched protocol (configs/README.md): for a GPU machine.
    "full": Profile(
        "full",
        episodes_per_task=170,
        steps=30000,
        batch_size=32,
        trials=32,
        zero_shot_trials=32,
        speed_steps=200,
        num_workers=4,
    ),
}


def select(names: list[str] | None, checkpoints: tuple[str, ...] = ()) -> list[PolicySpec]:
    """The PolicySpecs named (when None: all the benchmark can make, plus the `made_by` rows given
    in `checkpoints`), in table order; unknown names, and a named `made_by` row without its
    checkpoint, fail clearly."""
    if not names:
        return [p for p in POLICIES if not p.made_by or p.name in checkpoints]
    missing = [n for n in names if n in BY_NAME and BY_NAME[n].made_by and n not in checkpoints]
    if missing:
        n = missing[0]
        raise ValueError(
            f"{n} is made by {BY_NAME[n].made_by}, not by the benchmark: evaluate it with "
            f"--checkpoint {n}=<its pretrained_model folder>."
        )
    unknown = [n for n in names if n not in BY_NAME]
    if unknown:
        raise ValueError(f"Unknown policy {unknown}; choose from {', '.join(BY_NAME)}.")
    return [p for p in POLICIES if p.name in names]
