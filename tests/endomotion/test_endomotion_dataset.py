"""endowam-build-dataset: a mini EndoMotion built with LeRobot's writer reloads, trains and merges."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_endowam.cli import endowam_build_dataset as build_dataset
from lerobot_endowam.endomotion import card, schema
from lerobot_endowam.endomotion.export import BUILD_INFO, dataset_features
from lerobot_endowam.endomotion.labels import LabelRule
from lerobot_env_endoscope.procedures import PROCEDURES

BIN = Path(sys.executable).parent
ENV = {**os.environ, "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "SVT_LOG": "1"}
SIZE = 64
TASKS = ["esophagoscopy", "ercp"]


def run_main(argv, capsys):
    assert build_dataset.main(argv) == 0
    out = capsys.readouterr().out.strip().splitlines()
    return json.loads(out[-1]), out


@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    """2 procedures x 1 trajectory x 8 rolls at 64 px (about 2k frames)."""
    root = tmp_path_factory.mktemp("endomotion") / "mini"
    argv = [
        "--root",
        str(root),
        "--repo-id",
        "local/endomotion_mini",
        "--episodes-per-task",
        "1",
        "--seed",
        "0",
        "--tasks",
        *TASKS,
        "--image-size",
        str(SIZE),
        "--no-progress",
    ]
    assert build_dataset.main(argv) == 0
    return root


def episode_table(ds: LeRobotDataset) -> dict:
    cols = ds.hf_dataset.select_columns(
        ["episode_index", schema.PROCEDURE, schema.SOURCE_SEED, schema.ROLL_INDEX, schema.ROLL_DEG]
    )
    eps = {}
    for row in cols:
        e = int(row["episode_index"])
        key = (
            int(row[schema.PROCEDURE]),
            int(row[schema.SOURCE_SEED]),
            int(row[schema.ROLL_INDEX]),
            float(row[schema.ROLL_DEG]),
        )
        assert eps.setdefault(e, key) == key  # metadata constant within an episode
    return eps


def test_mini_dataset_reloads_with_declared_features(mini):
    ds = LeRobotDataset("local/endomotion_mini", root=mini, video_backend="pyav")
    declared = dataset_features(SIZE)
    for key, ft in declared.items():
        assert ds.features[key]["dtype"] == ft["dtype"] and tuple(ds.features[key]["shape"]) == tuple(
            ft["shape"]
        )
        assert ds.features[key]["names"] == ft["names"]
    item = ds[len(ds) // 2]
    assert item[schema.IMAGE].shape == (3, SIZE, SIZE) and item[schema.IMAGE].dtype == torch.float32
    for key in (schema.STATE, schema.ACTION, schema.ACTION_BINS, schema.ACTION_VALID):
        assert item[key].shape == (3,) and item[key].dtype == torch.float32
    assert item[schema.TARGET_OBB].shape == (5,) and item[schema.TARGET_VALID].shape == ()
    assert item[schema.ROLL_INDEX].dtype == torch.int64
    assert item["task"].startswith(("Pass the upper esophageal", "Pass the pylorus"))

    # 8 roll variants of every trajectory, at k * 45 degrees.
    eps = episode_table(ds)
    assert ds.num_episodes == len(eps) == 8 * len(TASKS)
    per_traj = {}
    for proc, seed, k, deg in eps.values():
        per_traj.setdefault((proc, seed), set()).add((k, deg))
    assert sorted(PROCEDURES[p] for p, _ in per_traj) == sorted(TASKS)
    assert all(v == {(k, 45.0 * k) for k in range(8)} for v in per_traj.values())

    # Labels and boxes: non-trivial validity, bins in range, equal across rolls where rotation-invariant.
    data = ds.hf_dataset.with_format("numpy")
    valid = np.asarray(data[schema.TARGET_VALID])
    label_valid = np.asarray(data[schema.ACTION_VALID])
    # The default noise-free detector misses a region only where it is out of view (rare in these episodes).
    assert 0.9 < valid.mean() <= 1.0, valid.mean()
    assert json.loads((mini / BUILD_INFO).read_text())["plan"]["annotator"]["noise"]["miss_rate"] == 0.0
    assert 0.8 < label_valid.mean() <= 1.0
    bins = np.asarray(data[schema.ACTION_BINS])
    n_bins = LabelRule().n_bins
    assert set(np.unique(bins)) <= set(map(float, range(n_bins)))
    assert {0.0, n_bins // 2, n_bins - 1.0} <= set(np.unique(bins[:, 1]))  # rolls both ways and holds
    obb = np.asarray(data[schema.TARGET_OBB])
    assert np.all(obb[valid > 0, 2:4] > 0)
    act = np.asarray(data[schema.ACTION])
    assert np.all(np.abs(act) <= 1.0)

    # The card and the build record.
    card = (mini / "README.md").read_text()
    assert "| esophagoscopy | 1 | 8 |" in card and "detection rate" in card
    info = json.loads((mini / BUILD_INFO).read_text())
    assert info["summary"]["episodes"] == 16 and info["plan"]["rolls"] == 8
    assert not mini.with_name("mini.partial").exists()


def _backends():
    yield "pyav"
    try:
        import torchcodec.decoders  # noqa: F401  (imports only with a system FFmpeg)
    except Exception as e:  # noqa: BLE001  (torchcodec raises RuntimeError/OSError without FFmpeg)
        first = str(e).strip().splitlines()[0]
        yield pytest.param(
            "torchcodec", marks=pytest.mark.skip(reason=f"torchcodec does not load here: {first}")
        )
    else:
        yield "torchcodec"


@pytest.mark.parametrize("backend", list(_backends()))
def test_future_frames_and_boxes_load_with_delta_timestamps(mini, backend):
    """What a grounding policy reads: future frames and their boxes/validity, padded at the end."""
    fps = 10
    future = [0.0, 2 / fps, 4 / fps]
    ds = LeRobotDataset(
        "local/endomotion_mini",
        root=mini,
        video_backend=backend,
        delta_timestamps={schema.IMAGE: future, schema.TARGET_OBB: future, schema.TARGET_VALID: future},
    )
    ep0 = ds.meta.episodes[0]
    last = int(ep0["dataset_to_index"]) - 1
    item = ds[last - 2]  # 2 frames before the end: +0.2 s exists, +0.4 s is padding
    assert item[schema.IMAGE].shape == (3, 3, SIZE, SIZE)
    assert item[schema.TARGET_OBB].shape == (3, 5)
    assert item[f"{schema.IMAGE}_is_pad"].tolist() == [False, False, True]
    assert item[f"{schema.TARGET_OBB}_is_pad"].tolist() == [False, False, True]
    # The future frame is the frame stored 2 steps later.
    plain = LeRobotDataset("local/endomotion_mini", root=mini, video_backend=backend)
    np.testing.assert_allclose(item[schema.IMAGE][1].numpy(), plain[last][schema.IMAGE].numpy(), atol=1e-6)
    np.testing.assert_allclose(item[schema.TARGET_OBB][1].numpy(), plain[last][schema.TARGET_OBB].numpy())


def test_rerun_of_a_finished_build_does_nothing(mini, capsys):
    before = sorted(p.relative_to(mini) for p in mini.rglob("*"))
    summary, _ = run_main(
        [
            "--root",
            str(mini),
            "--repo-id",
            "local/endomotion_mini",
            "--episodes-per-task",
            "1",
            "--seed",
            "0",
            "--tasks",
            *TASKS,
            "--image-size",
            str(SIZE),
            "--no-progress",
        ],
        capsys,
    )
    assert summary["already_complete"] and summary["episodes"] == 16
    assert sorted(p.relative_to(mini) for p in mini.rglob("*")) == before


@pytest.mark.slow
def test_two_shards_merge_with_lerobot_edit_dataset(tmp_path, capsys, monkeypatch):
    common = [
        "--repo-id",
        "local/endomotion_shards",
        "--episodes-per-task",
        "2",
        "--seed",
        "10",
        "--tasks",
        "ercp",
        "--rolls",
        "2",
        "--image-size",
        str(SIZE),
        "--no-progress",
    ]
    roots = [tmp_path / f"shard{i}" for i in range(2)]
    for i, root in enumerate(roots):
        summary, _ = run_main(["--root", str(root), "--shard", f"{i}/2", *common], capsys)
        assert summary["episodes"] == 2 and summary["shard"] == f"{i}/2"
    merged = tmp_path / "merged"
    # lerobot-edit-dataset's own entry function, in this process (its main adds only global logging set-up).
    from lerobot.scripts.lerobot_edit_dataset import edit_dataset

    monkeypatch.setattr(
        sys,
        "argv",
        [
            "lerobot-edit-dataset",
            "--new_repo_id=local/endomotion_merged",
            f"--new_root={merged}",
            "--operation.type=merge",
            "--operation.repo_ids=['local/endomotion_shards','local/endomotion_shards']",
            f"--operation.roots=['{roots[0]}','{roots[1]}']",
        ],
    )
    edit_dataset()
    ds = LeRobotDataset("local/endomotion_merged", root=merged, video_backend="pyav")
    eps = episode_table(ds)
    assert ds.num_episodes == 4 and sorted(eps.values()) == sorted(
        (PROCEDURES.index("ercp"), seed, k, 180.0 * k)
        for seed in {e[1] for e in eps.values()}
        for k in range(2)
    )
    assert len({e[1] for e in eps.values()}) == 2  # the shards hold different trajectories
    assert ds[len(ds) - 1][schema.IMAGE].shape == (3, SIZE, SIZE)
    # The card is regenerated from the merged data.
    assert card.main(["--root", str(merged), "--repo-id", "local/endomotion_merged"]) == 0
    assert (
        json.loads(capsys.readouterr().out.strip().splitlines()[-1])["statistics"]["ercp"]["trajectories"]
        == 2
    )
    assert "| ercp | 2 | 4 |" in (merged / "README.md").read_text()


@pytest.mark.slow
def test_interrupted_build_resumes_without_duplicates(tmp_path, capsys):
    root = tmp_path / "resume"
    args = [
        "--root",
        str(root),
        "--repo-id",
        "local/endomotion_resume",
        "--episodes-per-task",
        "3",
        "--seed",
        "20",
        "--tasks",
        "esophagoscopy",
        "--rolls",
        "2",
        "--image-size",
        str(SIZE),
    ]
    parts = tmp_path / "resume.partial" / "parts"
    proc = subprocess.Popen(
        [str(BIN / "endowam-build-dataset"), *args, "--no-progress"],
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.time() + 300
        # Kill it while a part is half-written, after at least one part is complete.
        while time.time() < deadline and proc.poll() is None:
            done = [p for p in parts.glob("*") if not p.name.endswith(".tmp")] if parts.exists() else []
            if done and list(parts.glob("*.tmp")):
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the build finished before it could be interrupted"
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not root.exists()  # nothing that looks complete
    assert list(parts.glob("*.tmp"))
    summary, _ = run_main([*args, "--no-progress"], capsys)  # the resumed run in this process
    assert summary["resumed_parts"] >= 1 and summary["episodes"] == 6
    ds = LeRobotDataset("local/endomotion_resume", root=root, video_backend="pyav")
    eps = episode_table(ds)
    keys = sorted((s, k) for _, s, k, _ in eps.values())
    assert len(keys) == len(set(keys)) == 6 and len({s for s, _ in keys}) == 3
    assert len(ds) == sum(int(e["length"]) for e in ds.meta.episodes)
    assert not (tmp_path / "resume.partial").exists()


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--tasks", "colonoscopy"], "Unknown endoscope task"),
        (["--shard", "2/2"], "--shard I/N needs"),
        (["--shard", "one/two"], "--shard must look like"),
        (["--seed", "998"], "overlap the evaluation seeds"),  # tries seeds 998-1001
        (["--rolls", "3"], "rolls must be one of"),
        (["--bins", "1"], "n_bins"),
        (["--repo-id", "noslash"], "--repo-id must look like"),
    ],
)
def test_bad_input_fails_fast(tmp_path, capsys, argv, message):
    root = tmp_path / "ds"
    base = {"--root": str(root), "--repo-id": "local/x", "--episodes-per-task": "1"}
    for k, v in zip(argv[::2], argv[1::2], strict=True):
        base[k] = v
    with pytest.raises(SystemExit) as e:
        build_dataset.main([x for kv in base.items() for x in kv] + ["--no-progress"])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not root.exists() and not root.with_name("ds.partial").exists()


def test_existing_non_dataset_folder_and_offline_push_fail_fast(tmp_path, capsys):
    root = tmp_path / "occupied"
    root.mkdir()
    (root / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit) as e:
        build_dataset.main(["--root", str(root), "--repo-id", "local/x", "--episodes-per-task", "1"])
    assert e.value.code == 2 and "is not a LeRobot dataset" in capsys.readouterr().err
    assert sorted(p.name for p in root.iterdir()) == ["notes.txt"]
    with pytest.raises(SystemExit) as e:
        build_dataset.main(
            [
                "--root",
                str(tmp_path / "new"),
                "--repo-id",
                "local/x",
                "--episodes-per-task",
                "1",
                "--push-to-hub",
            ]
        )
    assert e.value.code == 2 and "--push-to-hub needs the network" in capsys.readouterr().err


def test_same_command_and_seed_give_the_same_fingerprint(tmp_path):
    """The build is deterministic (results record the fingerprint of the data they were trained on)."""
    from lerobot_endowam.endomotion.fingerprint import dataset_fingerprint

    def build(name: str, seed: int) -> str:
        root = tmp_path / name
        argv = [
            "--root",
            str(root),
            "--repo-id",
            f"local/{name}",
            "--episodes-per-task",
            "1",
            "--seed",
            str(seed),
            "--tasks",
            "ercp",
            "--rolls",
            "1",
            "--image-size",
            str(SIZE),
            "--no-progress",
        ]
        assert build_dataset.main(argv) == 0
        return dataset_fingerprint(root)

    first, again, other = build("a", 0), build("b", 0), build("c", 7)
    assert first == again and first != other and len(first) == 16


def test_push_to_hub_uploads_the_built_dataset_through_lerobot(tmp_path, capsys, monkeypatch):
    """--push-to-hub ends the build with LeRobotDataset.push_to_hub (a local fake of HfApi here): the
    repo gets the dataset's files, its card and the codebase-version tag; offline it is refused first."""
    import huggingface_hub
    import huggingface_hub.repocard
    import lerobot.datasets.lerobot_dataset
    from endowam_fixtures import FakeHub
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION

    argv = [
        "--root",
        str(tmp_path / "ds"),
        "--repo-id",
        "someone/endomotion",
        "--episodes-per-task",
        "1",
        "--tasks",
        "ercp",
        "--rolls",
        "1",
        "--image-size",
        str(SIZE),
        "--no-progress",
        "--push-to-hub",
    ]
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(SystemExit) as e:
        build_dataset.main(argv)
    assert e.value.code == 2 and "--push-to-hub needs the network" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    hub = FakeHub(tmp_path / "hub")
    monkeypatch.setattr(lerobot.datasets.lerobot_dataset, "HfApi", hub)
    cards = []
    monkeypatch.setattr(
        huggingface_hub.repocard.RepoCard,
        "push_to_hub",
        lambda self, repo_id, **kw: cards.append((repo_id, kw.get("repo_type"), str(self))),
    )
    summary, _ = run_main(argv, capsys)
    assert summary["pushed_to_hub"] is True
    local = {p.relative_to(tmp_path / "ds") for p in (tmp_path / "ds").rglob("*") if p.is_file()}
    pushed = {
        p.relative_to(tmp_path / "hub" / "someone" / "endomotion")
        for p in (tmp_path / "hub" / "someone" / "endomotion").rglob("*")
        if p.is_file()
    }
    assert pushed == local and Path("meta/info.json") in pushed and any(p.suffix == ".mp4" for p in pushed)
    assert [(r, t) for r, t, _ in cards] == [("someone/endomotion", "dataset")]
    assert "ercp" in cards[0][2]  # our per-procedure statistics are in the card LeRobot pushes
    assert hub.tags == [("someone/endomotion", CODEBASE_VERSION)]
