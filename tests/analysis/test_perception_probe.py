"""The perception probe: the annotator + rule on classes and depth learned from the RGB frame."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lerobot_endowam.analysis import perception_probe as cli
from lerobot_endowam.analysis import perception_probe as pp
from lerobot_endowam.endomotion.annotate import annotator_config
from lerobot_endowam.endomotion.closed_loop import LiveRule
from lerobot_endowam.endomotion.labels import LabelRule
from lerobot_env_endoscope.env import EndoscopeEnv
from lerobot_env_endoscope.procedures import SPECS, TARGET_CHOICES
from lerobot_env_endoscope.scene import SEG_BRANCH, SEG_DISTRACTOR, SEG_NONE, SEG_TARGET, SEG_WALL
from lerobot_env_endoscope.steering import from_bins, to_bins

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_every_instruction_has_its_own_index_and_others_are_refused():
    texts = [SPECS[p].instruction.format(where=w) for p, ws in TARGET_CHOICES.items() for w in ws]
    assert sorted(pp.instruction_index(t) for t in texts) == list(range(len(texts)))
    env = EndoscopeEnv("esophagoscopy", image_size=32)
    env.reset(seed=3001)
    assert pp.INSTRUCTIONS[pp.instruction_index(env.task_description)][0] == "esophagoscopy"
    env.close()
    with pytest.raises(ValueError, match="none of the env's instructions"):
        pp.instruction_index("Reach the stone.")


def test_classes_map_both_ways_and_an_unknown_class_is_refused():
    seg = np.array([[SEG_WALL, SEG_TARGET], [SEG_BRANCH, SEG_NONE]], dtype=np.uint8)
    cls = pp.seg_to_class(seg)
    assert np.array_equal(np.asarray(pp.SEG_CLASSES, dtype=np.uint8)[cls], seg)
    with pytest.raises(ValueError, match=r"classes \[7\] are not in SEG_CLASSES"):
        pp.seg_to_class(np.array([[7]], dtype=np.uint8))


def _blind(pixels, text, insertion_mm):
    """Eyes that see nothing: all wall, 1 mm away."""
    return np.zeros(pixels.shape[:2], np.uint8), np.ones(pixels.shape[:2], np.float32)


@pytest.mark.parametrize("through", ["eyes", "true_renders"])
def test_with_the_env_s_own_renders_it_is_the_rule_executed_as_bins(through):
    """The plumbing adds nothing: the true renders, as eyes or as `true_renders` in place of blind
    eyes, give LiveRule's binned commands."""
    env = EndoscopeEnv("ureteroscopy", image_size=64, max_episode_steps=60)
    obs, _ = env.reset(seed=3002)
    live = LiveRule(env, 3002, LabelRule.for_task("ureteroscopy"), annotator_config("off"))
    if through == "eyes":
        driver = pp.PerceivedRule(lambda pixels, text, mm: env.scene.render_annotations(), "ureteroscopy", 64)
    else:
        driver = pp.PerceivedRule(_blind, "ureteroscopy", 64, true_renders=("seg", "depth"))
        with pytest.raises(RuntimeError, match="attach"):
            driver.reset()
        driver.attach(env)
    with pytest.raises(RuntimeError, match="reset"):
        driver(obs, env.task_description)
    driver.reset()
    moved = 0
    for _ in range(60):
        expected = from_bins(to_bins(live(obs), 5), 5)
        cmd = driver(obs, env.task_description)
        assert np.array_equal(cmd, expected)
        moved += bool(np.any(cmd != 0))
        obs, _, term, trunc, _ = env.step(cmd)
        if term or trunc:
            break
    env.close()
    assert moved > 10  # it drove, not only held still


def test_one_true_render_replaces_only_that_one():
    env = EndoscopeEnv("ercp", image_size=32)
    env.reset(seed=3003)
    seg, depth = env.scene.render_annotations()
    pixels = np.zeros((32, 32, 3), np.uint8)
    for renders, want_seg, want_depth in ((("seg",), seg, 1.0), (("depth",), 0, depth)):
        driver = pp.PerceivedRule(_blind, "ercp", 32, true_renders=renders)
        driver.attach(env)
        got_seg, got_depth = driver.see(pixels, env.task_description, 0.0)
        assert np.array_equal(got_seg, np.broadcast_to(want_seg, seg.shape))
        assert np.array_equal(got_depth, np.broadcast_to(want_depth, depth.shape).astype(np.float32))
    with pytest.raises(ValueError, match="drives ureteroscopy, the env is ercp"):
        pp.PerceivedRule(_blind, "ureteroscopy", 32, true_renders=("seg",)).attach(env)
    env.close()
    with pytest.raises(ValueError, match=r"true_renders \['normals'\]"):
        pp.PerceivedRule(_blind, "ercp", 32, true_renders=("normals",))


def test_identity_names_the_eyes_own_blobs_by_the_render():
    """true_renders "identity": each of the eyes' target/look-alike blobs takes the render's name by
    majority; its shape stays the eyes', a false blob stays as seen, other classes are untouched."""
    true = np.zeros((8, 12), np.uint8)
    true[1:4, 1:4] = SEG_TARGET
    true[1:4, 6:9] = SEG_DISTRACTOR
    seen = np.zeros_like(true)
    seen[1:5, 1:3] = SEG_DISTRACTOR  # the target's blob (2 of its 8 pixels wall to the render), misnamed
    seen[1:3, 6:9] = SEG_TARGET  # the look-alike, misnamed
    seen[6:8, 10:12] = SEG_TARGET  # a false detection: the render calls it wall
    seen[6, 0] = SEG_BRANCH
    named = pp.name_blobs(seen, true)
    want = seen.copy()
    want[1:5, 1:3] = SEG_TARGET
    want[1:3, 6:9] = SEG_DISTRACTOR
    assert np.array_equal(named, want)
    # a target and a look-alike that touch, each seen right, stay two blobs with their own names
    touching = np.zeros_like(true)
    touching[1:4, 1:6] = SEG_TARGET
    touching[1:4, 6:9] = SEG_DISTRACTOR
    true_touching = touching.copy()
    assert np.array_equal(pp.name_blobs(touching, true_touching), touching)
    assert np.array_equal(pp.name_blobs(np.zeros_like(true), true), np.zeros_like(true))
    with pytest.raises(ValueError, match="'seg' already holds the render's identity"):
        pp.PerceivedRule(_blind, "ercp", 32, true_renders=("seg", "identity"))


@pytest.fixture(scope="module")
def views():
    return pp.record_views(("esophagoscopy",), range(0, 1), image_size=64, progress=False)


def test_recorded_views_hold_each_frame_with_its_own_render(views):
    n = len(views["image"])
    assert views["image"].shape == (n, 3, 64, 64) and views["cls"].shape == (n, 64, 64)
    assert views["image"].dtype == torch.uint8 and views["logdepth"].dtype == torch.float16
    env = EndoscopeEnv("esophagoscopy", image_size=64)
    obs, _ = env.reset(seed=0)  # the recording's first frame is the reset's
    seg, depth = env.scene.render_annotations()
    env.close()
    assert np.array_equal(views["image"][0].permute(1, 2, 0).numpy(), obs["pixels"])
    assert np.array_equal(views["cls"][0].numpy(), pp.seg_to_class(seg))
    assert np.allclose(
        views["logdepth"][0].float().numpy(), np.log(np.clip(depth, *pp.DEPTH_RANGE_MM)), atol=5e-3
    )
    (instr,) = set(views["instr"].tolist())  # one episode, one instruction
    assert views["insertion"].shape == (n,) and views["insertion"][0] == 0.0  # the reading starts at 0
    assert views["insertion"][-1] > 50.0  # the expert advanced down the esophagus
    assert pp.INSTRUCTIONS[instr][0] == "esophagoscopy"
    with pytest.raises(ValueError, match="overlap the evaluation protocol"):
        pp.record_views(("ercp",), range(999, 1001), image_size=64, progress=False)


def test_training_learns_the_depth_and_the_net_round_trips(views, tmp_path):
    torch.manual_seed(0)
    untrained = pp.heldout_scores(pp.PerceptionNet(64), views)
    curve, net = pp.train_net(views, views, epochs=3, batch_size=16, log=lambda _: None)
    assert len(curve) == 3 and curve[-1]["samples"] == 3 * (len(views["image"]) // 16) * 16
    trained = curve[-1]["heldout"]
    assert trained["depth_log_error_median_x100"] < 0.5 * untrained["depth_log_error_median_x100"]
    assert trained["iou"]["wall"] > 0.8
    pp.save_net(net, tmp_path / "net.pt")
    again = pp.load_net(tmp_path / "net.pt")
    frame = views["image"][5].permute(1, 2, 0).numpy()
    text = SPECS["esophagoscopy"].instruction.format(where="distal")
    for a, b in zip(net.perceive(frame, text), again.perceive(frame, text), strict=True):
        assert np.array_equal(a, b)
    pp.overlay(net, 0, tmp_path / "overlay.png", at=(0.5, 0.9))
    from PIL import Image

    picture = np.asarray(Image.open(tmp_path / "overlay.png"))
    assert picture.shape == (3 * 3 * 64, 2 * 64, 3)  # per procedure: frame, render, net; two frames each
    render_row = picture[64:128].reshape(-1, 1, 3)
    assert (render_row == pp.PALETTE[None]).all(-1).any(-1).all()  # the render row shows class colours only
    with pytest.raises(ValueError, match="reads 64 px RGB frames"):
        net.perceive(np.zeros((32, 32, 3), np.uint8), text)


def test_load_net_refuses_other_files(tmp_path):
    torch.save({"format": "endowam-pixel-probe/1"}, tmp_path / "probe.pt")
    with pytest.raises(ValueError, match="found 'endowam-pixel-probe/1'"):
        pp.load_net(tmp_path / "probe.pt")
    (tmp_path / "junk.pt").write_text("not a torch file")
    with pytest.raises(ValueError, match="is not a saved perception probe"):
        pp.load_net(tmp_path / "junk.pt")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--load-net", "x.pt"], "only drives, draws or scores"),
        (["--load-net", "x.pt", "--region-scores"], "give --out"),
        (
            [
                "--train-seeds",
                "0",
                "2",
                "--closed-loop-episodes",
                "4",
                "--closed-loop-seed",
                "998",
                "--out",
                "o.json",
            ],
            "overlap the evaluation protocol",
        ),
        (["--train-seeds", "0", "2", "--closed-loop-episodes", "4"], "give --out"),
        (["--train-seeds", "0", "0"], "COUNT must be >= 1"),
        (["--train-seeds", "0", "2", "--true-renders", "seg", "identity"], "drop identity"),
        (
            ["--load-net", "x.pt", "--save-net", "y.pt", "--closed-loop-episodes", "1", "--out", "o.json"],
            "there is none",
        ),
        (
            ["--load-net", "x.pt", "--insertion", "--closed-loop-episodes", "1", "--out", "o.json"],
            "how a net is trained",
        ),
    ],
)
def test_cli_refuses_bad_runs_before_any_work(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_the_on_policy_report_hands_the_env_to_a_controller_that_reads_it():
    from lerobot_endowam.analysis.onpolicy import drive

    rep = drive(
        lambda task: pp.PerceivedRule(_blind, task, 32, true_renders=("seg", "depth")),
        "true renders",
        5,
        tasks=("esophagoscopy",),
        episodes=1,
        seed=3004,
        config=annotator_config("off"),
        image_size=32,
        max_episode_steps=12,
        progress=False,
    )
    agreement = rep["per_task"]["esophagoscopy"]["agreement"]
    assert (
        agreement["frames"] == 12
    )  # the observing rule and the driver are the same rule on the same renders
    assert all(agreement[axis]["exact"] == 1.0 for axis in ("insertion", "roll", "bending"))


def test_region_scores_read_the_regions_as_the_detector_does(views):
    true = views["cls"].numpy()
    same = pp.region_scores(true, true)["target"]
    assert same["frames_shown"] > 0 and same["recall"] == same["precision"] == 1.0
    assert same["found_not_shown"] == 0 and same["centre_error_median"] == 0.0
    blind = pp.region_scores(np.zeros_like(true), true)["target"]  # all wall: nothing found
    assert blind["recall"] == 0.0 and blind["precision"] is None and blind["centre_error_median"] is None
    shifted = pp.region_scores(np.roll(true, 16, axis=-1), true)[
        "target"
    ]  # a quarter of the frame to the right
    assert shifted["centre_error_median"] == pytest.approx(0.5, abs=0.02)
    with pytest.raises(ValueError, match=r"must both be \(N, H, W\)"):
        pp.region_scores(true[0], true[0])


def test_a_net_that_reads_the_insertion_needs_it_and_keeps_it_when_saved(views, tmp_path):
    torch.manual_seed(0)
    net = pp.PerceptionNet(64, reads_insertion=True).eval()
    image, instr = views["image"][:2], views["instr"][:2]
    with pytest.raises(ValueError, match="pass insertion"):
        net(image, instr)
    near, _ = net(image, instr, torch.tensor([0.0, 0.0]))
    far, _ = net(image, instr, torch.tensor([120.0, 120.0]))
    assert not torch.allclose(near, far)  # the reading reaches the classes
    frame_only = pp.PerceptionNet(64).eval()
    assert torch.equal(frame_only(image, instr)[0], frame_only(image, instr, torch.tensor([120.0, 120.0]))[0])
    pp.save_net(net, tmp_path / "net.pt")
    again = pp.load_net(tmp_path / "net.pt")
    assert again.reads_insertion
    frame = views["image"][5].permute(1, 2, 0).numpy()
    text = SPECS["esophagoscopy"].instruction.format(where="distal")
    for a, b in zip(net.perceive(frame, text, 80.0), again.perceive(frame, text, 80.0), strict=True):
        assert np.array_equal(a, b)
    with pytest.raises(ValueError, match="pass insertion"):  # no silent default reading for such a net
        net.perceive(frame, text)
