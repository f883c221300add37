"""endowam-learning-curve's bookkeeping: one row per checkpoint, cached by weights, fine-tunes offset."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from lerobot_endowam.benchmark import learning_curve as lc
from lerobot_endowam.cli import endowam_learning_curve as lc_cli


def fake_run(root: Path, steps: list[int], policy: str = "endowam") -> Path:
    for s in steps:
        d = root / "checkpoints" / f"{s:06d}" / "pretrained_model"
        d.mkdir(parents=True)
        (d / "model.safetensors").write_bytes(f"weights {s}".encode())
        (d / "config.json").write_text(json.dumps({"type": policy}))
    return root


@pytest.fixture
def calls(monkeypatch):
    """Replace the two evaluations by fakes that record which checkpoints they saw."""
    seen = {"offline": [], "closed_loop": []}

    def offline(ckpt, heldout, max_samples):
        seen["offline"].append(ckpt.parent.name)
        return {"samples": 1, "acc_insertion": 0.5, "acc_roll": 0.5, "acc_bending": 0.5}

    def closed(ckpt, out_dir, episodes, seed, env_version="v0"):
        seen["closed_loop"].append(out_dir.name)
        per_task = {
            t: {
                "success": 1,
                "trials": episodes,
                "outcomes": {"success": 1, "wall_impaction": episodes - 1, "lumen_loss": 0, "timeout": 0},
            }
            for t in lc.PROCEDURES
        }
        return {
            "seeds": [seed, seed + episodes - 1],
            "per_task": per_task,
            "success_rate": dict.fromkeys(lc.PROCEDURES, 1 / episodes),
            "average": 1 / episodes,
        }

    monkeypatch.setattr(lc, "offline_accuracy", offline)
    monkeypatch.setattr(lc, "closed_loop", closed)
    return seen


def test_fine_tune_continues_the_curve_and_cached_rows_are_not_rerun(tmp_path, calls):
    out = tmp_path / "curve"
    bc = fake_run(tmp_path / "bc", [1000, 2000])
    dagger = fake_run(tmp_path / "dagger", [500, 1000])
    lc.curve(bc, tmp_path, out, episodes=4, label="endowam", work=tmp_path / "work")
    lc.curve(
        dagger, tmp_path, out, episodes=4, label="endowam_dagger", work=tmp_path / "work", step_offset=2000
    )
    result = json.loads(out.with_suffix(".json").read_text())
    assert sorted(result["endowam"]["checkpoints"], key=int) == ["1000", "2000"]
    assert sorted(result["endowam_dagger"]["checkpoints"], key=int) == ["2500", "3000"]
    assert result["endowam_dagger"]["step_offset"] == 2000 and "step_offset" not in result["endowam"]
    assert calls["closed_loop"] == ["step001000", "step002000", "step002500", "step003000"]
    assert out.with_suffix(".png").stat().st_size > 0

    # A rerun evaluates only what is new or changed.
    (dagger / "checkpoints" / "001000" / "pretrained_model" / "model.safetensors").write_bytes(b"retrained")
    lc.curve(
        dagger, tmp_path, out, episodes=4, label="endowam_dagger", work=tmp_path / "work", step_offset=2000
    )
    assert calls["closed_loop"][4:] == ["step003000"] and calls["offline"][4:] == ["001000"]

    # --refresh-offline recomputes the offline numbers of the cached rows, never their closed loop.
    before = json.loads(out.with_suffix(".json").read_text())["endowam"]["checkpoints"]
    lc.curve(bc, tmp_path, out, episodes=4, label="endowam", work=tmp_path / "work", refresh_offline=True)
    after = json.loads(out.with_suffix(".json").read_text())["endowam"]["checkpoints"]
    assert calls["offline"][5:] == ["001000", "002000"] and calls["closed_loop"][5:] == []
    assert {k: r["closed_loop"] for k, r in after.items()} == {k: r["closed_loop"] for k, r in before.items()}

    with pytest.raises(ValueError, match="holds 'endowam_dagger' with step_offset 2000, not 1000"):
        lc.curve(
            dagger,
            tmp_path,
            out,
            episodes=4,
            label="endowam_dagger",
            work=tmp_path / "work",
            step_offset=1000,
        )

    # A baseline's run is its own curve, recorded with its policy; a label of another policy's run is refused.
    act = fake_run(tmp_path / "act", [500], policy="act")
    lc.curve(act, tmp_path, out, episodes=4, label="act", work=tmp_path / "work")
    result = json.loads(out.with_suffix(".json").read_text())
    assert result["act"]["policy"] == "act" and result["endowam"]["policy"] == "endowam"
    with pytest.raises(
        ValueError, match=r"holds 'endowam' \(policy endowam\) but .* trains policy act; use another --label"
    ):
        lc.curve(act, tmp_path, out, episodes=4, label="endowam", work=tmp_path / "work")


def test_a_label_keeps_its_train_dir(tmp_path, calls):
    out = tmp_path / "curve"
    lc.curve(fake_run(tmp_path / "a", [10]), tmp_path, out, episodes=2, label="r", work=tmp_path / "work")
    with pytest.raises(ValueError, match=r"holds 'r' from .*a, not .*b; use another --label"):
        lc.curve(fake_run(tmp_path / "b", [10]), tmp_path, out, episodes=2, label="r", work=tmp_path / "work")
    assert calls["closed_loop"] == ["step000010"]


def test_a_label_keeps_its_env_version(tmp_path, calls):
    out, run = tmp_path / "curve", fake_run(tmp_path / "a", [10])
    lc.curve(run, tmp_path, out, episodes=2, label="r", work=tmp_path / "work", env_version="v1")
    assert json.loads(out.with_suffix(".json").read_text())["r"]["env_version"] == "v1"
    with pytest.raises(ValueError, match="holds 'r' evaluated on v1, not v0; use another --label"):
        lc.curve(run, tmp_path, out, episodes=2, label="r", work=tmp_path / "work")


def test_a_finished_eval_of_other_weights_is_refused_not_reused(tmp_path, monkeypatch):
    """The runner skips a finished lerobot-eval folder; the learning curve stamps the weights it
    evaluated there, so a retrained checkpoint at the same step is evaluated afresh or refused."""
    (ckpt,) = [p for _, p in lc.checkpoints(fake_run(tmp_path / "run", [5]))]
    out_dir = tmp_path / "work" / "step000005"
    ran = []

    def fake_jobs(jobs, **kw):  # as the runner: a finished folder is skipped, any other started afresh
        if jobs[0].done():
            jobs[0].status = "skipped"
            return
        ran.append(jobs[0].log)
        if out_dir.exists():  # as the runner's prepare(): a fresh evaluation starts in an empty folder
            shutil.rmtree(out_dir)
        out_dir.mkdir(parents=True)
        (out_dir / "eval_info.json").write_text("{}")
        (out_dir / "outcomes.jsonl").write_text(
            "".join(json.dumps({"seed": 3000, "task": t, "outcome": "success"}) + "\n" for t in lc.PROCEDURES)
        )
        jobs[0].status = "ok"

    monkeypatch.setattr(lc, "run_jobs", fake_jobs)
    monkeypatch.setattr(lc, "read_eval", lambda run: {t: {"success": 1, "trials": 1} for t in run.tasks})
    assert lc.closed_loop(ckpt, out_dir, episodes=1)["average"] == 1.0
    assert (out_dir / "weights.txt").read_text().split() == [lc.file_digest(ckpt / "model.safetensors")]
    lc.closed_loop(ckpt, out_dir, episodes=1)  # the same weights: skipped, the stamp kept
    assert len(ran) == 1 and (out_dir / "weights.txt").is_file()
    (ckpt / "model.safetensors").write_bytes(b"retrained")
    with pytest.raises(ValueError, match="finished lerobot-eval of other weights"):
        lc.closed_loop(ckpt, out_dir, episodes=1)
    (out_dir / "weights.txt").unlink()  # unrecorded weights: refused as well
    with pytest.raises(ValueError, match="or of unrecorded ones"):
        lc.closed_loop(ckpt, out_dir, episodes=1)
    assert len(ran) == 1 and (out_dir / "eval_info.json").exists()  # nothing deleted


def test_best_checkpoint_is_the_most_dev_successes_later_on_a_tie_and_needs_every_row(
    tmp_path, calls, capsys
):
    out = tmp_path / "curve"
    run = fake_run(tmp_path / "dagger", [400, 800, 1200])
    lc.curve(run, tmp_path, out, episodes=4, label="d", work=tmp_path / "work", step_offset=100)
    result = json.loads(out.with_suffix(".json").read_text())
    for step, avg in (("500", 0.5), ("900", 0.75), ("1300", 0.75)):
        result["d"]["checkpoints"][step]["closed_loop"]["average"] = avg
    out.with_suffix(".json").write_text(json.dumps(result))
    step, ckpt = lc.best_checkpoint(out.with_suffix(".json"), "d", run)
    assert (
        step == 1200 and ckpt == run / "checkpoints" / "001200" / "pretrained_model"
    )  # 0.75 twice: the later
    result["d"]["checkpoints"]["900"]["closed_loop"]["average"] = 0.8
    out.with_suffix(".json").write_text(json.dumps(result))
    assert lc.main(["--best", str(out.with_suffix(".json")), "d", str(run)]) == 0
    assert capsys.readouterr().out.split() == [
        "800",
        str(run / "checkpoints" / "000800" / "pretrained_model"),
    ]
    # retrained weights, a checkpoint not evaluated yet, or an unknown run: refused, never skipped
    (run / "checkpoints" / "000400" / "pretrained_model" / "model.safetensors").write_bytes(b"retrained")
    with pytest.raises(ValueError, match="no closed-loop result for .*000400"):
        lc.best_checkpoint(out.with_suffix(".json"), "d", run)
    with pytest.raises(ValueError, match="holds no run 'e'"):
        lc.best_checkpoint(out.with_suffix(".json"), "e", run)
    with pytest.raises(SystemExit):
        lc.main(["--best", str(out.with_suffix(".json")), "e", str(run)])
    assert "holds no run 'e'" in capsys.readouterr().err


def test_cli_refuses_a_negative_offset_and_protocol_seeds(tmp_path, capsys):
    run = fake_run(tmp_path / "run", [10])
    held = tmp_path / "held" / "meta"
    held.mkdir(parents=True)
    (held / "info.json").write_text("{}")
    base = ["--train-dir", str(run), "--heldout", str(held.parent), "--out", str(tmp_path / "c")]
    for extra, message in (
        (["--step-offset", "-1"], "--step-offset must be >= 0"),
        (["--seed", "990", "--episodes", "16"], "seeds 1000-1999 are the evaluation protocol's"),
    ):
        with pytest.raises(SystemExit) as e:
            lc_cli.main([*base, *extra])
        assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "c.json").exists()


def test_offline_accuracy_splits_the_executed_action_by_phase(mini_endomotion, tmp_path, monkeypatch):
    """The per-phase rows partition the labels the overall accuracy counts: each phase holds the valid
    executed-action labels of its frames, and their count-weighted accuracies pool to the overall one.
    (The mini dataset is all entrance; its frames are given phases by index here.)"""
    import numpy as np
    import torch
    from endowam_fixtures import load_dataset
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_endowam.endomotion import schema
    from lerobot_endowam.policies.endowam.configuration_endowam import EndoWAMConfig

    torch.set_num_threads(1)
    root = mini_endomotion
    cfg = EndoWAMConfig(
        device="cpu", image_size=64, lambda_box=1.0, lambda_region_map=1.0
    )  # both current-region heads
    ds = load_dataset(root, cfg)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    for part in (policy, pre, post):
        part.save_pretrained(tmp_path)
    real = LeRobotDataset.__getitem__

    def with_phase(self, i):
        item = real(self, i)
        item[schema.PHASE] = torch.full_like(item[schema.PHASE], float(i % 3))
        return item

    monkeypatch.setattr(LeRobotDataset, "__getitem__", with_phase)
    result = lc.offline_accuracy(tmp_path, root, max_samples=12, batch_size=6)
    idx = np.linspace(0, len(ds) - 1, 12).round().astype(int)
    valid = [not bool(ds[int(i)][f"{schema.ACTION}_is_pad"][0]) for i in idx]
    boxed = [bool(ds[int(i)][schema.TARGET_VALID].reshape(-1)[0] > 0.5) for i in idx]
    rows = result["by_phase"]
    assert list(rows) == ["entrance", "traversal", "localization"]
    assert [rows[p]["labels"] for p in rows] == [
        sum(v for i, v in zip(idx, valid, strict=True) if i % 3 == k) for k in range(3)
    ]
    # The box head's centre error counts the frames with an annotated region, phase by phase.
    assert [rows[p].get("boxes", 0) for p in rows] == [
        sum(b for i, b in zip(idx, boxed, strict=True) if i % 3 == k) for k in range(3)
    ]
    assert sum(boxed) > 0
    for row in rows.values():
        if "boxes" in row:
            assert 0.0 <= row["box_centre_error_median"] <= row["box_centre_error_p90"]
            # The region map's centre, on the same frames.
            assert (
                row["maps"] == row["boxes"]
                and 0.0 <= row["map_centre_error_median"] <= row["map_centre_error_p90"]
            )
    total = sum(row["labels"] for row in rows.values())
    for axis in ("insertion", "roll", "bending"):
        pooled = sum(row["labels"] * row[f"acc_{axis}"] for row in rows.values()) / total
        assert pooled == pytest.approx(result[f"acc_{axis}"], abs=1e-9)
    assert "acc_roll_annotated_map" not in result  # only a policy that reads the map has it


def test_offline_accuracy_with_the_annotated_region_in_the_map_s_place(mini_endomotion, tmp_path):
    """A map-conditioned policy's accuracy is also measured with the annotated box's coverage in the
    predicted map's place: equal to the plain one while the expert ignores the map (its embedding
    starts at zero), different once it reads it."""
    import torch
    from endowam_fixtures import load_dataset
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_endowam.policies.endowam.configuration_endowam import EndoWAMConfig

    torch.set_num_threads(1)
    cfg = EndoWAMConfig(device="cpu", image_size=64, lambda_region_map=1.0, map_conditioning=True)
    ds = load_dataset(mini_endomotion, cfg)
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=ds.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats)
    for part in (policy, pre, post):
        part.save_pretrained(tmp_path / "zero")
    with torch.no_grad():
        policy.model.action_expert.region_proj[-1].weight.normal_(0, 3.0)
        policy.model.action_expert.head[-1].weight.mul_(30.0)  # decisive logits: the map moves the argmax
    for part in (policy, pre, post):
        part.save_pretrained(tmp_path / "reads")
    zero = lc.offline_accuracy(tmp_path / "zero", mini_endomotion, max_samples=12, batch_size=6)
    reads = lc.offline_accuracy(tmp_path / "reads", mini_endomotion, max_samples=12, batch_size=6)
    axes = ("insertion", "roll", "bending")
    assert all(zero[f"acc_{a}_annotated_map"] == zero[f"acc_{a}"] for a in axes)
    assert any(reads[f"acc_{a}_annotated_map"] != reads[f"acc_{a}"] for a in axes)
    assert all(f"acc_{a}_annotated_map" in row for row in reads["by_phase"].values() for a in axes)


def _act_checkpoint(root: Path, out: Path) -> None:
    """A random-weight ACT saved as lerobot-train saves it for the mini EndoMotion build."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    meta = LeRobotDatasetMetadata("local/mini_endomotion", root=root)
    cfg = ACTConfig(
        device="cpu",
        chunk_size=6,
        n_action_steps=1,
        dim_model=32,
        dim_feedforward=64,
        n_heads=2,
        n_encoder_layers=1,
        n_decoder_layers=1,
        use_vae=False,
        pretrained_backbone_weights=None,
    )
    torch.manual_seed(0)
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(policy.config, dataset_stats=meta.stats)
    for part in (policy, pre, post):
        part.save_pretrained(out)


def test_offline_accuracy_of_a_continuous_policy_bins_its_commands_like_the_labels(
    mini_endomotion, tmp_path, monkeypatch
):
    """ACT's chunk, un-normalised by its post-processor and binned with the labels' edges: an ACT
    that outputs the (normalised) true chunk scores 1 on every axis and chunk position; one that
    outputs zeros (the dataset's mean command) hits exactly the labels in the mean command's bins,
    and the mini build's labels are not all there."""
    import numpy as np
    import torch
    from lerobot.policies.act.modeling_act import ACTPolicy

    from lerobot_endowam.endomotion import schema
    from lerobot_endowam.policies.endowam.modeling_endowam import action_labels

    torch.set_num_threads(1)
    _act_checkpoint(mini_endomotion, tmp_path)
    seen = {}

    def oracle(self, batch):  # the pre-processed batch holds the normalised action chunk
        seen["shape"] = tuple(batch[schema.ACTION].shape)
        return batch[schema.ACTION].clone()

    monkeypatch.setattr(ACTPolicy, "predict_action_chunk", oracle)
    right = lc.offline_accuracy(tmp_path, mini_endomotion, max_samples=12, batch_size=6)
    assert seen["shape"][1:] == (6, 3)
    for axis in ("insertion", "roll", "bending"):
        assert right[f"acc_{axis}"] == 1.0 and right[f"acc_{axis}_chunk"] == 1.0

    # A zero output is the dataset's mean command once ACT's post-processor un-normalises it (MEAN_STD):
    # its bins then hit exactly the labels that fall in the mean command's bins.
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    mean = torch.as_tensor(
        LeRobotDatasetMetadata("local/mini_endomotion", root=mini_endomotion).stats[schema.ACTION]["mean"],
        dtype=torch.float32,
    )
    mean_bins = action_labels(mean, 5)[0].numpy()
    monkeypatch.setattr(
        ACTPolicy, "predict_action_chunk", lambda self, batch: torch.zeros_like(batch[schema.ACTION])
    )
    frames = lc.baseline_heldout_frames(tmp_path, mini_endomotion, max_samples=12, batch_size=6)
    assert frames["hit"].shape == frames["valid"].shape == frames["bins"].shape == (12, 6, 3)
    want = frames["bins"] == mean_bins
    assert np.array_equal(frames["hit"].astype(bool), want)
    valid = frames["valid"][:, 0] > 0
    assert valid.any() and not want[:, 0][valid].all()  # not every label is the mean's bin: the test can fail


def test_the_current_action_is_found_in_each_policy_s_chunk():
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    assert lc.current_action_index(ACTConfig()) == 0
    assert lc.current_action_index(DiffusionConfig(n_obs_steps=2)) == 1  # actions from t-1 on
    assert lc.current_action_index(DiffusionConfig(n_obs_steps=3, horizon=16, n_action_steps=8)) == 2
    assert lc.current_frame_index(ACTConfig()) == 0  # the current frame alone
    assert lc.current_frame_index(DiffusionConfig(n_obs_steps=2)) == 1  # frames t-1, t
