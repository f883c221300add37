"""`endowam-benchmark`: the whole chain at the smallest size, its files, its resume, and its tables."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from lerobot_endowam.benchmark import catalog, runner, tables

BIN = Path(sys.executable).parent
CLI_ENV = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
TINY = [
    "--quick", "--tasks", "ercp", "--shifts", "texture", "--policies", "lumen_servo", "endowam", "endowam_none",
    "--episodes-per-task", "1", "--steps", "4", "--trials", "1", "--zero-shot-trials", "1", "--speed-steps", "8",
]


def _bench(work: Path, out: Path, *extra: str, timeout: int = 900) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(BIN / "endowam-benchmark"), *TINY, "--work-dir", str(work), "--output-dir", str(out), *extra],
        capture_output=True, text=True, timeout=timeout, env=CLI_ENV,
    )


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
    assert set(t1) == {"lumen_servo", "endowam", "endowam_none"}
    for row in t1.values():
        assert set(row) == {"ercp", "average", "failures", "trials"} and row["trials"] == 1
        assert row["ercp"] in (0.0, 100.0) and row["average"] == row["ercp"]
        # the one episode either succeeded or is counted under exactly one failure kind
        assert sum(row["failures"].values()) == (0 if row["ercp"] == 100.0 else 1)
    assert set(results["table2"]) == {"endowam", "endowam_none", "lumen_servo"}
    assert set(results["table3"]) == {"endowam", "lumen_servo"} and "texture" in results["table3"]["endowam"]
    # Table 3's reference: the privileged expert ran under the shift itself (and solves it), on the same trials.
    expert = results["reference"]["expert_zero_shot"]
    assert set(expert) == {"texture", "average"} and expert["texture"]["trials"] == 1
    assert expert["texture"]["ercp"] == 100.0 == expert["average"]
    assert "--shift texture" in results["meta"]["commands"]["expert ercp shift=texture"]
    assert "--shift" not in results["meta"]["commands"]["expert ercp"]
    t4 = results["table4"]
    assert t4["lumen_servo"]["params"] == 0 and t4["endowam"]["params"] > t4["endowam_none"]["params"] > 0
    assert all(r["actions_per_s"] > 0 and r["threads"] == 1 for r in t4.values())
    meta = results["meta"]
    assert meta["steps"] == 4 and meta["eval_seed"] == catalog.EVAL_SEED and meta["not_run"] == {}
    assert "--steps=4" in meta["commands"]["train endowam"] and "lerobot-eval" in meta["commands"]["eval endowam"]
    assert results["per_policy"]["endowam"]["ercp"]["seeds"] == [catalog.EVAL_SEED]
    for name in ("table1.png", "attention.png", "attention.npz", "tables.md"):
        assert (out / name).stat().st_size > 1000, name
    assert (out / "videos" / "endowam_ercp.mp4").is_file() and (out / "videos" / "lumen_servo_ercp.mp4").is_file()
    md = (out / "tables.md").read_text()
    assert "Table 1" in md and "Table 4" in md and "EndoWAM w/o Grounding DiT" in md
    table3 = md[md.index("## Table 3"):md.index("## Table 4")]
    assert "| *privileged expert (reference)* | 100.0 | 100.0 |" in table3 and "| texture | 100.0 |" in table3
    # the checkpoint EndoWAM was evaluated from is the final one of the matched budget
    assert runner.final_checkpoint(work / "train" / "endowam", 4).joinpath("model.safetensors").is_file()


@pytest.mark.slow
def test_benchmark_rerun_skips_finished_jobs(bench):
    work, out, _ = bench
    outcomes = work / "eval" / "endowam" / "step_000004" / "outcomes.jsonl"
    before = outcomes.stat().st_mtime_ns
    res = _bench(work, out, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    assert "training" not in res.stderr and "evaluation" not in res.stderr  # no job bar: nothing ran again
    assert outcomes.stat().st_mtime_ns == before


@pytest.mark.slow
def test_benchmark_extends_a_finished_training(bench):
    """More --steps on the same work dir: lerobot-train resumes from the last checkpoint (its own
    --resume) instead of starting over, and the longer run is evaluated afresh."""
    work, out, _ = bench
    extra = ["--policies", "endowam", "--no-zero-shot", "--steps", "6"]
    res = _bench(work, out / "longer", *extra)
    assert res.returncode == 0, res.stderr[-3000:]
    log = (work / "logs" / "train_endowam.log").read_text()
    assert "--resume=true" in log.splitlines()[0] and "--steps=6" in log.splitlines()[0]
    assert runner.final_checkpoint(work / "train" / "endowam", 6).joinpath("model.safetensors").is_file()
    assert runner.final_checkpoint(work / "train" / "endowam", 4).joinpath("model.safetensors").is_file()
    results = json.loads((out / "longer" / "benchmark.json").read_text())
    assert results["meta"]["steps"] == 6 and (work / "eval" / "endowam" / "step_000006" / "eval_info.json").is_file()


def test_benchmark_refuses_unknown_names(tmp_path):
    """In process (the entry point's own main; the subprocess runs above cover the installed script)."""
    from lerobot_endowam.cli import endowam_benchmark as cli

    for argv, message in ((["--policies", "gpt"], r"Unknown policy \['gpt'\]"),
                          (["--tasks", "colonoscopy"], r"Unknown task \['colonoscopy'\]")):  # fmt: skip
        with pytest.raises(SystemExit, match=message):
            cli.main(["--quick", "--work-dir", str(tmp_path / "work"), "--output-dir", str(tmp_path / "out"), *argv])
    assert not (tmp_path / "work").exists() and not (tmp_path / "out").exists()  # refused before any work


def _per_task(success: int, trials: int, **fails: int) -> dict:
    outcomes = {"success": success, "lumen_loss": 0, "wall_impaction": 0, "timeout": 0, **fails}
    return {"success": success, "trials": trials, "outcomes": outcomes}


def test_tables_from_counts():
    tasks = ("ureteroscopy", "ercp")
    full = {"ureteroscopy": _per_task(3, 4, timeout=1), "ercp": _per_task(4, 4)}
    none = {"ureteroscopy": _per_task(1, 4, lumen_loss=3), "ercp": _per_task(2, 4, wall_impaction=2)}
    t1 = {"endowam": tables.success_row(full, tasks), "endowam_none": tables.success_row(none, tasks)}
    assert t1["endowam"] == {"ureteroscopy": 75.0, "ercp": 100.0, "average": 87.5,
                             "failures": {"lumen_loss": 0, "wall_impaction": 0, "timeout": 1}, "trials": 4}
    assert tables.table2(t1)["endowam_none"]["delta_average"] == pytest.approx(37.5 - 87.5)
    t3 = tables.table3({"endowam": {"texture": full, "geometry": none}}, tasks)
    assert t3["endowam"]["average"] == pytest.approx((87.5 + 37.5) / 2)
    with pytest.raises(ValueError, match="different trial counts"):
        tables.success_row({"ureteroscopy": _per_task(1, 4), "ercp": _per_task(1, 3)}, tasks)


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
    lines = [{**rec, "seed": 1000, "outcome": "success", "is_success": True},
             {**rec, "seed": 1001, "outcome": "timeout", "is_success": False}]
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
def test_a_given_checkpoint_is_evaluated_and_merged_without_losing_other_rows(bench, tmp_path, capsys):
    """--checkpoint NAME=PATH: no data build, no training; the run's rows join the existing
    benchmark.json (the other policies' rows stay, each with its own provenance) and files in
    videos/ that this run did not write stay."""
    work, out, _ = bench
    ckpt = runner.final_checkpoint(work / "train" / "endowam", 4)
    keep = out / "videos" / "someone_elses.mp4"
    keep.write_bytes(b"not ours")
    before = json.loads((out / "benchmark.json").read_text())
    res = _bench(tmp_path / "work", out, "--policies", "endowam", "--no-zero-shot", "--checkpoint", f"endowam={ckpt}")
    assert res.returncode == 0, res.stderr[-3000:]
    assert not (tmp_path / "work" / "data").exists() and not (tmp_path / "work" / "train").exists()
    results = json.loads((out / "benchmark.json").read_text())
    assert set(results["table1"]) == set(before["table1"])  # lumen_servo and endowam_none kept
    assert results["table1"]["lumen_servo"] == before["table1"]["lumen_servo"]
    rows = results["meta"]["rows"]
    assert rows["endowam"]["checkpoint"].endswith("pretrained_model") and rows["endowam"]["steps"] == 4
    assert rows["lumen_servo"]["commit"] == before["meta"]["commit"]
    # Table 4's speeds of a row are its own run's: the row names the machine that measured them.
    assert rows["endowam"]["machine"] == results["meta"]["machine"] and "CPU cores" in rows["endowam"]["machine"]
    assert keep.read_bytes() == b"not ours" and (out / "videos" / "endowam_ercp.mp4").is_file()
    # Refused before any work (in process: the installed script's start-up is covered above).
    from lerobot_endowam.cli import endowam_benchmark as cli

    base = [*TINY, "--work-dir", str(tmp_path / "refused"), "--output-dir", str(tmp_path / "refused_out")]
    with pytest.raises(SystemExit):
        cli.main([*base, "--checkpoint", "endowam=/nonexistent"])
    assert "is not a pretrained_model folder" in capsys.readouterr().err
    for argv, message in ((["--policies", "lumen_servo", "--checkpoint", f"endowam={ckpt}"], "not among the selected --policies"),
                          (["--policies", "endowam_none", "--checkpoint", f"endowam_none={ckpt}"],
                           "its variant is 'fg', endowam_none is 'none'")):  # fmt: skip
        with pytest.raises(SystemExit, match=message):
            cli.main([*base, *argv])
    assert not (tmp_path / "refused").exists() and not (tmp_path / "refused_out").exists()


def test_results_carry_repo_relative_paths_only():
    from lerobot_endowam.cli.endowam_benchmark import _repo_relative

    got = _repo_relative({"c": [f"{runner.REPO}/.venv/bin/lerobot-eval --policy.path={runner.REPO}/checkpoints/e "
                                "--config_path=/elsewhere/checkout/configs/a.json --x=/tmp/y/checkpoints/z"]})
    assert got == {"c": [".venv/bin/lerobot-eval --policy.path=checkpoints/e --config_path=configs/a.json "
                         "--x=/tmp/y/checkpoints/z"]}  # a path outside any checkout stays as it is


def test_a_row_made_outside_the_benchmark_is_only_evaluated_from_its_checkpoint():
    dagger = catalog.BY_NAME["endowam_dagger"]
    assert dagger.made_by == "scripts/dagger_endowam.sh" and dagger.policy_type == "endowam"
    assert "endowam_dagger" not in [s.name for s in catalog.select(None)]  # a default run cannot make it
    assert "endowam_dagger" in [s.name for s in catalog.select(None, ("endowam_dagger",))]
    with pytest.raises(ValueError, match=r"endowam_dagger is made by scripts/dagger_endowam.sh.*--checkpoint"):
        catalog.select(["lumen_servo", "endowam_dagger"])
    assert [s.name for s in catalog.select(["endowam_dagger"], ("endowam_dagger",))] == ["endowam_dagger"]


def test_the_budget_column_says_which_checkpoints_ship():
    from lerobot_endowam.benchmark.tables import _budget

    def budget(row):
        return _budget({"meta": {"rows": {"p": row}}}, "p")

    assert budget({"steps": 300, "batch_size": 16}) == "300 x 16"
    assert budget({"steps": 6000, "batch_size": 16, "checkpoint": "checkpoints/endowam_small"}) == "6000 x 16 (shipped)"
    assert budget({"steps": 3300, "batch_size": 16, "checkpoint": "outputs/r/train_act/checkpoints/003300/"
                   "pretrained_model"}) == "3300 x 16 (its run's checkpoint)"
    assert budget({}) == "—"
