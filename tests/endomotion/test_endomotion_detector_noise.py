"""`--detector-noise`: the labels of one recording under the realistic and the noise-free detector."""

from __future__ import annotations

import numpy as np
import pytest

from lerobot_endowam.analysis.label_agreement import agreement, labels_of
from lerobot_endowam.endomotion.annotate import DETECTOR_NOISE, annotator_config
from lerobot_endowam.endomotion.build import BuildConfig
from lerobot_endowam.endomotion.detect import DetectorNoise
from lerobot_endowam.endomotion.labels import LabelRule
from lerobot_endowam.endomotion.rollouts import ActionNoise, record
from lerobot_env_endoscope.env import EndoscopeEnv


@pytest.fixture(scope="module")
def recording():
    env = EndoscopeEnv("esophagoscopy", image_size=64, roll_offset_deg=0.0, max_episode_steps=60)
    try:
        return record(env, 7001, ActionNoise())
    finally:
        env.close()


def _bins(rec, noise: str, seed: int) -> np.ndarray:
    return labels_of(rec, noise, seed, LabelRule.for_task(rec.task))[0]


def test_noise_free_labels_are_a_function_of_the_recording(recording):
    assert len(recording) >= 40
    np.testing.assert_array_equal(_bins(recording, "off", 1), _bins(recording, "off", 2))


def test_realistic_labels_depend_on_the_detector_noise(recording):
    a, b = _bins(recording, "realistic", 1), _bins(recording, "realistic", 2)
    assert (a != b).any(axis=1).mean() > 0.05  # the noise moves a label on more than 1 frame in 20


def test_annotator_config_names():
    assert annotator_config("off").noise == DetectorNoise.off()
    assert annotator_config("realistic").noise == DetectorNoise()
    assert set(DETECTOR_NOISE) == {"realistic", "off"}
    with pytest.raises(ValueError, match=r"detector noise must be one of \['off', 'realistic'\], got 'none'"):
        annotator_config("none")


def test_the_detector_noise_is_part_of_the_build_plan(tmp_path):
    kw = {"root": tmp_path / "d", "repo_id": "local/d", "episodes_per_task": 1}
    off = BuildConfig(**kw).plan()  # the dataset default
    realistic = BuildConfig(**kw, annotator=annotator_config("realistic")).plan()
    assert off["annotator"]["noise"]["miss_rate"] == 0.0
    assert realistic["annotator"]["noise"]["miss_rate"] == DetectorNoise().miss_rate > 0
    assert {k: v for k, v in off.items() if k != "annotator"} == {
        k: v for k, v in realistic.items() if k != "annotator"
    }


def test_build_dataset_hands_the_target_distance_to_the_annotator(tmp_path, monkeypatch):
    """--target-distance depth builds the labels of the shipped checkpoint (the depth map's distance);
    the default is the apparent distance. The plan (and so a resumed build's check) records it."""
    from lerobot_endowam.cli import endowam_build_dataset
    from lerobot_endowam.endomotion import build as build_module
    from lerobot_endowam.endomotion import card

    seen = []  # the configs the CLI builds with (the build itself is not run)
    monkeypatch.setattr(build_module, "build", lambda config, progress: seen.append(config) or {})
    monkeypatch.setattr(card, "statistics", lambda root: None)
    monkeypatch.setattr(card, "table", lambda stats: "")
    for extra in ([], ["--target-distance", "depth"]):
        assert (
            endowam_build_dataset.main(
                [
                    "--root",
                    str(tmp_path / "d"),
                    "--repo-id",
                    "local/d",
                    "--episodes-per-task",
                    "1",
                    "--no-progress",
                    *extra,
                ]
            )
            == 0
        )
    assert [c.annotator.target_distance for c in seen] == ["apparent", "depth"]
    assert [c.plan()["annotator"]["target_distance"] for c in seen] == ["apparent", "depth"]


@pytest.mark.parametrize("command", ["cli.endowam_build_dataset", "analysis.rule_closed_loop"])
def test_clis_refuse_an_unknown_detector_noise(command, capsys, tmp_path):
    import importlib

    main = importlib.import_module(f"lerobot_endowam.{command}").main
    argv = ["--detector-noise", "none"]
    if command == "cli.endowam_build_dataset":
        argv += ["--root", str(tmp_path / "d"), "--repo-id", "local/d", "--episodes-per-task", "1"]
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    assert "invalid choice: 'none'" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_agreement_reports_the_noise_share_per_axis():
    out = agreement("esophagoscopy", [7001], image_size=64)
    assert out["frames"] > 40 and out["bins"] == 5
    assert out["off_vs_off"] == {"insertion": 1.0, "roll": 1.0, "bending": 1.0}
    realistic = out["realistic_vs_realistic"]
    assert set(realistic) == {"insertion", "roll", "bending"} and min(realistic.values()) < 1.0


def test_label_agreement_refuses_protocol_seeds(capsys):
    from lerobot_endowam.analysis.label_agreement import main

    with pytest.raises(SystemExit) as e:
        main(["--seed", "998", "--episodes", "3"])
    assert e.value.code == 2 and "evaluation protocol's seeds 1000-1999" in capsys.readouterr().err
