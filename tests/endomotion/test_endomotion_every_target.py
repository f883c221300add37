"""--every-target: one anatomy recorded once per target of its procedure (the env's reset option)."""

import json

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_endowam.cli import endowam_build_dataset as build_dataset
from lerobot_endowam.endomotion import card, schema
from lerobot_endowam.endomotion.build import BuildConfig
from lerobot_endowam.endomotion.trajectory_plan import slots
from lerobot_env_endoscope.env import EndoscopeEnv
from lerobot_env_endoscope.procedures import TARGET_CHOICES


def test_the_reset_option_moves_the_target_and_keeps_the_anatomy():
    env = EndoscopeEnv("ureteroscopy", image_size=32)
    env.reset(seed=3000)  # the lower calyx's seed
    drawn = env.lumen
    assert drawn.target_choice == "lower"
    env.reset(seed=3000, options={"target": "upper"})
    moved = env.lumen
    assert moved.target_choice == "upper" and "upper calyx" in env.task_description
    for name, tube in drawn.tubes.items():  # the same lumen, calyx for calyx
        assert np.array_equal(tube.points, moved.tubes[name].points), name
    assert moved.target.tube == "upper" and drawn.target.tube == "lower"
    assert (
        moved.path.points[-1].tolist() != drawn.path.points[-1].tolist()
    )  # the path leads into the upper calyx
    with pytest.raises(
        ValueError, match=r"target 'distal' is not a target of ureteroscopy.*upper, middle, lower"
    ):
        env.reset(seed=3000, options={"target": "distal"})
    # Keys of wrappers (LeRobot's FreezeAfterEpisodeEnd passes one) are theirs: the seed's own target.
    env.reset(seed=3000, options={"lerobot_new_rollout": True})
    assert env.lumen.target_choice == "lower"


def test_every_target_gives_each_slot_once_per_target_with_the_same_seeds():
    plain = slots(["ureteroscopy", "esophagoscopy", "ercp"], 2, 0)
    every = slots(["ureteroscopy", "esophagoscopy", "ercp"], 2, 0, every_target=True)
    assert len(plain) == 6 and len(every) == 2 * (3 + 2 + 1)
    for s in plain:
        mine = [e for e in every if (e.task, e.index) == (s.task, s.index)]
        assert [e.target for e in mine] == list(TARGET_CHOICES[s.task])
        assert all(e.seeds == s.seeds for e in mine)
    assert len({e.name for e in every}) == len(every)  # one part folder each
    assert [s.name for s in plain][:2] == [
        "ureteroscopy-00000",
        "esophagoscopy-00000",
    ]  # unchanged without it
    kw = {"root": "d", "repo_id": "local/d", "episodes_per_task": 1}
    assert (
        "every_target" not in BuildConfig(**kw).plan()
    )  # plans (and fingerprints) of earlier builds unchanged
    assert BuildConfig(**kw, every_target=True).plan()["every_target"] is True


def test_build_every_target_records_each_calyx_in_one_lumen(tmp_path, capsys):
    root = tmp_path / "every"
    assert (
        build_dataset.main(
            [
                "--root",
                str(root),
                "--repo-id",
                "local/every",
                "--episodes-per-task",
                "1",
                "--seed",
                "0",
                "--tasks",
                "ureteroscopy",
                "--rolls",
                "1",
                "--image-size",
                "32",
                "--every-target",
                "--no-progress",
            ]
        )
        == 0
    )
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["episodes"] == 3
    ds = LeRobotDataset("local/every", root=root, video_backend="pyav")
    tasks = {int(e): ds.meta.episodes[int(e)]["tasks"][0] for e in range(ds.num_episodes)}
    assert sorted(t.split(" calyx")[0].split()[-1] for t in tasks.values()) == ["lower", "middle", "upper"]
    assert card.statistics(root)["ureteroscopy"]["trajectories"] == 3  # one seed, three trajectories
    seeds = ds.hf_dataset.with_format("numpy")[schema.SOURCE_SEED]
    assert len(set(np.asarray(seeds).ravel().tolist())) == 1  # the one lumen (seed 0's), each calyx
