"""endowam-recipe: the recipe files' commands against the shipped checkpoints' recorded lineage, the
refusals before any work, and the resume and ship logic on fake folders (nothing trains or builds)."""

from __future__ import annotations

import dataclasses
import json
import re
import shlex
from pathlib import Path

import pytest

from lerobot_endowam import recipe as rc
from lerobot_endowam.cli.endowam_recipe import main

REPO = Path(__file__).resolve().parents[2]
CKPT = REPO / "checkpoints"
WORK = "outputs/recipes/test_recipe"  # never created: every test here is a dry run or a refusal


@pytest.fixture(autouse=True)
def _in_checkout(monkeypatch):
    monkeypatch.chdir(REPO)


def _no_command(*_args, **_kwargs):
    raise AssertionError("a refused recipe ran a command")


def dry(capsys, *args: str, has_bfloat16: bool = True) -> dict[str, list[list[str]]]:
    """The dry run's commands by stage ("datasets" first), each as argv with its env prefix dropped."""
    assert main([*args, "--dry-run"], has_bfloat16=lambda: has_bfloat16) == 0
    out, by_stage, key = capsys.readouterr().out, {}, None
    for line in out.splitlines():
        if line.startswith("# datasets"):
            key = "datasets"
        elif line.startswith("# stage "):
            key = line.split()[3]
        elif not line.startswith("#"):
            by_stage.setdefault(key, []).append(
                [w for w in shlex.split(line) if not w.startswith("OMP_NUM_THREADS=")]
            )
    return by_stage


def flags(argv: list[str]) -> dict[str, str | bool]:
    """--key=value and --key value [value...] flags of a command line, by key."""
    out, key = {}, None
    for word in argv[1:]:
        if word.startswith("--"):
            key, sep, value = word[2:].partition("=")
            out[key] = value if sep else True
            key = None if sep else key
        elif key is not None:
            out[key] = word if out[key] is True else f"{out[key]} {word}"
    return out


def recorded(command: str) -> list[list[str]]:
    """A recipe card's recorded command: the commands joined by &&, without the closing note."""
    return [
        [w for w in shlex.split(part) if "=" not in w or w.startswith("--")]
        for part in command.split(" (this checkpoint")[0].split("&&")
    ]


def relocate(values: dict, paths: dict[str, str]) -> dict:
    """The recorded run's folders renamed to this work dir's."""
    out = {}
    for k, v in values.items():
        for old, new in paths.items():
            if isinstance(v, str) and v.startswith(old):
                v = new + v[len(old) :]
        out[k] = v
    return out


# The shipped lineage's folders (outputs/recipe_app, outputs/dagger_map*) and this work dir's stage folders.
MAP_PATHS = {
    "outputs/recipe_app/train_map_cond": f"{WORK}/map_cond/train",
    "outputs/recipe_app/train_map_teacher": f"{WORK}/map_teacher/train",
    "outputs/recipe_app/endomotion": f"{WORK}/endomotion",
    "outputs/recipe_app/heldout": f"{WORK}/heldout",
    **{f"outputs/dagger_map{'' if i == 1 else i}/": f"{WORK}/dagger{i}/" for i in (1, 2, 3)},
}

# The stages as run by hand before the recipe existed (the lerobot-train flags of map_cond, map_teacher
# and dagger2; dagger1 and dagger3 are read from their shipped checkpoints' records).
AS_RUN = {
    "map_cond": "--config_path=configs/endowam_small.json --dataset.repo_id=local/endomotion "
    "--dataset.root=outputs/recipe_app/endomotion --batch_size=16 --num_workers=1 --save_freq=1000 "
    "--log_freq=100 --env_eval_freq=0 --policy.device=cpu --policy.compile_model=true --policy.use_amp=true "
    "--policy.lambda_region_map=1.0 --policy.state_in_world_model=true --policy.map_conditioning=true "
    "--steps=6000 --output_dir=outputs/recipe_app/train_map_cond",
    "map_teacher": "--policy.path=outputs/recipe_app/train_map_cond/checkpoints/006000/pretrained_model "
    "--dataset.repo_id=local/endomotion --dataset.root=outputs/recipe_app/endomotion --batch_size=16 "
    "--num_workers=1 --save_freq=500 --log_freq=100 --env_eval_freq=0 --policy.device=cpu "
    "--policy.push_to_hub=false --policy.map_teacher_forcing=0.5 --seed=2001 "
    "--job_name=endowam_map_teacher --steps=2000 --output_dir=outputs/recipe_app/train_map_teacher",
    "dagger2": "--policy.path=outputs/dagger_map/train/checkpoints/002400/pretrained_model "
    "--dataset.repo_id=local/endomotion_dagger2 --dataset.root=outputs/dagger_map2/aggregate --batch_size=16 "
    "--num_workers=1 --save_freq=800 --log_freq=100 --env_eval_freq=0 --policy.device=cpu "
    "--policy.push_to_hub=false --seed=2002 --job_name=endowam_small_dagger2 --steps=2400 "
    "--output_dir=outputs/dagger_map2/train",
}
# What the recipe adds to those hand-run commands: explicit values equal to the defaults they ran with
# (the config's seed 2000 and push_to_hub false) and the recipe's job name.
ADDED = {"map_cond": {"seed": "2000", "policy.push_to_hub": "false", "job_name": "endowam_map_cond"}}


def _train(commands: list[list[str]]) -> dict:
    return flags(next(c for c in commands if c[0] == "lerobot-train"))


def test_shipped_recipe_dry_run_is_the_recorded_lineage_stage_by_stage(capsys):
    stages = dry(capsys, "endowam_small_map_dagger3", "--work-dir", WORK, "--fast", "on")
    assert list(stages) == ["datasets", "map_cond", "map_teacher", "dagger1", "dagger2", "dagger3"]
    assert not (REPO / WORK).exists()
    for name, line in AS_RUN.items():
        expected = relocate(flags(["lerobot-train", *shlex.split(line)]), MAP_PATHS) | ADDED.get(name, {})
        assert _train(stages[name]) == expected, name

    # dagger1 and dagger3: the shipped checkpoints' train_config.json and recipe card
    for ckpt, stage, rollout_seed in (
        ("endowam_small_map_dagger", "dagger1", 100),
        ("endowam_small_map_dagger3", "dagger3", 300),
    ):
        cfg = json.loads((CKPT / ckpt / "train_config.json").read_text())
        card = json.loads((CKPT / ckpt / "endowam_recipe.json").read_text())
        build, train = (flags(c) for c in stages[stage][:2])
        assert stages[stage][0][0] == "endowam-build-dataset"
        trained = relocate(
            {
                "policy.path": cfg["policy"]["pretrained_path"],
                "dataset.root": cfg["dataset"]["root"],
                "output_dir": cfg["output_dir"],
            },
            MAP_PATHS,
        )
        assert {k: train[k] for k in trained} == trained
        for key in (
            "seed",
            "steps",
            "save_freq",
            "batch_size",
            "job_name",
            "num_workers",
            "log_freq",
            "env_eval_freq",
        ):
            assert train[key] == str(cfg[key]), (stage, key)
        assert (
            train["dataset.repo_id"] == cfg["dataset"]["repo_id"]
            and train["policy.device"] == cfg["policy"]["device"]
        )
        data = card["dataset"]
        assert (
            (int(build["seed"]), int(build["episodes-per-task"]))
            == (data["seed"], data["episodes_per_task"])
            == (rollout_seed, 20)
        )
        assert (int(build["rolls"]), int(build["bins"])) == (data["rolls"], data["bins"])
        assert (
            build["target-distance"] == data["target_distance"]
            and build["detector-noise"] == data["detector_noise"]
        )
        assert build["driver-policy"] == train["policy.path"]
        assert int(flags(stages[stage][2])["step-offset"]) == {"dagger1": 8000, "dagger3": 12800}[stage]
    card = json.loads((CKPT / "endowam_small_map_dagger3" / "endowam_recipe.json").read_text())
    build, train = recorded(card["commands"][0])
    ours_build, ours_train = stages["dagger3"][:2]
    assert relocate(flags(build), MAP_PATHS) == {
        k: v for k, v in flags(ours_build).items() if k not in ("rolls", "bins")
    }
    assert relocate(flags(train), MAP_PATHS) == flags(ours_train)
    assert "best of the four on dev seeds 3000-3007" in card["commands"][0]
    heldout = flags(stages["datasets"][1])
    assert (int(heldout["seed"]), int(heldout["episodes-per-task"])) == (card["heldout"]["seed"], 2)

    # the policy as the last stage saved it: every override of its lineage and the fast set-up
    policy = json.loads((CKPT / "endowam_small_map_dagger3" / "train_config.json").read_text())["policy"]
    chain = {
        k: v
        for s in ("map_cond", "map_teacher")
        for k, v in _train(stages[s]).items()
        if k.startswith("policy.")
    }
    for key in (
        "lambda_region_map",
        "state_in_world_model",
        "map_conditioning",
        "map_teacher_forcing",
        "compile_model",
        "use_amp",
    ):
        assert chain[f"policy.{key}"] == str(policy[key]).lower(), key


def test_shipped_recipe_picks_on_dev_seeds_and_ships_into_the_work_dir(capsys):
    r = rc.load("endowam_small_map_dagger3")
    assert [(s.steps, s.beta, s.rollout_seed, s.seed) for s in r.stages] == [
        (6000, None, None, 2000),
        (2000, None, None, 2001),
        (2400, 0.5, 100, 2001),
        (2400, 0.5, 200, 2002),
        (4800, 0.25, 300, 2003),
    ]
    assert r.stages[-1].pick == "dev_best" and (r.dev.seed, r.dev.episodes) == (3000, 8)
    assert r.reproduces == "checkpoints/endowam_small_map_dagger3"
    assert main(["endowam_small_map_dagger3", "--dry-run", "--fast", "on"], has_bfloat16=lambda: True) == 0
    out = capsys.readouterr().out
    assert (
        "# pick dev_best: the checkpoint of dagger3 with the most successes on dev seeds 3000-3007 -> ship "
        "outputs/recipes/endowam_small_map_dagger3/ship" in out
    )
    for stage in ("map_cond", "dagger3"):  # every stage draws its curve on the dev seeds
        assert f"--label {stage} " in out
    assert out.count("--episodes 8 --seed 3000") == 5


def test_one_iteration_recipe_is_the_first_three_stages_of_the_shipped_one(capsys):
    three = dry(capsys, "endowam_small_map_dagger3", "--work-dir", WORK, "--fast", "on")
    one = dry(capsys, "endowam_small_map_dagger", "--work-dir", WORK, "--fast", "on")
    assert list(one) == ["datasets", "map_cond", "map_teacher", "dagger1"]
    assert all(one[k] == three[k] for k in one)
    assert rc.load("endowam_small_map_dagger").stages[-1].pick == "last"


def test_bc_recipe_is_the_lineage_of_endowam_small_with_its_default_labels(capsys):
    """The BC recipe's defaults give checkpoints/endowam_small's labels (the target's distance from
    the depth map), budget and seed, in float32 as it was trained, whatever --fast says."""
    cfg = json.loads((CKPT / "endowam_small" / "train_config.json").read_text())
    card = json.loads((CKPT / "endowam_small" / "endowam_recipe.json").read_text())
    for fast in ("on", "off"):
        stages = dry(capsys, "endowam_small", "--work-dir", WORK, "--fast", fast)
        train = _train(stages["bc"])
        for key in (
            "seed",
            "steps",
            "save_freq",
            "batch_size",
            "job_name",
            "num_workers",
            "log_freq",
            "env_eval_freq",
        ):
            assert train[key] == str(cfg[key]), key
        assert "policy.use_amp" not in train and "policy.compile_model" not in train and not card["fast"]
        for build, record in zip(stages["datasets"], (card["dataset"], card["heldout"]), strict=True):
            b = flags(build)
            assert (int(b["seed"]), int(b["episodes-per-task"]), int(b["rolls"]), int(b["bins"])) == (
                record["seed"],
                record["episodes_per_task"],
                record["rolls"],
                record["bins"],
            )
            assert (
                (b["target-distance"], b["detector-noise"])
                == ("depth", record["detector_noise"])
                == (record["target_distance"], "off")
            )
            assert "no-wall-stop" not in b and record["label_options"] == {}


def test_every_shipped_checkpoint_has_the_recipe_that_reproduces_it():
    recipes = {rc.load(p.stem).reproduces: p.stem for p in (REPO / "recipes").glob("*.json")}
    assert {f"checkpoints/{d.name}" for d in CKPT.iterdir() if d.is_dir()} <= set(recipes)
    assert all(recipes[f"checkpoints/{d}"] == d for d in ("endowam_small", "endowam_small_map_dagger3"))


def test_bc_plus_dagger_recipe_is_the_lineage_of_endowam_small_dagger(capsys):
    """Realistic-detector labels, BC as the BC recipe, then one iteration as its train config and card say."""
    cfg = json.loads((CKPT / "endowam_small_dagger" / "train_config.json").read_text())
    card = json.loads((CKPT / "endowam_small_dagger" / "endowam_recipe.json").read_text())
    stages = dry(capsys, "endowam_small_dagger", "--work-dir", WORK)
    build, train = flags(stages["dagger1"][0]), _train(stages["dagger1"])
    for key in ("seed", "steps", "save_freq", "batch_size", "job_name"):
        assert train[key] == str(cfg[key]), key
    assert train["dataset.repo_id"] == cfg["dataset"]["repo_id"] and build["driver-beta"] == "0.5"
    assert "DAGGER_BETA=0.5" in card["commands"][0] and card["fine_tuned_from"]["recipe"]["steps"] == 6000
    assert (int(build["seed"]), int(build["episodes-per-task"])) == (card["dataset"]["seed"], 20)
    assert all(flags(c)["detector-noise"] == "realistic" for c in [*stages["datasets"], stages["dagger1"][0]])
    assert _train(stages["bc"]) == _train(dry(capsys, "endowam_small", "--work-dir", WORK)["bc"])


@pytest.mark.parametrize("policy", ["act", "diffusion"])
def test_baseline_recipes_train_the_benchmarks_cpu_sized_policy_on_endowam_smalls_data(capsys, policy):
    from lerobot_endowam.benchmark.catalog import BY_NAME

    stages = dry(capsys, policy, "--work-dir", WORK)
    train = _train(stages[policy])
    assert train["config_path"] == f"configs/{policy}.json"
    assert {f"--{k}={v}" for k, v in train.items()} >= set(BY_NAME[policy].cpu_overrides)
    assert stages["datasets"] == dry(capsys, "endowam_small", "--work-dir", WORK)["datasets"]


def test_set_changes_one_setting_and_an_override_replaces_the_default_flag(capsys):
    stages = dry(
        capsys,
        "endowam_small_map_dagger3",
        "--work-dir",
        WORK,
        "--fast",
        "on",
        "--set",
        "dagger3.steps=2400",
        "--set",
        "dagger3.overrides.policy.device=cuda",
        "--set",
        "dagger1.beta=0.3",
    )
    train = stages["dagger3"][1]
    assert (
        "--steps=2400" in train
        and train.count("--policy.device=cuda") == 1
        and "--policy.device=cpu" not in train
    )
    assert flags(stages["dagger1"][0])["driver-beta"] == "0.3"


def _recipe_copy(tmp_path: Path, edit) -> str:
    """A copy of the shipped recipe, edited, in a checkout-like folder (configs/ beside recipes/)."""
    (tmp_path / "recipes").mkdir(exist_ok=True)
    if not (tmp_path / "configs").exists():
        (tmp_path / "configs").symlink_to(REPO / "configs")
    data = json.loads((REPO / "recipes" / "endowam_small_map_dagger3.json").read_text())
    edit(data)
    path = tmp_path / "recipes" / "edited.json"
    path.write_text(json.dumps(data))
    return str(path)


def _stage(data: dict, name: str) -> dict:
    return next(s for s in data["stages"] if s["name"] == name)


REFUSALS = [  # (what the edit does, the edit, what the message says)
    (
        "an unknown stage key",
        lambda d: _stage(d, "dagger1").update(betta=0.5),
        "stage 3 (dagger1): unknown key(s) betta",
    ),
    (
        "a missing config file",
        lambda d: _stage(d, "map_cond").update(config="configs/no_such_model.json"),
        "config file configs/no_such_model.json not found",
    ),
    (
        "non-positive steps",
        lambda d: _stage(d, "map_teacher").update(steps=0),
        "stage 'map_teacher': steps must be a positive integer, got 0",
    ),
    (
        "steps that are no integer",
        lambda d: _stage(d, "map_teacher").update(steps=2000.5),
        "steps must be int, got 2000.5",
    ),
    (
        "a stage starting from a stage that does not exist",
        lambda d: _stage(d, "dagger2").update({"from": "dagger9"}),
        "stage 'dagger2' starts from 'dagger9', which is no earlier stage of the recipe",
    ),
    (
        "a stage starting from a later stage",
        lambda d: _stage(d, "dagger2").update({"from": "dagger3"}),
        "it comes later: stages run in order",
    ),
    (
        "a stage outside the last one's lineage",
        lambda d: _stage(d, "dagger3").update({"from": "dagger1"}),
        "stage(s) dagger2 are not in the last stage's lineage",
    ),
    (
        "an unknown kind",
        lambda d: _stage(d, "dagger1").update(kind="rl"),
        "kind must be train or dagger, got 'rl'",
    ),
    (
        "dev seeds on the protocol's",
        lambda d: d["dev"].update(seed=1000),
        "reach the evaluation protocol's seeds",
    ),
    (
        "rollouts on the protocol's seeds",
        lambda d: _stage(d, "dagger3").update(rollout_seed=990),
        "rollout seeds 990-1009 reach the evaluation protocol's seeds 1000-1999",
    ),
    (
        "a pick before the last stage",
        lambda d: _stage(d, "dagger2").update(pick="dev_best"),
        "pick and ship belong to the last stage",
    ),
    ("an unknown pick", lambda d: _stage(d, "dagger3").update(pick="best"), "pick must be last or dev_best"),
    (
        "an override of a flag the stage sets",
        lambda d: _stage(d, "map_cond")["overrides"].update(steps=10),
        "override 'steps' is set by the stage's steps",
    ),
    ("a beta outside [0, 1]", lambda d: _stage(d, "dagger1").update(beta=1.5), "beta (the share of steps"),
    (
        "a dagger field on a train stage",
        lambda d: _stage(d, "map_teacher").update(beta=0.5),
        "beta belong to dagger stages only",
    ),
    (
        "both config and from",
        lambda d: _stage(d, "map_teacher").update(config="configs/endowam_small.json"),
        "give exactly one of 'config'",
    ),
    (
        "save_freq beyond steps",
        lambda d: _stage(d, "dagger1").update(save_freq=4800),
        "save_freq (4800) is more than",
    ),
    (
        "an unknown procedure",
        lambda d: _stage(d, "dagger1").update(tasks=["colonoscopy"]),
        "tasks must name one or",
    ),
    ("an unknown top-level key", lambda d: d.update(stage=[]), "unknown key(s) stage"),
]


@pytest.mark.parametrize("edit,message", [r[1:] for r in REFUSALS], ids=[r[0] for r in REFUSALS])
def test_a_bad_recipe_is_refused_before_any_work_with_what_is_wrong(
    tmp_path, capsys, monkeypatch, edit, message
):
    monkeypatch.setattr(rc.Runner, "call", _no_command)
    path = _recipe_copy(tmp_path, edit)
    for extra in ([], ["--dry-run"]):
        assert main([path, "--work-dir", WORK, "--fast", "off", *extra], has_bfloat16=lambda: True) == 2
        assert message in capsys.readouterr().err
    assert not (REPO / WORK).exists()


@pytest.mark.parametrize(
    "args,message",
    [
        (["no_such_recipe"], "no recipe 'no_such_recipe' (recipes: act, diffusion, endowam_small,"),
        (["endowam_small", "--set", "nope.steps=3"], "--set nope.steps: no such setting"),
        (["endowam_small", "--set", "bc.steps=-3"], "steps must be a positive integer, got -3"),
        (["endowam_small", "--set", "bc.steps"], "--set must be STAGE.FIELD=VALUE"),
        (
            ["endowam_small", "--set", "datasets.train.episodes_per_task=0"],
            "episodes_per_task must be >= 1, got 0",
        ),
    ],
)
def test_a_bad_name_or_set_is_refused(capsys, monkeypatch, args, message):
    monkeypatch.setattr(rc.Runner, "call", _no_command)
    assert main([*args, "--work-dir", WORK, "--fast", "off"], has_bfloat16=lambda: True) == 2
    assert message in capsys.readouterr().err


def test_bad_folders_and_fast_on_without_bfloat16_are_refused_by_argparse_or_before_work(capsys, monkeypatch):
    monkeypatch.setattr(rc.Runner, "call", _no_command)
    for args, message in (
        (["--work-dir", "/tmp/elsewhere"], "--work-dir must be relative"),
        (["--curve-out", "results/curve.json"], "without a suffix"),
    ):
        with pytest.raises(SystemExit):
            main(["endowam_small", *args], has_bfloat16=lambda: True)
        assert message in capsys.readouterr().err
    assert main(["endowam_small", "--work-dir", WORK, "--fast", "on"], has_bfloat16=lambda: False) == 2
    assert "--fast on needs a CPU with bfloat16 arithmetic" in capsys.readouterr().err
    # auto is off there; a dry run of on shows the commands and says it would be refused
    assert "policy.use_amp" not in _train(
        dry(capsys, "endowam_small_map_dagger3", "--work-dir", WORK, has_bfloat16=False)["map_cond"]
    )
    assert (
        main(
            ["endowam_small_map_dagger3", "--work-dir", WORK, "--fast", "on", "--dry-run"],
            has_bfloat16=lambda: False,
        )
        == 0
    )
    captured = capsys.readouterr()
    assert "--policy.use_amp=true" in captured.out and "shown, since this is a dry run" in captured.err
    assert not (REPO / WORK).exists()


def _checkpoint(train_dir: Path, step: int, weights: bytes = b"w", use_amp: bool = False) -> Path:
    """A lerobot-train checkpoint folder as it saves one, with `last` pointing at it."""
    model = train_dir / "checkpoints" / f"{step:06d}" / "pretrained_model"
    model.mkdir(parents=True)
    (model / "model.safetensors").write_bytes(weights + str(step).encode())
    (model / "config.json").write_text(json.dumps({"type": "endowam", "use_amp": use_amp}))
    (model / "train_config.json").write_text("{}")
    last = train_dir / "checkpoints" / "last"
    if last.is_symlink():
        last.unlink()
    last.symlink_to(f"{step:06d}")
    return model


def test_a_stage_with_a_checkpoint_resumes_a_finished_one_is_kept_a_folder_without_one_is_refused(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(rc.Runner, "call", _no_command)
    recipe = str(REPO / "recipes" / "endowam_small_map_dagger3.json")
    work = Path("work")
    _checkpoint(work / "map_cond" / "train", 6000, use_amp=True)  # finished
    _checkpoint(work / "map_teacher" / "train", 1000)  # stopped after its second save
    stages = dry(capsys, recipe, "--work-dir", "work", "--fast", "off", has_bfloat16=False)
    assert [c[:3] for c in stages["map_cond"]] == [CURVE]  # nothing left to train
    assert stages["map_teacher"][0] == [
        "lerobot-train",
        "--config_path=work/map_teacher/train/checkpoints/last/pretrained_model/train_config.json",
        "--resume=true",
        "--steps=2000",
    ]
    out = "\n".join(shlex.join(c) for c in stages["dagger1"])
    assert "--driver-option" not in out  # its driver (map_teacher's last) is not there yet: no precision read

    # the finished map_cond runs under bfloat16 and this CPU emulates it: map_teacher, had it not
    # started, would fine-tune in float32
    teacher = rc.plan(rc.load(recipe), work, fast=False, has_bfloat16=lambda: False).stages[1]
    assert rc.FLOAT32_FLAG in teacher.train.argv
    assert (
        rc.FLOAT32_FLAG
        not in rc.plan(rc.load(recipe), work, fast=False, has_bfloat16=lambda: True).stages[1].train.argv
    )

    (work / "dagger1" / "train").mkdir(parents=True)  # interrupted before its first checkpoint
    assert main([recipe, "--work-dir", "work", "--fast", "off"], has_bfloat16=lambda: True) == 2
    err = capsys.readouterr().err
    assert "stage dagger1: work/dagger1/train exists but holds no checkpoint to resume from" in err
    assert "move it away and rerun (nothing is deleted)" in err
    assert (work / "dagger1" / "train").is_dir() and (work / "map_teacher" / "train" / "checkpoints").is_dir()


def test_a_driver_saved_under_bfloat16_drives_and_fine_tunes_in_float32_on_a_cpu_that_emulates_it(
    tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    recipe = rc.load(str(REPO / "recipes" / "endowam_small_map_dagger3.json"))
    _checkpoint(Path("work") / "map_teacher" / "train", 2000, use_amp=True)
    for hardware, expected in ((False, True), (True, False)):
        dagger1 = rc.plan(recipe, Path("work"), fast=True, has_bfloat16=lambda h=hardware: h).stages[2]
        assert (dagger1.build.argv[-2:] == ["--driver-option", "use_amp=false"]) == expected
        assert (rc.FLOAT32_FLAG in dagger1.train.argv) == expected


def test_the_ship_folder_is_never_overwritten(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(rc.Runner, "call", _no_command)
    monkeypatch.setattr(rc.Runner, "executable", staticmethod(lambda name: name))
    recipe = str(REPO / "recipes" / "endowam_small.json")
    ship = Path("shipped")
    ship.mkdir()
    (ship / "model.safetensors").write_bytes(b"another model")
    assert (
        main([recipe, "--work-dir", "work", "--ship", "shipped", "--fast", "off"], has_bfloat16=lambda: True)
        == 2
    )
    assert "the ship folder shipped already holds other weights" in capsys.readouterr().err
    assert (ship / "model.safetensors").read_bytes() == b"another model" and not Path("work").exists()
    (ship / "model.safetensors").unlink()
    (ship / "notes.txt").write_text("mine")
    assert (
        main([recipe, "--work-dir", "work", "--ship", "shipped", "--fast", "off"], has_bfloat16=lambda: True)
        == 2
    )
    assert "holds other files and no checkpoint" in capsys.readouterr().err

    # a ship folder holding a checkpoint of this run's last stage: nothing left to ship
    p = rc.plan(rc.load(recipe), Path("work"), fast=False, ship=Path("done"))
    model = _checkpoint(Path("work") / "bc" / "train", 3000)
    Path("done").mkdir()
    (Path("done") / "model.safetensors").write_bytes((model / "model.safetensors").read_bytes())
    assert rc.check_ship(p) == "shipped"
    assert rc.check_ship(rc.plan(rc.load(recipe), Path("work"), fast=False, ship=Path("free"))) is None


# The learning curve runs as a module (it is no console script).
CURVE = ["python", "-m", "lerobot_endowam.cli.endowam_learning_curve"]

FAKE_TOOL = """
import hashlib, json, os, sys
from pathlib import Path

name, args = Path(sys.argv[0]).name, sys.argv[1:]
with open("calls.jsonl", "a") as f:
    f.write(json.dumps([name, *args]) + "\\n")
opts = dict(a[2:].split("=", 1) if "=" in a else (a[2:], "") for a in args if a.startswith("--"))
pairs = {args[i][2:]: args[i + 1] for i in range(len(args) - 1) if args[i].startswith("--")}
if name == "endowam-build-dataset":
    (Path(pairs["root"]) / "meta").mkdir(parents=True, exist_ok=True)
elif name == "lerobot-train":
    if opts.get("resume") == "true":
        cfg = json.loads(Path(opts["config_path"]).read_text())
        out, freq, start = Path(cfg["output_dir"]), cfg["save_freq"], cfg["step"]
    else:
        out, freq, start = Path(opts["output_dir"]), int(opts["save_freq"]), 0
        if out.exists():
            sys.exit("output_dir exists")
    steps, stop = int(opts["steps"]), os.environ.get("FAKE_STOP", "")
    for step in [s for s in range(freq, steps + 1, freq) if s > start] + ([steps] if steps % freq else []):
        model = out / "checkpoints" / f"{step:06d}" / "pretrained_model"
        model.mkdir(parents=True)
        (model / "model.safetensors").write_text(f"{out}:{step}")
        (model / "config.json").write_text(json.dumps({"use_amp": False}))
        (model / "policy_preprocessor.json").write_text("{}")
        (model / "train_config.json").write_text(json.dumps({"output_dir": str(out), "save_freq": freq,
                                                              "step": step, "policy": {}}))
        last = out / "checkpoints" / "last"
        if last.is_symlink():
            last.unlink()
        last.symlink_to(f"{step:06d}")
        if stop == f"{out}:{step}":
            sys.exit(1)
elif name == "python" and args[:2] == ["-m", "lerobot_endowam.cli.endowam_learning_curve"]:
    out, label, offset = Path(pairs["out"]).with_suffix(".json"), pairs["label"], int(pairs["step-offset"])
    result = json.loads(out.read_text()) if out.exists() else {}
    rows = {}
    for model in sorted(Path(pairs["train-dir"]).glob("checkpoints/[0-9]*/pretrained_model")):
        step = int(model.parent.name)
        digest = hashlib.sha256((model / "model.safetensors").read_bytes()).hexdigest()[:12]
        rows[str(step + offset)] = {"weights": digest, "closed_loop": {"average": 1 / (1 + abs(step - 4))}}
    result[label] = {"step_offset": offset, "checkpoints": rows}
    out.write_text(json.dumps(result))
"""


def test_a_run_resumes_after_an_interruption_ships_the_dev_best_checkpoint_once_with_its_lineage(
    tmp_path, capsys, monkeypatch
):
    """The runner on fake tools (they only write the folders the real ones write): a stage stopped
    after a save resumes from it, a finished stage is not trained again, the dev-best checkpoint ships
    with every stage's commands, steps, data and wall time, and a rerun finds it shipped."""
    import sys

    monkeypatch.chdir(tmp_path)
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name in ("lerobot-train", "endowam-build-dataset", "python"):
        (bin_dir / name).write_text(f"#!{sys.executable}\n{FAKE_TOOL}")
        (bin_dir / name).chmod(0o755)
    monkeypatch.setattr(rc.Runner, "executable", staticmethod(lambda name: str(bin_dir / name)))
    monkeypatch.setattr(
        rc, "build_record", lambda root: {"fingerprint": f"fp {Path(root).name}", "build_seconds": 2.0}
    )

    def edit(d):
        d["stages"] = [
            {
                **_stage(d, "map_teacher"),
                "from": None,
                "config": "configs/endowam_small.json",
                "steps": 4,
                "save_freq": 2,
                "name": "first",
            },
            {**_stage(d, "dagger3"), "from": "first", "steps": 6, "save_freq": 2},
        ]
        del d["stages"][0]["from"]

    recipe = _recipe_copy(tmp_path, edit)
    args = [recipe, "--work-dir", "work", "--ship", "ship", "--fast", "off"]
    monkeypatch.setenv("FAKE_STOP", "work/dagger3/train:2")
    assert main(args, has_bfloat16=lambda: True) == 1
    assert "rerun the same endowam-recipe command" in capsys.readouterr().err and not Path("ship").exists()
    monkeypatch.delenv("FAKE_STOP")
    assert main(args, has_bfloat16=lambda: True) == 0
    calls = [json.loads(line) for line in Path("calls.jsonl").read_text().splitlines()]
    trains = [c for c in calls if c[0] == "lerobot-train"]
    assert len(trains) == 3 and "--output_dir=work/first/train" in trains[0]  # first trained once
    assert trains[2][1:] == [
        "--config_path=work/dagger3/train/checkpoints/last/pretrained_model/train_config.json",
        "--resume=true",
        "--steps=6",
    ]
    assert [c[c.index("--label") + 1] for c in calls if c[:3] == CURVE] == [
        "first",
        "first",
        "dagger3",
    ]
    assert Path("ship/model.safetensors").read_text() == "work/dagger3/train:4"  # the dev-best step of 6
    assert not (Path("ship") / "training_state").exists() and Path("ship/policy_preprocessor.json").is_file()
    card = json.loads(Path("ship/endowam_recipe.json").read_text())
    assert card["steps"] == 4 and card["lineage"]["steps"] == 8 and card["batch_size"] == 16
    assert [(s["kind"], s["name"]) for s in card["lineage"]["stages"]] == [
        ("data", "train"),
        ("data", "heldout"),
        ("train", "first"),
        ("data", "dagger3"),
        ("train", "dagger3"),
    ]
    last = card["lineage"]["stages"][-1]
    assert (
        last["pick"] == "dev_best: step 4 of 6"
        and last["dataset"] == "fp aggregate"
        and last["step_offset"] == 4
    )
    assert last["command"].startswith(
        "OMP_NUM_THREADS=1 lerobot-train --policy.path=work/first/train/checkpoints/000004"
    )
    assert all(s["train_seconds"] >= 0 for s in card["lineage"]["stages"] if s["kind"] == "train")
    assert card["wall_seconds"]["data"] == 6 and card["fine_tuned_from"]["path"].endswith(
        "000004/pretrained_model"
    )
    assert card["command"].startswith("endowam-recipe ") and card["settings"]["stages"][1]["steps"] == 6

    shipped = Path("ship/endowam_recipe.json").read_text()
    assert main(args, has_bfloat16=lambda: True) == 0  # a rerun: every stage done, nothing to ship
    assert "already holds a checkpoint of this run: nothing to ship" in capsys.readouterr().out
    assert Path("ship/endowam_recipe.json").read_text() == shipped
    assert (
        len(
            [
                c
                for c in map(json.loads, Path("calls.jsonl").read_text().splitlines())
                if c[0] == "lerobot-train"
            ]
        )
        == 3
    )


def _help(capsys, module) -> str:
    with pytest.raises(SystemExit):
        module.main(["--help"])
    return capsys.readouterr().out


def test_every_recipes_commands_use_only_flags_their_tools_know(capsys):
    """Each dry-run command of every recipe: endowam-build-dataset's and endowam-learning-curve's flags
    are in their --help; lerobot-train's are fields of its pipeline config as a shipped train_config.json
    holds them all (EndoWAM's policy fields included; the baselines' policy flags are the benchmark's)."""
    from lerobot_endowam.cli import endowam_build_dataset, endowam_learning_curve

    helps = {
        "endowam-build-dataset": _help(capsys, endowam_build_dataset),
        "python": _help(
            capsys, endowam_learning_curve
        ),  # python -m lerobot_endowam.cli.endowam_learning_curve
    }
    fields = json.loads((CKPT / "endowam_small_map_dagger3" / "train_config.json").read_text())
    for path in sorted((REPO / "recipes").glob("*.json")):
        baseline = not path.stem.startswith("endowam")
        for commands in dry(capsys, path.stem, "--work-dir", WORK, "--fast", "on").values():
            for argv in commands:
                for key in (w[2:].split("=", 1)[0] for w in argv[1:] if w.startswith("--")):
                    if argv[0] in helps:
                        assert re.search(rf"--{re.escape(key)}\b", helps[argv[0]]), (path.stem, argv[0], key)
                        continue
                    top, _, sub = key.partition(".")
                    assert top in fields or top == "config_path", (path.stem, key)
                    if sub and not (baseline and top == "policy"):
                        assert sub in fields[top] or (top, sub) == ("policy", "path"), (path.stem, key)


def test_a_v1_recipe_records_and_evaluates_on_the_canonical_viewpoint_and_a_v0_one_says_nothing(capsys):
    v1 = dry(capsys, "endowam_small_v1", "--work-dir", WORK, "--fast", "off")
    builds = v1["datasets"]
    curves = [c for c in v1["bc"] if "lerobot_endowam.cli.endowam_learning_curve" in c]
    assert len(builds) == 2 and curves
    for command in [*builds, *curves]:
        assert flags(command)["env-version"] == "v1", command
    v0 = dry(capsys, "endowam_small", "--work-dir", WORK, "--fast", "off")
    assert all("--env-version" not in c for cs in v0.values() for c in cs)
    with pytest.raises(rc.RecipeError, match="build.env_version must be v0 or v1"):
        rc.check(dataclasses.replace(rc.load("endowam_small_v1"), build=rc.Build(env_version="v2")))
