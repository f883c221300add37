"""The probes on one small build: endowam-analyze localization_probe (the held-out frames' annotator regions
re-recorded from the build's own seeds, the box probe wired to the right labels) and
endowam-analyze pixel_probe (the block-DCT low-pass, the trajectory subset, the stacked past frame, a CNN
that reads the frames' own labels)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import torch
from endowam_fixtures import save_tiny_endowam  # noqa: E402

from lerobot_endowam.analysis import localization_probe as lp  # noqa: E402
from lerobot_endowam.cli import endowam_build_dataset as build_dataset  # noqa: E402
from lerobot_endowam.endomotion import schema  # noqa: E402
from lerobot_endowam.endomotion.export import BUILD_INFO  # noqa: E402

SIZE = 64

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """One esophagoscopy trajectory x 2 rolls at 64 px, made by the builder (it has a build plan)."""
    root = tmp_path_factory.mktemp("probe") / "endomotion"
    argv = [
        "--root",
        str(root),
        "--repo-id",
        "local/probe",
        "--episodes-per-task",
        "1",
        "--seed",
        "5000",
        "--tasks",
        "esophagoscopy",
        "--rolls",
        "2",
        "--image-size",
        str(SIZE),
        "--no-progress",
    ]
    assert build_dataset.main(argv) == 0
    return root


def test_region_kinds_are_re_recorded_from_the_build(built):
    kinds = lp.region_kinds(built)
    frames = pd.concat(pd.read_parquet(f) for f in (built / "data").glob("*/*.parquet"))
    ((key, regions),) = kinds.items()
    assert key == (int(frames[schema.PROCEDURE].iloc[0]), int(frames[schema.SOURCE_SEED].iloc[0]))
    assert len(regions) == int((frames[schema.ROLL_INDEX] == 0).sum())
    assert set(regions) <= set(lp.REGION_KINDS)
    # The expert's trajectory enters following the lumen and ends on the target.
    assert regions[0] == "lumen" and regions[-1] == "target"


def test_region_kinds_refuse_a_build_with_other_annotator_settings(built, tmp_path):
    other = tmp_path / "other"
    (other / "meta").mkdir(parents=True)
    info = json.loads((built / BUILD_INFO).read_text())
    info["plan"]["annotator"]["approach_mm"] += 5.0
    (other / BUILD_INFO).write_text(json.dumps(info))
    with pytest.raises(ValueError, match="another annotator"):
        lp.region_kinds(other)


def test_probe_frames_join_each_frame_with_its_own_box_and_labels(built, tmp_path):
    """Each probed frame carries its own stored box and bins; the probe books every frame it reads
    into its rows (one epoch: the wiring, not the fit, which the slow test below checks)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_endowam.benchmark.learning_curve import heldout_frames
    from lerobot_endowam.policies.endowam.grounding import obb_regression_target
    from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy

    ckpt = save_tiny_endowam(tmp_path / "ckpt", SIZE, lambda_box=1.0, use_state=True)
    result = lp.probe(ckpt, built, built, train_samples=32, heldout_samples=24, epochs=1)
    assert sum(r["frames"] for r in result["rows"]) == result["heldout_frames"] == 24
    assert result["train_frames"] == 32
    policy = EndoWAMPolicy.from_pretrained(ckpt).eval()
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    got = heldout_frames(policy, pre, built, max_samples=3)  # evenly spaced: first, middle, last
    n = len(LeRobotDataset("local/probe", root=built))
    picked = np.linspace(0, n - 1, 3).round().astype(int)
    table = LeRobotDataset("local/probe", root=built).hf_dataset.select(picked.tolist())
    stored_obb = np.stack([np.asarray(r[schema.TARGET_OBB], np.float32) for r in table])
    np.testing.assert_allclose(
        got["obb"], obb_regression_target(torch.as_tensor(stored_obb)).numpy(), atol=1e-6
    )
    np.testing.assert_array_equal(
        got["bins"][:, 0], np.stack([np.asarray(r[schema.ACTION_BINS]) for r in table])
    )
    np.testing.assert_array_equal(got["frame"], [int(r["frame_index"]) for r in table])


@pytest.mark.slow
def test_box_probe_recovers_the_labels_from_the_annotated_box(built, tmp_path):
    """Trained and evaluated on the same frames, the MLP on the annotated box + state recovers the
    labels (they are a function of them): lumen fit about 0.92 against the 0.85 floor."""
    ckpt = save_tiny_endowam(tmp_path / "ckpt", SIZE, lambda_box=1.0, use_state=True)
    # 120 of the 300 frames, evenly spaced, the same ones for both: a LeRobotDataset item costs tens of
    # milliseconds here (the datasets library copies its features at every query).
    result = lp.probe(ckpt, built, built, train_samples=120, heldout_samples=120, epochs=150)
    assert (
        sum(r["frames"] for r in result["rows"]) == result["heldout_frames"] == result["train_frames"] == 120
    )
    lumen = [r for r in result["rows"] if r["region"] == "lumen" and r["phase"] != "localization"]
    weights = np.array([r["frames"] for r in lumen], float)
    assert np.average([np.mean(r["probe_annotated"]) for r in lumen], weights=weights) > 0.85


def test_probe_refuses_a_checkpoint_without_a_box_head(built, tmp_path):
    ckpt = save_tiny_endowam(tmp_path / "ckpt", SIZE)
    with pytest.raises(ValueError, match="no box head"):
        lp.probe(ckpt, built, built, epochs=1)


def test_cli_refuses_bad_paths(built, tmp_path, capsys):
    from lerobot_endowam.analysis import localization_probe as cli

    with pytest.raises(SystemExit) as e:
        cli.main(["--checkpoint", str(tmp_path), "--heldout", str(built), "--train", str(built)])
    assert e.value.code == 2 and "not a pretrained_model folder" in capsys.readouterr().err
    ckpt = save_tiny_endowam(tmp_path / "ckpt", SIZE, lambda_box=1.0)
    with pytest.raises(SystemExit) as e:
        cli.main(["--checkpoint", str(ckpt), "--heldout", str(tmp_path), "--train", str(built)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--heldout" in err and "not a LeRobotDataset" in err


def test_block_dct_lowpass_is_what_the_small_encoder_keeps():
    from lerobot_endowam.policies.endowam.world_model.encoders import (
        _DCT_KEPT,
        BlockDCTEncoder,
        block_dct_lowpass,
        dct_kept,
    )

    enc, x = BlockDCTEncoder(), torch.rand(2, 3, 32, 32)
    torch.testing.assert_close(block_dct_lowpass(x, _DCT_KEPT), enc.decode_images(enc.encode_images(x)))
    torch.testing.assert_close(
        block_dct_lowpass(x, dct_kept(15, 15)), x, atol=1e-5, rtol=0
    )  # all 192: identity
    # A 2 x 2-pixel speck on grey, the size of a distant target at 128 px: most of its contrast is gone.
    speck = torch.full((1, 3, 32, 32), 0.5)
    speck[..., 13:15, 13:15] = 1.0
    assert (block_dct_lowpass(speck, _DCT_KEPT) - 0.5).abs().max() < 0.25
    assert (
        block_dct_lowpass(speck, dct_kept(8, 2)) - 0.5
    ).abs().max() > 0.25  # more luma diagonals keep more
    with pytest.raises(ValueError, match="luma_diagonals must be an int in"):
        dct_kept(0, 2)
    with pytest.raises(ValueError, match="divisible by 8"):
        block_dct_lowpass(torch.rand(1, 3, 30, 32), _DCT_KEPT)


def test_first_trajectories_keeps_the_lowest_seeds_of_each_procedure():
    from lerobot_endowam.analysis.pixel_probe import first_trajectories

    proc = np.array([0, 0, 0, 0, 1, 1, 1])
    seed = np.array([7, 3, 3, 9, 12, 11, 11])
    np.testing.assert_array_equal(first_trajectories(proc, seed, 1), [0, 1, 1, 0, 0, 1, 1])
    np.testing.assert_array_equal(first_trajectories(proc, seed, 2), [1, 1, 1, 0, 1, 1, 1])
    with pytest.raises(ValueError, match="procedure index 1 has only 2 trajectories"):
        first_trajectories(proc, seed, 3)


def test_pixel_probe_frames_carry_their_own_labels_and_its_driver_executes_the_net(built):
    """The frames come with their own stored labels, one epoch of training is booked as such, and a
    net drives the env: the executed bins are its argmax on the env's frame and state."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_endowam.analysis.onpolicy import rollout
    from lerobot_endowam.analysis.pixel_probe import PixelProbeNet, ProbeDriver, load_frames, train_probe
    from lerobot_env_endoscope.env import EndoscopeEnv

    frames = load_frames(built, stride=1, progress=False)
    table = LeRobotDataset("local/probe", root=built).hf_dataset.with_format("numpy")[:]
    np.testing.assert_array_equal(
        frames["bins"].numpy(), np.stack(table[schema.ACTION_BINS]).astype(np.int64)
    )
    np.testing.assert_array_equal(
        frames["phase"].numpy(), np.asarray(table[schema.PHASE]).ravel().astype(np.int64)
    )
    curve, net = train_probe(
        frames, frames, n_bins=5, epochs=1, batch_size=32, fit_frames=100, log=lambda _: None
    )
    assert len(curve) == 1 and curve[0]["samples"] == (len(frames["bins"]) // 32) * 32
    side = frames["image"].shape[-1]
    env = EndoscopeEnv("esophagoscopy", image_size=side, max_episode_steps=4)
    try:
        r = rollout(env, 3000, ProbeDriver(net, "esophagoscopy"), 5)
        obs, _ = env.reset(seed=3000)
    finally:
        env.close()
    image = torch.from_numpy(obs["pixels"].transpose(2, 0, 1).copy())[None]
    first = net(image, torch.from_numpy(obs["agent_pos"]).float()[None], torch.tensor([1])).argmax(-1)[0]
    assert r.outcome == "timeout" and len(r.phases) == 4
    np.testing.assert_array_equal(r.policy_bins[0], first.numpy())
    with pytest.raises(ValueError, match=f"trained on {side} px"):
        ProbeDriver(net, "esophagoscopy")({"pixels": np.zeros((side + 16, side + 16, 3), np.uint8)}, "")
    net_h = PixelProbeNet(side, net.state_mean, net.state_std, 5, in_channels=6)
    with pytest.raises(ValueError, match="history"):
        ProbeDriver(net_h, "ercp")


@pytest.mark.slow
def test_pixel_probe_fits_each_frames_own_labels(built):
    """Trained and scored on the frames, the CNN fits their labels well above the majority-class
    prior: a frame/label mix-up would stay at the prior (25 epochs: about 40 s on 2 cores)."""
    from lerobot_endowam.analysis.pixel_probe import load_frames, train_probe

    frames = load_frames(built, stride=1, progress=False)
    curve, _ = train_probe(
        frames, frames, n_bins=5, epochs=25, batch_size=32, fit_frames=100, log=lambda _: None
    )
    bins = frames["bins"].numpy()
    prior = np.array([np.bincount(bins[:, a]).max() / len(bins) for a in range(3)])
    fit = np.array(curve[-1]["heldout"]["all"])
    assert (fit > prior + 0.15).all(), (fit, prior)
    fit_first = np.array(curve[-1]["train_fit"]["all"])  # scored on the first 100 frames only
    assert (fit_first > 0.5).all()
    assert len(curve) == 25 and curve[-1]["samples"] == 25 * (len(bins) // 32) * 32


def test_a_saved_pixel_probe_is_the_same_network(tmp_path):
    """save_probe / load_probe keep the weights, the normalisation and the sizes; any other file is
    refused with what to do."""
    from lerobot_endowam.analysis.pixel_probe import PixelProbeNet, load_probe, save_probe

    torch.manual_seed(0)
    net = PixelProbeNet(32, torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0.5, 1.0, 2.0]), 7).eval()
    save_probe(net, tmp_path / "p.pt")
    back = load_probe(tmp_path / "p.pt")
    image = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
    state, proc = torch.randn(2, 3), torch.tensor([0, 2])
    assert back.n_bins == 7 and back.image_size == 32 and not back.training
    torch.testing.assert_close(back(image, state, proc), net(image, state, proc), rtol=0, atol=0)
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    for bad in ("other.pt", "missing.pt"):
        with pytest.raises(ValueError, match="is not a saved pixel probe.*--save-net"):
            load_probe(tmp_path / bad)


def test_pixel_probe_cli_refuses_a_folder_that_is_no_dataset(built, tmp_path, capsys):
    from lerobot_endowam.analysis import pixel_probe as cli

    with pytest.raises(SystemExit) as e:
        cli.main(["--train", str(built), "--heldout", str(tmp_path)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "--heldout" in err and "not a LeRobotDataset" in err
    with pytest.raises(SystemExit) as e:
        cli.main(["--train", str(built), "--heldout", str(built), "--trajectories", "2", "--no-progress"])
    assert e.value.code == 2 and "has only 1 trajectories" in capsys.readouterr().err
    for extra, says in (
        (["--closed-loop-episodes", "2"], "give --out"),
        (["--closed-loop-episodes", "2", "--out", str(tmp_path / "p.json"), "--history", "3"], "history"),
        (
            ["--closed-loop-episodes", "2", "--out", str(tmp_path / "p.json"), "--closed-loop-seed", "1000"],
            "protocol",
        ),
        (["--save-net", str(built / "meta" / "info.json")], "exists"),
    ):
        with pytest.raises(SystemExit) as e:
            cli.main(["--train", str(built), "--heldout", str(built), *extra])
        assert e.value.code == 2 and says in capsys.readouterr().err


def test_pixel_probe_history_stacks_the_same_episodes_earlier_frame(built):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_endowam.analysis.pixel_probe import load_frames

    now = load_frames(built, progress=False)["image"]
    both = load_frames(built, progress=False, history=2)["image"]
    assert both.shape[1] == 6
    torch.testing.assert_close(both[:, :3], now)
    table = LeRobotDataset("local/probe", root=built).hf_dataset.with_format("numpy")[:]
    frame = np.asarray(table["frame_index"]).ravel()
    assert (frame == 0).sum() == 2  # two episodes (the rolls): the first frames see themselves
    for i in range(len(frame)):
        assert torch.equal(both[i, 3:], now[i - min(2, int(frame[i]))]), i
    with pytest.raises(ValueError, match="history must be >= 0"):
        load_frames(built, history=-1)
