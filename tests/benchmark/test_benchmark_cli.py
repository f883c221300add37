"""`endowam-benchmark`: the whole chain at the smallest size, its files, its resume, and its tables."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_endowam.benchmark import catalog, report, runner, tables

BIN = Path(sys.executable).parent
CLI_ENV = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
# Two policies: the servo (no training) and EndoWAM (data build, lerobot-train, lerobot-eval, zero-shot,
# speed, attention). An ablation row takes the same path with another config (its tables: test_tables_*).
TINY = [
    "--quick",
    "--tasks",
    "ercp",
    "--shifts",
    "texture",
    "--policies",
    "lumen_servo",
    "endowam",
    "--episodes-per-task",
    "1",
    "--steps",
    "4",
    "--trials",
    "1",
    "--zero-shot-trials",
    "1",
    "--speed-steps",
    "8",
]


def _bench(work: Path, out: Path, *extra: str, timeout: int = 900) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BIN / "endowam-benchmark"), *TINY, "--work-dir", str(work), "--output-dir", str(out), *extra],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=CLI_ENV,
    )


def _bench_in_process(work: Path, out: Path, *extra: str, monkeypatch, capsys) -> tuple[int, str, str]:
    """The entry point's own main in this process (the installed script's start-up, ~10 s of
    imports a call, is covered by the fixture's run): -> (exit code, stdout, stderr)."""
    import torch

    from lerobot_endowam.cli import endowam_benchmark as cli

    for key in ("MUJOCO_GL", "HF_HUB_OFFLINE", "WANDB_MODE"):  # what the jobs it starts inherit
        monkeypatch.setenv(key, CLI_ENV[key])
    capsys.readouterr()
    threads = torch.get_num_threads()  # main sets Table 4's thread count for this process
    try:
        rc = cli.main([*TINY, "--work-dir", str(work), "--output-dir", str(out), *extra])
    finally:
        torch.set_num_threads(threads)
    got = capsys.readouterr()
    return rc, got.out, got.err


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    work, out = tmp_path_factory.mktemp("work"), tmp_path_factory.mktemp("results")
    res = _bench(work, out)
    assert res.returncode == 0, res.stderr[-4000:]
    return work, out, res


@pytest.mark.slow
def test_benchmark_writes_the_tables_and_files(bench):
    work, out, res = bench
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["failed_jobs"] == [] and summary["output_dir"] == str(out)
    results = json.loads((out / "benchmark.json").read_text())
    assert set(results) >= {"table1", "table2", "table3", "table4", "meta"}
    t1 = results["table1"]
    assert set(t1) == {"lumen_servo", "endowam"}
    for row in t1.values():
        assert set(row) == {"ercp", "average", "failures", "trials"} and row["trials"] == 1
        assert row["ercp"] in (0.0, 100.0) and row["average"] == row["ercp"]
        # the one episode either succeeded or is counted under exactly one failure kind
        assert sum(row["failures"].values()) == (0 if row["ercp"] == 100.0 else 1)
    assert set(results["table2"]) == {"endowam", "lumen_servo"}  # the full model and the floor
    assert set(results["table3"]) == {"endowam", "lumen_servo"} and "texture" in results["table3"]["endowam"]
    # Table 3's reference: the privileged expert ran under the shift itself (and solves it), on the same trials.
    expert = results["reference"]["expert_zero_shot"]
    assert set(expert) == {"texture", "average"} and expert["texture"]["trials"] == 1
    assert expert["texture"]["ercp"] == 100.0 == expert["average"]
    assert "--shift texture" in results["meta"]["commands"]["expert ercp shift=texture"]
    assert "--shift" not in results["meta"]["commands"]["expert ercp"]
    t4 = results["table4"]
    assert t4["lumen_servo"]["params"] == 0 and t4["endowam"]["params"] > 0
    assert all(r["actions_per_s"] > 0 and r["threads"] == 1 for r in t4.values())
    meta = results["meta"]
    assert meta["steps"] == 4 and meta["eval_seed"] == catalog.EVAL_SEED and meta["not_run"] == {}
    assert (
        "--steps=4" in meta["commands"]["train endowam"]
        and "lerobot-eval" in meta["commands"]["eval endowam"]
    )
    assert results["per_policy"]["endowam"]["ercp"]["seeds"] == [catalog.EVAL_SEED]
    for name in ("table1.png", "tables.md"):
        assert (out / name).stat().st_size > 1000, name
    # The attention overlay compares EndoWAM with its ablation (test_benchmark_attention.py draws it);
    # without the ablation in the run it is not drawn, and the run says so.
    assert not (out / "attention.png").exists() and "attention" not in meta["files"]
    assert "attention.png not drawn: it compares endowam and endowam_none" in res.stderr
    assert (out / "videos" / "endowam_ercp.mp4").is_file() and (
        out / "videos" / "lumen_servo_ercp.mp4"
    ).is_file()
    md = (out / "tables.md").read_text()
    assert "Table 1" in md and "## Table 2" in md and "Table 4" in md
    table3 = md[md.index("## Table 3") : md.index("## Table 4")]
    assert "| *privileged expert (reference)* | 100.0 (" in table3
    # the checkpoint EndoWAM was evaluated from is the final one of the matched budget
    assert runner.final_checkpoint(work / "train" / "endowam", 4).joinpath("model.safetensors").is_file()


@pytest.mark.slow
def test_benchmark_rerun_skips_finished_jobs(bench, monkeypatch, capsys):
    work, out, _ = bench
    outcomes = work / "eval" / "endowam" / "step_000004" / "outcomes.jsonl"
    before = outcomes.stat().st_mtime_ns
    rc, _, err = _bench_in_process(work, out, monkeypatch=monkeypatch, capsys=capsys)
    assert rc == 0, err[-3000:]
    assert "training" not in err and "evaluation" not in err  # no job bar: nothing ran again
    assert outcomes.stat().st_mtime_ns == before


def _profile(steps: int) -> catalog.Profile:
    return catalog.Profile(
        "t", episodes_per_task=1, steps=steps, batch_size=2, trials=1, zero_shot_trials=0, speed_steps=1
    )


def test_more_steps_resume_a_finished_training_from_its_last_checkpoint(tmp_path):
    """More --steps on the same work dir: the training job is not done, and it resumes LeRobot's
    last checkpoint (lerobot-train's own --resume, run end to end in test_endowam_e2e.py) at the
    new length instead of starting over; the shorter run's checkpoint stays. Its evaluation lands
    in a folder of its own length (step_<steps>, the fixture's run above), so it is measured afresh."""
    spec, data = catalog.BY_NAME["endowam"], runner.DatasetBuild("local/x", tmp_path / "data", 8)
    out_dir = tmp_path / "train" / "endowam"
    short = runner.final_checkpoint(out_dir, 4)
    short.mkdir(parents=True)
    (short / "model.safetensors").write_bytes(b"weights")
    (short / "train_config.json").write_text("{}")
    (out_dir / "checkpoints" / "last").symlink_to("000004")
    assert runner.train_job(spec, _profile(4), data, tmp_path, "cpu").done()
    job = runner.train_job(spec, _profile(6), data, tmp_path, "cpu")
    assert not job.done() and "--resume=true" not in job.cmd  # decided right before it runs
    job.prepare()
    last = out_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    assert job.cmd[1:] == [f"--config_path={last}", "--resume=true", "--steps=6", "--save_freq=1"]
    assert (short / "model.safetensors").read_bytes() == b"weights"
    # Checkpoints without the 'last' link to resume from: refused, nothing removed.
    (out_dir / "checkpoints" / "last").unlink()
    with pytest.raises(RuntimeError, match=r"holds checkpoints \(000004\) but no 'last' link"):
        runner.train_job(spec, _profile(6), data, tmp_path, "cpu").prepare()
    assert (short / "model.safetensors").is_file()


def test_the_attention_overlay_compares_endowam_with_its_ablation(tmp_path, monkeypatch):
    """With both checkpoints in the run the benchmark draws attention.png from them, labelled, on its
    first procedure (the drawing itself: test_benchmark_attention.py)."""
    from lerobot_endowam.benchmark import attention
    from lerobot_endowam.cli import endowam_benchmark as cli

    calls = []

    def overlays(checkpoints, path, task):
        calls.append((checkpoints, path, task))
        return path

    monkeypatch.setattr(attention, "attention_overlays", overlays)
    ckpts = {"endowam": tmp_path / "a", "endowam_none": tmp_path / "b"}
    profile = dataclasses.replace(_profile(4), tasks=("ercp", "ureteroscopy"))
    files = cli._artefacts(tmp_path / "out", {}, {}, ckpts, profile)
    assert calls == [
        (
            {"EndoWAM": ckpts["endowam"], "w/o Grounding DiT": ckpts["endowam_none"]},
            tmp_path / "out" / "attention.png",
            "ercp",
        )
    ]
    assert files["attention"] == str(tmp_path / "out" / "attention.png")


def test_benchmark_refuses_unknown_names(tmp_path):
    """In process (the entry point's own main; the subprocess runs above cover the installed script)."""
    from lerobot_endowam.cli import endowam_benchmark as cli

    for argv, message in (
        (["--policies", "gpt"], r"Unknown policy \['gpt'\]"),
        (["--tasks", "colonoscopy"], r"Unknown task \['colonoscopy'\]"),
    ):
        with pytest.raises(SystemExit, match=message):
            cli.main(
                [
                    "--quick",
                    "--work-dir",
                    str(tmp_path / "work"),
                    "--output-dir",
                    str(tmp_path / "out"),
                    *argv,
                ]
            )
    assert not (tmp_path / "work").exists() and not (tmp_path / "out").exists()  # refused before any work


def _per_task(success: int, trials: int, **fails: int) -> dict:
    outcomes = {"success": success, "lumen_loss": 0, "wall_impaction": 0, "timeout": 0, **fails}
    return {"success": success, "trials": trials, "outcomes": outcomes}


def test_tables_from_counts():
    tasks = ("ureteroscopy", "ercp")
    full = {"ureteroscopy": _per_task(3, 4, timeout=1), "ercp": _per_task(4, 4)}
    none = {"ureteroscopy": _per_task(1, 4, lumen_loss=3), "ercp": _per_task(2, 4, wall_impaction=2)}
    t1 = {"endowam": tables.success_row(full, tasks), "endowam_none": tables.success_row(none, tasks)}
    assert t1["endowam"] == {
        "ureteroscopy": 75.0,
        "ercp": 100.0,
        "average": 87.5,
        "failures": {"lumen_loss": 0, "wall_impaction": 0, "timeout": 1},
        "trials": 4,
    }
    assert tables.table2(t1)["endowam_none"]["delta_average"] == pytest.approx(37.5 - 87.5)
    t3 = tables.table3({"endowam": {"texture": full, "geometry": none}}, tasks)
    assert t3["endowam"]["average"] == pytest.approx((87.5 + 37.5) / 2)
    with pytest.raises(ValueError, match="different trial counts"):
        tables.success_row({"ureteroscopy": _per_task(1, 4), "ercp": _per_task(1, 3)}, tasks)
    # tables.md of a short run: its rows are not on the whole protocol, so Table 1 holds none of them,
    # they are listed apart with their intervals, and Table 2 says it was not measured.
    meta = {
        "profile": "t",
        "tasks": list(tasks),
        "shifts": [],
        "machine": "m",
        "date": "2026-01-01",
        "seconds": 60,
        "rows": {},
    }
    per_policy = {
        "endowam": {t: {**full[t], "seeds": [1000, 1001, 1002, 1003]} for t in tasks},
        "endowam_none": {t: {**none[t], "seeds": [1000, 1001, 1002, 1003]} for t in tasks},
    }
    md = report.markdown(
        {
            "meta": meta,
            "table1": t1,
            "table2": tables.table2(t1),
            "table3": {},
            "table4": {},
            "per_policy": per_policy,
        }
    )
    table1 = md[md.index("## Table 1") : md.index("## Rows not on")]
    apart = md[md.index("## Rows not on") : md.index("## Table 2")]
    assert "EndoWAM w/o Grounding DiT" not in table1
    assert (
        "| EndoWAM w/o Grounding DiT | 25.0 (5-70) | 50.0 (15-85) | 37.5 (14-69) | 4 (1000-1003) |" in apart
    )
    assert md[md.index("## Table 2") :].startswith("## Table 2: ablations\n\nNot measured")


def test_an_expert_summary_from_before_the_detours_is_run_again(tmp_path):
    """A work folder's expert JSON without "detours" (the expert before its stall detours) does not
    count as done: the reference row is measured again rather than shown from the older expert."""
    job = runner.expert_job("ercp", 2, tmp_path, "geometry")
    path = runner.expert_json(tmp_path, "ercp", "geometry")
    assert path == tmp_path / "expert" / "geometry" / "ercp.json" and "--shift geometry" in job.command_line()
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"episodes": 2, "success_rate": 1.0}) + "\n")
    assert not job.done()
    path.write_text(json.dumps({"episodes": 2, "success_rate": 1.0, "detours": True}) + "\n")
    assert job.done()
    assert not runner.expert_job("ercp", 3, tmp_path, "geometry").done()  # another trial count


def test_read_eval_refuses_an_inconsistent_folder(tmp_path):
    run = runner.EvalRun("endowam", None, tmp_path, trials=2, tasks=("ercp",))
    info = {"per_task": [{"task_group": "endoscope", "task_id": 0, "metrics": {"successes": [True, False]}}]}
    (tmp_path / "eval_info.json").write_text(json.dumps(info))
    rec = {"task": "ercp", "shift": None, "roll_offset_deg": 5.6, "steps": 10}
    lines = [
        {**rec, "seed": 1000, "outcome": "success", "is_success": True},
        {**rec, "seed": 1001, "outcome": "timeout", "is_success": False},
    ]
    run.outcomes.write_text("".join(json.dumps(x) + "\n" for x in lines))
    got = runner.read_eval(run)["ercp"]
    assert got["success"] == 1 and got["outcomes"]["timeout"] == 1 and got["seeds"] == [1000, 1001]
    # Batched envs log episodes in the order they end: matched to eval_info.json by seed.
    run.outcomes.write_text("".join(json.dumps(x) + "\n" for x in reversed(lines)))
    assert runner.read_eval(run)["ercp"] == got
    lines[1] = {**lines[1], "outcome": "success", "is_success": True}
    run.outcomes.write_text("".join(json.dumps(x) + "\n" for x in lines))
    with pytest.raises(ValueError, match="disagree"):
        runner.read_eval(run)


@pytest.mark.slow
def test_a_given_checkpoint_with_options_is_evaluated_and_merged_without_losing_other_rows(
    bench, tmp_path, monkeypatch, capsys
):
    """--checkpoint NAME=PATH: no data build, no training; the run's rows join the existing
    benchmark.json (the other policies' rows stay, each with its own provenance) and files in
    videos/ that this run did not write stay. With --policy-option NAME:KEY=VALUE (one run for both:
    each run costs a lerobot-eval and the expert's): lerobot-eval gets --policy.KEY=VALUE, Table 4
    measures the policy so configured, the row records it, and its evaluation has its own folder
    beside the plain run's, which a plain run of the same checkpoint therefore neither reuses nor clears."""
    import lerobot.policies.factory as factory

    work, out, _ = bench
    ckpt = runner.final_checkpoint(work / "train" / "endowam", 4)
    keep = out / "videos" / "someone_elses.mp4"
    keep.write_bytes(b"not ours")
    before = json.loads((out / "benchmark.json").read_text())
    built = []
    make_policy = factory.make_policy
    monkeypatch.setattr(factory, "make_policy", lambda cfg, **kw: built.append(cfg) or make_policy(cfg, **kw))
    given = ["--policies", "endowam", "--no-zero-shot", "--checkpoint", f"endowam={ckpt}"]
    rc, _, err = _bench_in_process(
        tmp_path / "work",
        out,
        *given,
        "--policy-option",
        "endowam:use_amp=false",
        "--policy-option",
        "endowam:noise_seed=7",
        monkeypatch=monkeypatch,
        capsys=capsys,
    )
    assert rc == 0, err[-3000:]
    assert not (tmp_path / "work" / "data").exists() and not (tmp_path / "work" / "train").exists()
    results = json.loads((out / "benchmark.json").read_text())
    assert set(results["table1"]) == set(before["table1"])  # lumen_servo kept
    assert results["table1"]["lumen_servo"] == before["table1"]["lumen_servo"]
    rows = results["meta"]["rows"]
    assert rows["endowam"]["checkpoint"].endswith("pretrained_model") and rows["endowam"]["steps"] == 4
    assert rows["lumen_servo"]["commit"] == before["meta"]["commit"]
    assert "policy_options" not in rows["lumen_servo"]
    # Table 4's speeds of a row are its own run's: the row names the machine that measured them.
    assert (
        rows["endowam"]["machine"] == results["meta"]["machine"] and "CPU cores" in rows["endowam"]["machine"]
    )
    assert keep.read_bytes() == b"not ours" and (out / "videos" / "endowam_ercp.mp4").is_file()
    # The options: Table 4's policy so configured, the row and its commands record them.
    assert [(c.use_amp, c.noise_seed) for c in built] == [(False, 7)]
    assert rows["endowam"]["policy_options"] == ["use_amp=false", "noise_seed=7"]
    evals = [c for c in rows["endowam"]["commands"] if "lerobot-eval" in c]
    assert evals and all("--policy.use_amp=false" in c and "--policy.noise_seed=7" in c for c in evals)
    assert results["table4"]["endowam"]["policy_options"] == ["use_amp=false", "noise_seed=7"]
    optioned = list(
        (tmp_path / "work" / "eval" / "endowam").glob("checkpoint_*_options_use_amp=false_noise_seed=7_*")
    )
    assert len(optioned) == 1 and (optioned[0] / "eval_info.json").is_file()
    # Beside the plain run's folder, not inside it: a plain run clears its own folder before it starts.
    plain = optioned[0].parent / optioned[0].name.split("_options_")[0]
    assert plain.name.startswith("checkpoint_") and plain not in optioned[0].parents
    # Refused before any work: a checkpoint that is no pretrained_model folder, not selected, of another
    # variant; an option malformed, of an unknown policy or field, a value LeRobot's parser refuses,
    # a key twice, a policy trained here or not selected.
    from lerobot_endowam.cli import endowam_benchmark as cli

    base = [*TINY, "--work-dir", str(tmp_path / "refused"), "--output-dir", str(tmp_path / "refused_out")]
    for argv, message in (
        (["--checkpoint", "endowam=/nonexistent"], "is not a pretrained_model folder"),
        (
            ["--policies", "lumen_servo", "--checkpoint", f"endowam={ckpt}"],
            "not among the selected --policies",
        ),
        (
            ["--policies", "endowam_none", "--checkpoint", f"endowam_none={ckpt}"],
            "its variant is 'fg', endowam_none is 'none'",
        ),
        ([*given, "--policy-option", "endowam:use_amp"], "KEY=VALUE"),
        ([*given, "--policy-option", "gpt:use_amp=false"], "NAME:KEY=VALUE"),
        ([*given, "--policy-option", "endowam:no_such_field=1"], "has no field 'no_such_field'"),
        ([*given, "--policy-option", "endowam:use_amp=maybe"], "LeRobot's parser refused"),
        ([*given, "--policy-option", "endowam:n_action_steps=99"], "LeRobot's parser refused"),
        (
            [*given, "--policy-option", "endowam:use_amp=false", "--policy-option", "endowam:use_amp=true"],
            "given twice",
        ),
        (["--policy-option", "endowam:use_amp=false"], "not to one trained in this run"),
        ([*given, "--policy-option", "lumen_servo:device=cpu"], "set by this command"),
        ([*given, "--policy-option", "lumen_servo:n_action_steps=1"], "not among the selected"),
    ):
        with pytest.raises(SystemExit) as exc:
            cli.main([*base, *argv])
        assert message in capsys.readouterr().err + str(exc.value.code), (argv, message)
    assert not (tmp_path / "refused").exists() and not (tmp_path / "refused_out").exists()


def test_a_given_checkpoints_row_counts_the_steps_its_recipe_card_records(tmp_path):
    """A checkpoint saved before its run's end (step 3600 of a 4800-step run): train_config.json
    says 4800, the recipe card 3600, and the row's budget is the card's."""
    from lerobot_endowam.cli.endowam_benchmark import checkpoint_provenance

    (tmp_path / "train_config.json").write_text(
        json.dumps({"steps": 4800, "batch_size": 16, "dataset": {"repo_id": "local/d"}})
    )
    row = checkpoint_provenance(tmp_path)
    assert row == {
        "checkpoint": str(tmp_path),
        "trained_env_version": "v0",  # no card says otherwise
        "steps": 4800,
        "batch_size": 16,
        "dataset": {"repo_id": "local/d"},
    }
    card = {"steps": 3600, "batch_size": 16, "dataset": {"env_version": "v1"}}
    (tmp_path / "endowam_recipe.json").write_text(json.dumps(card))
    row = checkpoint_provenance(tmp_path)
    assert row["steps"] == 3600 and row["batch_size"] == 16 and row["recipe"]["steps"] == 3600
    assert row["trained_env_version"] == "v1"


def test_a_v1_run_evaluates_in_v1_warns_about_v0_data_and_refuses_to_train(tmp_path, capsys):
    from lerobot_endowam.benchmark import report
    from lerobot_endowam.cli import endowam_benchmark

    run = runner.EvalRun("endowam_map_dagger3", None, tmp_path / "e", 32, ("ercp",), env_version="v1")
    job = runner.eval_job(
        run, catalog.BY_NAME["endowam_map_dagger3"], runner.REPO / "checkpoints/x", "cpu", tmp_path
    )
    assert "--env.version=v1" in job.command_line()
    assert "--env-version v1" in runner.expert_job("ercp", 32, tmp_path, env_version="v1").command_line()
    assert (
        "--env.version"
        not in runner.eval_job(
            runner.EvalRun("lumen_servo", None, tmp_path / "s", 32, ("ercp",)),
            catalog.BY_NAME["lumen_servo"],
            None,
            "cpu",
            tmp_path,
        ).command_line()
    )
    endowam_benchmark._warn_other_env_version(
        {"best": runner.REPO / "checkpoints/endowam_small_map_dagger3"}, "v1"
    )
    assert "trained on v0 data and is evaluated on v1" in capsys.readouterr().err
    results = {"meta": {"env_version": "v1", "rows": {"endowam_map_dagger3": {"trained_env_version": "v0"}}}}
    assert report.label(results, "endowam_map_dagger3").endswith("(trained on v0 data)")
    with pytest.raises(SystemExit, match="evaluates given checkpoints only"):
        endowam_benchmark.main(
            [
                "--profile",
                "quick",
                "--policies",
                "endowam",
                "--env-version",
                "v1",
                "--work-dir",
                str(tmp_path / "w"),
                "--output-dir",
                str(tmp_path / "o"),
            ]
        )
    with pytest.raises(ValueError, match="env's v0, this run is on v1"):
        tables.merge({"meta": {"tasks": ["ercp"]}}, {"meta": {"tasks": ["ercp"], "env_version": "v1"}})


def test_results_carry_repo_relative_paths_only():
    from lerobot_endowam.cli.endowam_benchmark import _repo_relative

    got = _repo_relative(
        {
            "c": [
                f"{runner.REPO}/.venv/bin/lerobot-eval --policy.path={runner.REPO}/checkpoints/e "
                "--config_path=/elsewhere/checkout/configs/a.json --x=/tmp/y/checkpoints/z"
            ]
        }
    )
    assert got == {
        "c": [
            ".venv/bin/lerobot-eval --policy.path=checkpoints/e --config_path=configs/a.json "
            "--x=/tmp/y/checkpoints/z"
        ]
    }  # a path outside any checkout stays as it is


def test_a_row_made_outside_the_benchmark_is_only_evaluated_from_its_checkpoint():
    dagger = catalog.BY_NAME["endowam_dagger"]
    assert dagger.made_by == "endowam-recipe endowam_small_dagger" and dagger.policy_type == "endowam"
    assert "endowam_dagger" not in [s.name for s in catalog.select(None)]  # a default run cannot make it
    assert "endowam_dagger" in [s.name for s in catalog.select(None, ("endowam_dagger",))]
    with pytest.raises(
        ValueError, match=r"endowam_dagger is made by endowam-recipe endowam_small_dagger.*--checkpoint"
    ):
        catalog.select(["lumen_servo", "endowam_dagger"])
    assert [s.name for s in catalog.select(["endowam_dagger"], ("endowam_dagger",))] == ["endowam_dagger"]


def test_the_budget_column_is_the_whole_lineage_or_says_it_is_not():
    from lerobot_endowam.benchmark.report import budget

    def of(row):
        return budget({"meta": {"rows": {"p": row}}}, "p")

    assert of({"steps": 300, "batch_size": 16}) == "300 x 16"  # trained from scratch in one run
    assert of({"steps": 2400, "batch_size": 16, "recipe": {"fine_tuned_from": {"path": "x"}}}) == (
        "2,400 x 16 (last stage only)"
    )
    assert of({}) == "—"
    lineage = {
        "steps": 8000,
        "batch_size": 16,
        "wall_minutes": 95.0,
        "uses": [],
        "stages": [{"kind": "train"}, {"kind": "data"}, {"kind": "train"}],
    }
    assert of({"steps": 2000, "batch_size": 16, "lineage": lineage}) == "8,000 x 16, 2 stages; 1 h 35 min"


def _a_run(tasks: list, **meta) -> dict:
    """A run's results as endowam-benchmark's main hands them to `write_results`: no rows finished."""
    return {
        "table1": {},
        "table2": {},
        "table3": {},
        "table4": {},
        "reference": {},
        "per_policy": {},
        "meta": {
            "profile": "t",
            "tasks": tasks,
            "shifts": [],
            "trials": 0,
            "parallel_jobs": 0,
            "files": {},
            "rows": {},
            **meta,
        },
    }


def test_a_failed_run_leaves_the_provenance_of_rows_it_did_not_produce(tmp_path):
    """A run with failed jobs adds only the rows it finished: the file's top-level meta (how its
    rows' run was made: trials, jobs, commands) stays as it was, every row stays, and tables.md is
    rewritten from the same rows."""
    from endowam_fixtures import REPO

    from lerobot_endowam.cli.endowam_benchmark import write_results

    committed = json.loads((REPO / "results" / "benchmark.json").read_text())
    (tmp_path / "benchmark.json").write_text(json.dumps(committed))
    profile = catalog.PROFILES["quick"]
    merged, _ = write_results(tmp_path, _a_run(committed["meta"]["tasks"]), profile, failed=True)
    written = json.loads((tmp_path / "benchmark.json").read_text())
    assert written == merged
    assert {k: v for k, v in written["meta"].items() if k != "files"} == {
        k: v for k, v in committed["meta"].items() if k != "files"
    }
    assert (
        written["table1"] == committed["table1"] and written["meta"]["trials"] == committed["meta"]["trials"]
    )
    # A run that completes is the file's last whole run: its meta is the top-level one.
    run = {**committed["meta"], "trials": 3, "parallel_jobs": 1, "files": {}, "rows": {}}
    merged, _ = write_results(tmp_path, _a_run(run.pop("tasks"), **run), profile, failed=False)
    assert merged["meta"]["trials"] == 3 and merged["table1"] == committed["table1"]


def test_a_table_that_fails_writes_no_file(tmp_path, monkeypatch):
    from lerobot_endowam.cli.endowam_benchmark import write_results

    previous = {"table1": {}, "meta": {"tasks": ["ercp"], "trials": 32, "rows": {}}}
    (tmp_path / "benchmark.json").write_text(json.dumps(previous))

    def fails(results):
        raise KeyError("ercp")

    monkeypatch.setattr(report, "markdown", fails)
    with pytest.raises(KeyError):
        write_results(tmp_path, _a_run(["ercp"]), catalog.PROFILES["quick"], failed=False)
    assert json.loads((tmp_path / "benchmark.json").read_text()) == previous
    assert not (tmp_path / "tables.md").exists()
