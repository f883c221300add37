"""Training recipes: the datasets, the ordered stages and the pick that make a shipped checkpoint.

A recipe file (`recipes/<name>.json`) holds

- `build`: the options every EndoMotion build of the recipe shares (rolls, bins, the labels'
  detector noise, target distance and wall stop, worker processes), DAgger aggregates included;
- `datasets`: the training build and the held-out build (`repo_id`, `episodes_per_task`, `seed`);
- `dev`: the development seeds every stage's learning curve and the dev-best pick use (3000+,
  never the evaluation protocol's 1000-1999);
- `stages`: in order, each a `train` stage (lerobot-train from a `config` file or fine-tuning the
  last checkpoint of the stage named in `from`) or a `dagger` stage (on-policy rollouts driven by
  the `from` stage's last checkpoint, labelled and merged after that stage's data, then a
  fine-tune on the aggregate), with its lerobot-train `overrides`, `steps`, `batch_size`,
  `save_freq` and `seed`; the last stage says which of its checkpoints ships (`pick`: `last`, or
  `dev_best`, the most successes on the dev seeds) and where (`ship`, default `<work-dir>/ship`).

`Recipe.plan` turns a recipe into the exact commands of every stage (`endowam-recipe --dry-run`
prints them); `run` executes them, resuming every stage and never overwriting the ship folder.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

PROCEDURES = ("ureteroscopy", "esophagoscopy", "ercp")
PROTOCOL_SEEDS = range(1000, 2000)  # the evaluation protocol's env seeds: no recipe builds or picks on them
KINDS = ("train", "dagger")
PICKS = ("last", "dev_best")
NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
OVERRIDE_KEY = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")
# lerobot-train flags a stage sets from its own fields (or --fast does): never an override.
OWNED_FLAGS = {
    "config_path": "config",
    "policy.path": "from",
    "resume": "the resume logic",
    "steps": "steps",
    "batch_size": "batch_size",
    "save_freq": "save_freq",
    "seed": "seed",
    "job_name": "job_name",
    "output_dir": "--work-dir",
    "dataset.repo_id": "the stage's data",
    "dataset.root": "the stage's data",
    "policy.compile_model": "--fast",
    "policy.use_amp": "--fast",
}
FAST_FLAGS = ("--policy.compile_model=true", "--policy.use_amp=true")
FLOAT32_FLAG = "--policy.use_amp=false"
SHIPPED_FILES = ("config.json", "model.safetensors", "train_config.json")  # and the processors
CARD = "endowam_recipe.json"
STAGE_RECORD = "endowam_stage.json"


class RecipeError(ValueError):
    """A recipe, a --set or a work folder that the command refuses, before any work."""


class StageError(RuntimeError):
    """A command of a stage failed; rerunning the same endowam-recipe command resumes."""


@dataclass
class Build:
    """Options every build of a recipe shares (endowam-build-dataset's flags)."""

    rolls: int = 8
    bins: int = 5
    detector_noise: str = "off"
    target_distance: str = "apparent"
    wall_stop: bool = True
    num_workers: int = 2
    env_version: str = "v0"  # the env the expert records in and the dev seeds run in (v1: canonical)


@dataclass
class Dataset:
    repo_id: str
    episodes_per_task: int
    seed: int


@dataclass
class Dev:
    episodes: int = 8
    seed: int = 3000


@dataclass
class Stage:
    name: str
    kind: str
    steps: int
    batch_size: int
    save_freq: int
    seed: int
    config: str | None = None  # a lerobot-train --config_path file, relative to the recipe's checkout
    from_: str | None = None  # the stage whose last checkpoint this one fine-tunes ("from" in the file)
    overrides: dict = field(default_factory=dict)  # lerobot-train flags without "--": value
    job_name: str | None = None
    fast: bool = False  # compiled blocks + bfloat16 autocast under --fast (a stage from a config)
    about: str = ""
    # dagger stages
    rollout_seed: int | None = None
    beta: float | None = None
    episodes_per_task: int | None = None
    tasks: list | None = None
    repo_id: str | None = None
    # the last stage
    pick: str | None = None
    ship: str | None = None


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _fields(cls) -> dict:
    return {("from" if f.name == "from_" else f.name): f for f in fields(cls)}


def _make(cls, data, where: str):
    """`cls` from a JSON object, refusing unknown and missing keys and values of the wrong type."""
    if not isinstance(data, dict):
        raise RecipeError(f"{where} must be a JSON object, got {type(data).__name__}")
    known = _fields(cls)
    if unknown := sorted(set(data) - set(known)):
        raise RecipeError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(known)})")
    kwargs = {}
    for key, f in known.items():
        if key not in data:
            if f.default is MISSING and f.default_factory is MISSING:
                raise RecipeError(f"{where}: missing key {key!r}")
            continue
        value, kind = data[key], str(f.type)
        ok = {
            "int": _is_int(value),
            "str": isinstance(value, str),
            "bool": isinstance(value, bool),
            "dict": isinstance(value, dict),
            "float": _is_int(value) or isinstance(value, float),
        }
        base = kind.split(" | ")[0]
        if not (ok.get(base, isinstance(value, list)) or (value is None and "None" in kind)):
            raise RecipeError(f"{where}: {key} must be {kind.replace(' | None', ' or null')}, got {value!r}")
        kwargs["from_" if key == "from" else key] = value
    return cls(**kwargs)


@dataclass
class Recipe:
    name: str
    path: Path
    stages: list[Stage]
    datasets: dict[str, Dataset]
    build: Build = field(default_factory=Build)
    dev: Dev = field(default_factory=Dev)
    description: str = ""
    reproduces: str | None = None
    raw: dict = field(default_factory=dict)  # the file's settings after --set, recorded in the lineage

    @property
    def root(self) -> Path:
        """The folder a recipe's `config` paths are relative to: the checkout (recipes/..) or the
        installed package (lerobot_endowam/recipes/.., which holds configs/ too)."""
        return self.path.resolve().parent.parent

    def stage(self, name: str) -> Stage:
        return next(s for s in self.stages if s.name == name)

    def chain(self, stage: Stage) -> list[Stage]:
        """The stage and the stages it descends from, first stage first."""
        out = [stage]
        while out[0].from_ is not None:
            out.insert(0, self.stage(out[0].from_))
        return out

    def step_offset(self, stage: Stage) -> int:
        """The steps the stage's weights have trained before it: its ancestors', each to its end."""
        return sum(s.steps for s in self.chain(stage)[:-1])


def find(name_or_path: str) -> Path:
    """A recipe file: a path to a .json, or a name in ./recipes or the installed package's recipes."""
    given = Path(name_or_path)
    if given.suffix == ".json" or len(given.parts) > 1:
        if not given.is_file():
            raise RecipeError(f"no recipe file {given}")
        return given
    if not NAME.fullmatch(name_or_path):
        raise RecipeError(
            f"a recipe name is letters, digits or _ (or give a path to a .json), got {name_or_path!r}"
        )
    places = [Path.cwd() / "recipes", Path(__file__).resolve().parent / "recipes"]
    for place in places:
        if (place / f"{name_or_path}.json").is_file():
            return place / f"{name_or_path}.json"
    known = sorted({p.stem for place in places if place.is_dir() for p in place.glob("*.json")})
    raise RecipeError(
        f"no recipe {name_or_path!r} (recipes: {', '.join(known) or 'none found'}; "
        "run from the checkout, where recipes/ is, or give the file's path)"
    )


def apply_set(data: dict, assignment: str) -> None:
    """One `--set KEY=VALUE` on the recipe's JSON: STAGE.FIELD, STAGE.overrides.FLAG,
    datasets.NAME.FIELD, build.FIELD or dev.FIELD; VALUE is read as JSON where it parses (4800,
    0.25, true, null), else as a string."""
    key, sep, text = assignment.partition("=")
    parts = key.split(".")
    if not sep or len(parts) < 2 or not all(parts):
        raise RecipeError(
            f"--set must be STAGE.FIELD=VALUE (or datasets.NAME.FIELD, build.FIELD, dev.FIELD), "
            f"got {assignment!r}"
        )
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    head, rest = parts[0], parts[1:]
    stages = {s.get("name"): s for s in data.get("stages", []) if isinstance(s, dict)}
    if head in ("build", "dev") and len(rest) == 1:
        target = data.setdefault(head, {})
    elif head == "datasets" and len(rest) == 2 and rest[0] in data.get("datasets", {}):
        target, rest = data["datasets"][rest[0]], rest[1:]
    elif head in stages and rest[0] == "overrides" and len(rest) > 1:
        target, rest = stages[head].setdefault("overrides", {}), [".".join(rest[1:])]
    elif head in stages and len(rest) == 1:
        target = stages[head]
    else:
        raise RecipeError(
            f"--set {key}: no such setting (stages: {', '.join(map(str, stages))}; sections: build, "
            f"dev, datasets.{'|'.join(data.get('datasets', {}))}; a stage's lerobot-train flag is "
            "STAGE.overrides.FLAG)"
        )
    target[rest[0]] = value


def load(name_or_path: str, sets: tuple[str, ...] = ()) -> Recipe:
    """The recipe, every `--set` applied, checked whole before anything runs."""
    path = find(name_or_path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise RecipeError(f"{path} is not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise RecipeError(f"{path} must hold a JSON object")
    for assignment in sets:
        apply_set(data, assignment)
    known = {"description", "reproduces", "build", "datasets", "dev", "stages"}
    if unknown := sorted(set(data) - known):
        raise RecipeError(f"{path}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    datasets = data.get("datasets")
    if not isinstance(datasets, dict) or set(datasets) != {"train", "heldout"}:
        raise RecipeError(f"{path}: datasets must hold exactly 'train' and 'heldout'")
    stages = data.get("stages")
    if not isinstance(stages, list) or not stages:
        raise RecipeError(f"{path}: stages must be a non-empty list")
    recipe = Recipe(
        name=path.stem,
        path=path,
        raw=data,
        description=data.get("description", ""),
        reproduces=data.get("reproduces"),
        build=_make(Build, data.get("build", {}), f"{path}: build"),
        dev=_make(Dev, data.get("dev", {}), f"{path}: dev"),
        datasets={k: _make(Dataset, v, f"{path}: datasets.{k}") for k, v in datasets.items()},
        stages=[
            _make(Stage, s, f"{path}: stage {i + 1} ({s.get('name', '?') if isinstance(s, dict) else s})")
            for i, s in enumerate(stages)
        ],
    )
    check(recipe)
    return recipe


def _seeds_clear(first: int, count: int, what: str, where: str) -> None:
    if first < 0:
        raise RecipeError(f"{where}: {what} must be >= 0, got {first}")
    last = first + count - 1
    if first <= PROTOCOL_SEEDS[-1] and last >= PROTOCOL_SEEDS[0]:
        raise RecipeError(
            f"{where}: {what} {first}-{last} reach the evaluation protocol's seeds 1000-1999; "
            "use seeds outside them (builds from 0, development seeds from 3000)"
        )


def check(recipe: Recipe) -> None:
    """Every rule of a recipe, with what to change."""
    p, b = recipe.path, recipe.build
    if b.rolls not in (1, 2, 4, 8):
        raise RecipeError(f"{p}: build.rolls must be 1, 2, 4 or 8, got {b.rolls}")
    if b.bins < 2:
        raise RecipeError(f"{p}: build.bins must be >= 2, got {b.bins}")
    if b.detector_noise not in ("off", "realistic"):
        raise RecipeError(f"{p}: build.detector_noise must be off or realistic, got {b.detector_noise!r}")
    if b.target_distance not in ("apparent", "depth"):
        raise RecipeError(f"{p}: build.target_distance must be apparent or depth, got {b.target_distance!r}")
    if b.env_version not in ("v0", "v1"):
        raise RecipeError(f"{p}: build.env_version must be v0 or v1, got {b.env_version!r}")
    if b.num_workers < 1:
        raise RecipeError(f"{p}: build.num_workers must be >= 1, got {b.num_workers}")
    for key, d in recipe.datasets.items():
        if d.episodes_per_task < 1:
            raise RecipeError(
                f"{p}: datasets.{key}.episodes_per_task must be >= 1, got {d.episodes_per_task}"
            )
        _seeds_clear(d.seed, d.episodes_per_task, "seeds", f"{p}: datasets.{key}")
    if recipe.dev.episodes < 1:
        raise RecipeError(f"{p}: dev.episodes must be >= 1, got {recipe.dev.episodes}")
    _seeds_clear(recipe.dev.seed, recipe.dev.episodes, "development seeds", f"{p}: dev")
    seen: list[str] = []
    for i, s in enumerate(recipe.stages):
        where, last = f"{p}: stage {s.name!r}", i == len(recipe.stages) - 1
        if not NAME.fullmatch(s.name) or s.name in ("build", "dev", "datasets", "ship"):
            raise RecipeError(
                f"{where}: a stage name is letters, digits or _ and none of build, dev, datasets, ship"
            )
        if s.name in seen:
            raise RecipeError(f"{where}: two stages have this name")
        if s.kind not in KINDS:
            raise RecipeError(f"{where}: kind must be train or dagger, got {s.kind!r}")
        for key in ("steps", "batch_size", "save_freq"):
            if getattr(s, key) < 1:
                raise RecipeError(f"{where}: {key} must be a positive integer, got {getattr(s, key)}")
        if s.save_freq > s.steps:
            raise RecipeError(
                f"{where}: save_freq ({s.save_freq}) is more than steps ({s.steps}): the run would save "
                "only its last checkpoint; give save_freq <= steps"
            )
        if s.seed < 0:
            raise RecipeError(f"{where}: seed must be >= 0, got {s.seed}")
        if (s.config is None) == (s.from_ is None):
            raise RecipeError(
                f"{where}: give exactly one of 'config' (a configs/<model>.json to train from) and "
                "'from' (the stage it fine-tunes)"
            )
        if s.kind == "dagger" and s.from_ is None:
            raise RecipeError(
                f"{where}: a dagger stage needs 'from': the stage whose last checkpoint drives its rollouts"
            )
        if s.from_ is not None and s.from_ not in seen:
            later = (
                " (it comes later: stages run in order)" if s.from_ in {t.name for t in recipe.stages} else ""
            )
            raise RecipeError(
                f"{where} starts from {s.from_!r}, which is no earlier stage of the recipe{later} "
                f"(earlier stages: {', '.join(seen) or 'none'})"
            )
        if s.config is not None and not (recipe.root / s.config).is_file():
            raise RecipeError(f"{where}: config file {s.config} not found under {recipe.root}")
        if s.fast and s.config is None:
            raise RecipeError(
                f"{where}: 'fast' belongs to a stage that trains from a config; a fine-tune keeps the "
                "precision its checkpoint was saved with"
            )
        for key, value in s.overrides.items():
            if not OVERRIDE_KEY.fullmatch(key):
                raise RecipeError(
                    f"{where}: override {key!r} is no lerobot-train flag (write it without '--', "
                    "e.g. policy.map_conditioning)"
                )
            if key in OWNED_FLAGS:
                raise RecipeError(
                    f"{where}: override {key!r} is set by the stage's {OWNED_FLAGS[key]}, not an override"
                )
            if not isinstance(value, str | int | float | bool):
                raise RecipeError(
                    f"{where}: override {key} must be a string, number or boolean, got {value!r}"
                )
        if s.job_name is not None and not NAME.fullmatch(s.job_name):
            raise RecipeError(f"{where}: job_name must be letters, digits or _, got {s.job_name!r}")
        dagger = {
            "rollout_seed": s.rollout_seed,
            "beta": s.beta,
            "episodes_per_task": s.episodes_per_task,
            "tasks": s.tasks,
            "repo_id": s.repo_id,
        }
        if s.kind == "dagger":
            if missing := [k for k in ("rollout_seed", "beta", "episodes_per_task") if dagger[k] is None]:
                raise RecipeError(f"{where}: a dagger stage needs {', '.join(missing)}")
            if not 0 <= s.beta <= 1:
                raise RecipeError(
                    f"{where}: beta (the share of steps the expert's command is executed) must be in "
                    f"[0, 1], got {s.beta}"
                )
            if s.episodes_per_task < 1:
                raise RecipeError(f"{where}: episodes_per_task must be >= 1, got {s.episodes_per_task}")
            _seeds_clear(s.rollout_seed, s.episodes_per_task, "rollout seeds", where)
            if s.tasks is not None and (not s.tasks or not all(t in PROCEDURES for t in s.tasks)):
                raise RecipeError(
                    f"{where}: tasks must name one or more of {', '.join(PROCEDURES)}, got {s.tasks}"
                )
        elif given := [k for k, v in dagger.items() if v is not None]:
            raise RecipeError(f"{where}: {', '.join(given)} belong to dagger stages only")
        if not last and (s.pick is not None or s.ship is not None):
            raise RecipeError(
                f"{where}: pick and ship belong to the last stage (a later stage starts from this one's "
                "last checkpoint)"
            )
        if s.pick is not None and s.pick not in PICKS:
            raise RecipeError(f"{where}: pick must be last or dev_best, got {s.pick!r}")
        seen.append(s.name)
    last = recipe.stages[-1]
    if stray := [s.name for s in recipe.stages if s not in recipe.chain(last)]:
        raise RecipeError(
            f"{p}: stage(s) {', '.join(stray)} are not in the last stage's lineage ({last.name} does not "
            "descend from them): each stage after the first starts from the one before it"
        )


# --- the commands -------------------------------------------------------------------------------------------


def _flag(key: str, value) -> str:
    return f"--{key}={str(value).lower() if isinstance(value, bool) else value}"


@dataclass
class Command:
    argv: list[str]
    env: dict = field(default_factory=dict)  # set for this command only (one torch thread)

    def __str__(self) -> str:
        return " ".join([*(f"{k}={v}" for k, v in self.env.items()), shlex.join(self.argv)])


@dataclass
class StagePlan:
    stage: Stage
    index: int
    dir: Path
    data: Path  # the dataset the stage trains on
    base: Path | None  # a dagger stage: the dataset its aggregate is merged after
    parent: Path | None  # the pretrained_model it starts from
    repo_id: str  # the --dataset.repo_id of `data`
    step_offset: int
    build: Command | None
    train: Command
    curve: Command
    state: str  # "starts", "resumes" or "done"

    @property
    def train_dir(self) -> Path:
        return self.dir / "train"

    def checkpoint(self, step: int | None = None) -> Path:
        return (
            self.train_dir
            / "checkpoints"
            / f"{self.stage.steps if step is None else step:06d}"
            / "pretrained_model"
        )


@dataclass
class Plan:
    recipe: Recipe
    work: Path
    curve_out: Path
    ship: Path
    fast: bool
    datasets: dict[str, Command]
    stages: list[StagePlan]


def _show(path: Path) -> str:
    """A path as the commands get it: relative to the working folder where it lies inside it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def _args(**options) -> list[str]:
    """`--key value` words, in the given order (key_name -> --key-name)."""
    return [w for k, v in options.items() for w in (f"--{k.replace('_', '-')}", str(v))]


def _build_args(b: Build) -> list[str]:
    words = _args(
        rolls=b.rolls,
        bins=b.bins,
        num_workers=b.num_workers,
        detector_noise=b.detector_noise,
        target_distance=b.target_distance,
    )
    words += [] if b.wall_stop else ["--no-wall-stop"]
    return words + ([] if b.env_version == "v0" else ["--env-version", b.env_version])


def _dataset_command(recipe: Recipe, root: Path, d: Dataset) -> Command:
    words = _args(root=root, repo_id=d.repo_id, episodes_per_task=d.episodes_per_task, seed=d.seed)
    return Command(["endowam-build-dataset", *words, *_build_args(recipe.build)])


def uses_amp(checkpoint: Path) -> bool:
    """Whether a saved pretrained_model runs under bfloat16 autocast (its config's use_amp)."""
    try:
        return bool(json.loads((checkpoint / "config.json").read_text()).get("use_amp"))
    except (OSError, json.JSONDecodeError) as e:
        raise RecipeError(f"could not read {checkpoint / 'config.json'}: {e}") from None


def _cpu_has_bfloat16() -> bool:
    from lerobot_endowam.precision import cpu_has_bfloat16

    return cpu_has_bfloat16()


def plan(
    recipe: Recipe,
    work: Path,
    fast: bool,
    curve_out: Path | None = None,
    ship: Path | None = None,
    has_bfloat16=None,
) -> Plan:
    """The commands of every stage under `work`. `fast`: compiled blocks + bfloat16 autocast for the
    stages that train from a config with `fast` set. `has_bfloat16` (a callable, asked only when a
    stage's starting checkpoint exists and runs under bfloat16): False makes that stage drive and
    fine-tune in float32, since a CPU without bfloat16 arithmetic only emulates it."""
    work = Path(work)
    curve_out = Path(curve_out) if curve_out is not None else work / "learning_curve"
    last = recipe.stages[-1]
    ship = Path(ship) if ship is not None else Path(last.ship) if last.ship is not None else work / "ship"
    w = _show(work)
    data_roots = {"train": Path(w) / "endomotion", "heldout": Path(w) / "heldout"}
    datasets = {k: _dataset_command(recipe, data_roots[k], recipe.datasets[k]) for k in ("train", "heldout")}
    plans: dict[str, StagePlan] = {}
    for i, s in enumerate(recipe.stages):
        d = Path(w) / s.name
        up = plans.get(s.from_) if s.from_ else None
        parent = up.checkpoint() if up else None
        float32 = (
            parent is not None
            and (parent / "config.json").is_file()
            and uses_amp(parent)
            and not (has_bfloat16 or _cpu_has_bfloat16)()
        )
        if s.kind == "dagger":
            data, base, repo = d / "aggregate", up.data, s.repo_id or f"local/endomotion_{s.name}"
            argv = [
                "endowam-build-dataset",
                *_args(root=data, repo_id=repo, episodes_per_task=s.episodes_per_task, seed=s.rollout_seed),
            ]
            argv += ["--tasks", *s.tasks] if s.tasks else []
            argv += [
                *_build_args(recipe.build),
                *_args(driver_policy=parent, driver_beta=s.beta, base_dataset=base),
            ]
            build = Command(argv + (["--driver-option", "use_amp=false"] if float32 else []))
        else:
            data, repo = (
                (up.data, up.repo_id) if up else (data_roots["train"], recipe.datasets["train"].repo_id)
            )
            base, build = None, None
        start = (
            [f"--config_path={_show(recipe.root / s.config)}"] if s.config else [f"--policy.path={parent}"]
        )
        flags = {
            "dataset.repo_id": repo,
            "dataset.root": str(data),
            "batch_size": s.batch_size,
            "num_workers": 1,
            "save_freq": s.save_freq,
            "log_freq": 100,
            "env_eval_freq": 0,
            "policy.device": "cpu",
            "policy.push_to_hub": False,
            "seed": s.seed,
            "job_name": s.job_name or f"{recipe.name}_{s.name}",
        }
        flags.update(s.overrides)
        extra = list(FAST_FLAGS) if fast and s.fast else [FLOAT32_FLAG] if float32 else []
        train = Command(
            [
                "lerobot-train",
                *start,
                *(_flag(k, v) for k, v in flags.items()),
                *extra,
                f"--steps={s.steps}",
                f"--output_dir={d / 'train'}",
            ],
            {"OMP_NUM_THREADS": "1"},
        )
        offset = recipe.step_offset(s)
        curve = Command(
            [
                *("python", "-m", "lerobot_endowam.cli.endowam_learning_curve"),
                *_args(
                    train_dir=d / "train",
                    heldout=data_roots["heldout"],
                    out=_show(curve_out),
                    episodes=recipe.dev.episodes,
                    seed=recipe.dev.seed,
                    work_dir=d / "learning_curve",
                    label=s.name,
                    step_offset=offset,
                ),
                *([] if recipe.build.env_version == "v0" else ["--env-version", recipe.build.env_version]),
            ],
            {"OMP_NUM_THREADS": "1"},
        )
        sp = StagePlan(s, i, d, data, base, parent, repo, offset, build, train, curve, "starts")
        sp.state = stage_state(sp)
        plans[s.name] = sp
    return Plan(recipe, Path(w), curve_out, ship, fast, datasets, list(plans.values()))


def resume_command(sp: StagePlan) -> Command:
    """lerobot-train continuing a stage from its last checkpoint, as its first part was configured."""
    last = sp.train_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    return Command(
        ["lerobot-train", f"--config_path={last}", "--resume=true", f"--steps={sp.stage.steps}"],
        {"OMP_NUM_THREADS": "1"},
    )


def stage_state(sp: StagePlan) -> str:
    """done (its last checkpoint is there), resumes (it has a checkpoint to continue from) or starts
    (no folder yet); a folder without a checkpoint is refused: it is never deleted."""
    if (sp.checkpoint() / "model.safetensors").is_file():
        return "done"
    if (sp.train_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json").is_file():
        return "resumes"
    if sp.train_dir.exists():
        raise RecipeError(
            f"stage {sp.stage.name}: {sp.train_dir} exists but holds no checkpoint to resume from (a "
            "training stopped before its first save); move it away and rerun (nothing is deleted)"
        )
    return "starts"


def _digest(path: Path) -> str:
    from lerobot_endowam.endomotion.fingerprint import file_digest

    return file_digest(path)


def check_ship(p: Plan) -> str | None:
    """None when the ship folder is free, "shipped" when it holds a checkpoint of the last stage's
    own run (nothing left to ship); another folder's weights are refused (nothing is overwritten)."""
    ship = p.ship
    if not ship.exists():
        return None
    if not ship.is_dir():
        raise RecipeError(f"the ship folder {ship} is a file; pass --ship <dir>")
    weights = ship / "model.safetensors"
    if not weights.is_file():
        if any(ship.iterdir()):
            raise RecipeError(
                f"the ship folder {ship} holds other files and no checkpoint; pass --ship <dir> or move "
                "it away (nothing is overwritten)"
            )
        return None
    ckpts = p.stages[-1].train_dir / "checkpoints"
    ours = (
        {_digest(m) for m in ckpts.glob("[0-9]*/pretrained_model/model.safetensors")}
        if ckpts.is_dir()
        else set()
    )
    if _digest(weights) in ours:
        return "shipped"
    raise RecipeError(
        f"the ship folder {ship} already holds other weights (not a checkpoint of this run's "
        f"{p.stages[-1].stage.name} stage); pass --ship <dir> or move it away (nothing is overwritten)"
    )


def dry_run_lines(p: Plan) -> list[str]:
    """What `--dry-run` prints: every stage's exact commands, in order, with its state."""
    r = p.recipe
    lines = [f"# recipe {r.name} ({_show(r.path)}): work dir {p.work}, fast {'on' if p.fast else 'off'}"]
    lines += [f"# {r.description}"] if r.description else []
    lines += ["# datasets (a finished build is found and left alone)", *map(str, p.datasets.values())]
    for sp in p.stages:
        s = sp.stage
        source = s.config if s.config else f"{s.from_}'s last checkpoint"
        lines.append(
            f"# stage {sp.index + 1}/{len(p.stages)} {s.name} ({s.kind}, from {source}, {s.steps} x "
            f"{s.batch_size}, steps {sp.step_offset}-{sp.step_offset + s.steps} of the lineage): {sp.state}"
        )
        if sp.build is not None:
            lines.append(str(sp.build))
        if sp.state != "done":
            lines.append(str(sp.train if sp.state == "starts" else resume_command(sp)))
        lines.append(str(sp.curve))
    last = p.stages[-1]
    pick = last.stage.pick or "last"
    how = (
        f"the checkpoint of {last.stage.name} with the most successes on dev seeds {r.dev.seed}-"
        f"{r.dev.seed + r.dev.episodes - 1}"
        if pick == "dev_best"
        else f"{last.checkpoint()}"
    )
    lines.append(f"# pick {pick}: {how} -> ship {p.ship} (weights, config, processors, train config, {CARD})")
    return lines


# --- running ------------------------------------------------------------------------------------------------


class Runner:
    """Runs a plan's commands, stage by stage, with timestamped progress lines."""

    def __init__(self, make_plan, invocation: str, log=print):
        """`make_plan()`: the plan as the folders stand now; asked again before each stage, whose
        starting checkpoint (and so its precision) exists only once the stage before it has run."""
        self.make_plan, self.invocation, self.log = make_plan, invocation, log
        self.p = make_plan()
        self.env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
        self.env.setdefault("MUJOCO_GL", "egl")

    def stamp(self, message: str) -> None:
        self.log(f"[{self.p.recipe.name} {time.strftime('%H:%M:%S', time.gmtime())}] {message}", flush=True)

    @staticmethod
    def executable(name: str) -> str:
        """The command beside this Python (the venv's bin) or on PATH."""
        beside = Path(sys.executable).parent / name
        found = str(beside) if beside.is_file() else shutil.which(name)
        if found is None:
            raise RecipeError(
                f"{name} not found beside {sys.executable} or on PATH; run ./scripts/setup.sh and use "
                "the venv's endowam-recipe"
            )
        return found

    def call(self, cmd: Command, what: str) -> float:
        """Run one command; its wall seconds. A failure stops the recipe with how to resume."""
        self.stamp(f"{what}: {cmd}")
        t0 = time.monotonic()
        res = subprocess.run([self.executable(cmd.argv[0]), *cmd.argv[1:]], env={**self.env, **cmd.env})
        if res.returncode != 0:
            raise StageError(
                f"{what} failed (exit {res.returncode}): {cmd}\nfix the cause and rerun the same "
                "endowam-recipe command: finished stages are kept and this one resumes"
            )
        return time.monotonic() - t0

    def record(self, sp: StagePlan, **add: float) -> dict:
        """The stage's own record (wall seconds summed over the invocations that worked on it)."""
        path = sp.dir / STAGE_RECORD
        rec = json.loads(path.read_text()) if path.is_file() else {"train_seconds": 0.0, "curve_seconds": 0.0}
        for k, v in add.items():
            rec[k] = rec.get(k, 0.0) + v
        if add:
            sp.dir.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(rec, indent=2) + "\n")
        return rec

    def run(self) -> Path:
        p = self.p
        for name in ("lerobot-train", "endowam-build-dataset", "python"):
            self.executable(name)
        shipped = check_ship(p)
        self.stamp(
            f"recipe {p.recipe.name}: {len(p.stages)} stage(s) in {p.work}, "
            f"fast {'on' if p.fast else 'off'}, "
            f"ship {p.ship}"
        )
        p.work.mkdir(parents=True, exist_ok=True)
        for key, cmd in p.datasets.items():
            self.call(cmd, f"dataset {key}")
        for i in range(len(p.stages)):
            sp = self.make_plan().stages[i]
            s, head = sp.stage, f"stage {i + 1}/{len(p.stages)} {sp.stage.name}"
            sp.dir.mkdir(parents=True, exist_ok=True)
            if sp.build is not None:
                if "--driver-option" in sp.build.argv:
                    self.stamp(
                        f"{head}: this CPU emulates bfloat16; {sp.parent} drives and is fine-tuned in float32"
                    )
                self.call(
                    sp.build,
                    f"{head}: on-policy data ({s.episodes_per_task} rollouts per procedure from seed "
                    f"{s.rollout_seed}, expert beta {s.beta})",
                )
            state = stage_state(sp)
            if state == "done":
                self.stamp(f"{head}: its {s.steps} steps are trained ({sp.checkpoint()})")
            else:
                cmd = sp.train if state == "starts" else resume_command(sp)
                t0 = time.monotonic()
                try:
                    self.call(
                        cmd,
                        f"{head}: training {s.steps} x {s.batch_size}"
                        + (" (resuming)" if state == "resumes" else ""),
                    )
                finally:
                    self.record(sp, train_seconds=time.monotonic() - t0)
            t0 = time.monotonic()
            try:
                self.call(sp.curve, f"{head}: learning curve on dev seeds")
            finally:
                self.record(sp, curve_seconds=time.monotonic() - t0)
        self.p = p = self.make_plan()
        step, final = self.pick()
        if shipped == "shipped" or check_ship(p) == "shipped":
            self.stamp(f"{p.ship} already holds a checkpoint of this run: nothing to ship")
            return p.ship
        self.ship(final, step)
        self.stamp(f"done: {p.ship}")
        return p.ship

    def pick(self) -> tuple[int, Path]:
        last = self.p.stages[-1]
        if (last.stage.pick or "last") == "last":
            return last.stage.steps, last.checkpoint()
        from lerobot_endowam.benchmark.learning_curve import best_checkpoint

        try:
            step, ckpt = best_checkpoint(
                self.p.curve_out.with_suffix(".json"), last.stage.name, last.train_dir
            )
        except (ValueError, FileNotFoundError) as e:
            raise StageError(f"the dev-best pick of {last.stage.name}: {e}") from None
        self.stamp(f"dev-best checkpoint of {last.stage.name}: step {step} of {last.stage.steps}")
        return step, ckpt

    def ship(self, final: Path, step: int) -> None:
        """Copy the pretrained_model (no optimizer state) with its lineage card, whole or not at all."""
        dest = self.p.ship
        tmp = dest.with_name(f".{dest.name}.partial")  # only ever this command's incomplete copy
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        for f in [*(final / n for n in SHIPPED_FILES), *sorted(final.glob("policy_*processor*"))]:
            shutil.copy2(f, tmp / f.name)
        (tmp / CARD).write_text(json.dumps(lineage(self.p, step, final, self.invocation), indent=2) + "\n")
        if dest.exists():
            dest.rmdir()  # check_ship let it pass only empty
        tmp.rename(dest)
        self.stamp(f"shipped step {step} of {self.p.stages[-1].stage.name} to {dest}")


# --- the lineage --------------------------------------------------------------------------------------------


def build_record(root: Path) -> dict:
    """What a build is: its fingerprint, size, plan and the seconds it took when it was built."""
    from lerobot_endowam.endomotion.annotate import detector_noise_name
    from lerobot_endowam.endomotion.fingerprint import dataset_fingerprint
    from lerobot_endowam.endomotion.labels import LATER_FIELDS

    info = json.loads((root / "meta" / "endomotion_build.json").read_text())
    build, totals = info["plan"], json.loads((root / "meta" / "info.json").read_text())
    rules = list(build.get("labels", {}).values())
    return {
        "fingerprint": dataset_fingerprint(root),
        "episodes": totals["total_episodes"],
        "frames": totals["total_frames"],
        "episodes_per_task": build["episodes_per_task"],
        "seed": build["seed"],
        "rolls": build["rolls"],
        "bins": build["bins"],
        "detector_noise": detector_noise_name(build["annotator"]["noise"]),
        "target_distance": build["annotator"].get("target_distance", "depth"),
        "env_version": build.get("env_version", "v0"),
        "label_options": {k: v for k, v in (rules[0] if rules else {}).items() if k in LATER_FIELDS},
        "build_seconds": info["summary"]["seconds"],
    }


def lineage(p: Plan, step: int, final: Path, invocation: str) -> dict:
    """The ship folder's endowam_recipe.json: per stage its commands, steps, data fingerprint and wall
    time, and, at the top level as for a single run, the shipped stage's data, steps and cost."""
    data = {str(p.work / "endomotion"): build_record(p.work / "endomotion")}
    heldout = build_record(p.work / "heldout")
    stages = [
        {
            "kind": "data",
            "name": k,
            "command": str(p.datasets[k]),
            **(data[str(p.work / "endomotion")] if k == "train" else heldout),
        }
        for k in ("train", "heldout")
    ]
    train_seconds = 0.0
    for sp in p.stages:
        s, rec = sp.stage, json.loads((sp.dir / STAGE_RECORD).read_text())
        if sp.build is not None:
            data[str(sp.data)] = build_record(sp.data)
            stages.append(
                {
                    "kind": "data",
                    "name": s.name,
                    "command": str(sp.build),
                    "driver": str(sp.parent),
                    "driver_weights": _digest(sp.parent / "model.safetensors"),
                    "rollout_seed": s.rollout_seed,
                    "beta": s.beta,
                    **data[str(sp.data)],
                }
            )
        is_last = sp is p.stages[-1]
        trained = step if is_last else s.steps
        stages.append(
            {
                "kind": "train",
                "name": s.name,
                "from": s.config or s.from_,
                "command": str(sp.train),
                "steps": trained,
                "steps_run": s.steps,
                "batch_size": s.batch_size,
                "seed": s.seed,
                "overrides": s.overrides,
                "fast": p.fast and s.fast,
                "dataset": data[str(sp.data)]["fingerprint"],
                "step_offset": sp.step_offset,
                "train_seconds": round(rec["train_seconds"]),
                "learning_curve": {"out": _show(p.curve_out), "label": s.name},
                **({"pick": f"{s.pick or 'last'}: step {step} of {s.steps}"} if is_last else {}),
            }
        )
        train_seconds += rec["train_seconds"]
    last = p.stages[-1]
    data_seconds = sum(d["build_seconds"] for d in data.values()) + heldout["build_seconds"]
    from lerobot_endowam.benchmark.runner import cpu_description

    policy = json.loads((final / "train_config.json").read_text()).get("policy", {})
    batches = sorted({s.batch_size for s in p.recipe.stages})
    card = {
        "recipe": p.recipe.name,
        "recipe_file": _show(p.recipe.path),
        "settings": p.recipe.raw,
        "command": invocation,
        "dataset": data[str(last.data)],
        "heldout": heldout,
        "commands": [
            " && ".join(str(c) for c in (last.build, last.train) if c is not None)
            + f" (this checkpoint: its step {step} of {last.stage.steps}, pick {last.stage.pick or 'last'})"
        ],
        "steps": step,
        "batch_size": last.stage.batch_size,
        "fast": bool(policy.get("use_amp")) and bool(policy.get("compile_model")),
        "wall_seconds": {
            "data": round(data_seconds),
            "train": round(train_seconds),
            "total": round(data_seconds + train_seconds),
        },
        "lineage": {
            "stages": stages,
            "steps": p.recipe.step_offset(last.stage) + step,
            "batch_size": batches[0] if len(batches) == 1 else batches,
            "cpu": cpu_description(),
        },
    }
    if last.parent is not None:
        card["fine_tuned_from"] = {
            "path": str(last.parent),
            "weights": _digest(last.parent / "model.safetensors"),
            "recipe": None,
        }
    return card
