"""endowam-annotate: recorded video (a plain LeRobotDataset, or a folder of videos) -> EndoMotion, through
the same stages after detection as endowam-build-dataset, with every bad input refused before any work."""

import json
import shutil

import numpy as np
import pytest

from lerobot_endowam.cli import endowam_annotate
from lerobot_endowam.endomotion import schema
from lerobot_endowam.endomotion.annotate import annotator_config
from lerobot_endowam.endomotion.annotate_dataset import AnnotateConfig, annotate_episode
from lerobot_endowam.endomotion.detect import Detection, FrameDetections
from lerobot_endowam.endomotion.detectors import EpisodeView
from lerobot_endowam.endomotion.detectors.simulator import SimulatorDetector
from lerobot_endowam.endomotion.episodes import annotate, augment, view_of
from lerobot_endowam.endomotion.export import BUILD_INFO, dataset_features
from lerobot_endowam.endomotion.labels import LOST_COMMAND, LabelRule
from lerobot_endowam.endomotion.source import Source

SIZE = 64


def run(argv, capsys):
    code = endowam_annotate.main([str(a) for a in argv])
    out = capsys.readouterr()
    return code, out


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    """One ERCP simulator episode recorded as a plain LeRobotDataset (frames, state, task, phase)."""
    from lerobot_endowam.endomotion.recordings import record_sim

    root = tmp_path_factory.mktemp("recorded") / "plain"
    out = record_sim(root, "local/plain", ["ercp"], 1, seed=0, image_size=SIZE, phase=True, progress=False)
    return root, out["kept"][0]


def _write_video(path, frames: int, fps: int, w: int = 80, h: int = 64):
    import av

    rng = np.random.default_rng(0)
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        for i in range(frames):
            img = np.full((h, w, 3), (200, 110, 100), np.uint8)
            img[20 + i % 8 : 36 + i % 8, 30:46] = 20  # a dark lumen drifting down
            img += rng.integers(0, 6, img.shape, dtype=np.uint8)
            for packet in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(packet)
        for packet in s.encode():
            c.mux(packet)


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """Two 20 fps videos with a CSV manifest, converted at 10 fps."""
    from lerobot_endowam.endomotion.recordings import convert

    d = tmp_path_factory.mktemp("videos")
    for name in ("a.mp4", "b.mp4"):
        _write_video(d / name, 20, 20)
    (d / "manifest.csv").write_text(
        "video,instruction,procedure\na.mp4,Centre the major papilla.,ercp\nb.mp4,Centre the lesion.,esophagoscopy\n"
    )
    root = d.parent / "converted"
    convert(d / "manifest.csv", root, "local/converted", fps=10, image_size=SIZE, progress=False)
    return d, root


def test_the_converter_writes_one_episode_per_video_with_its_instruction_and_procedure(converted):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    _, root = converted
    meta = LeRobotDatasetMetadata("local/converted", root=root)
    assert meta.fps == 10 and meta.total_episodes == 2 and meta.total_frames == 20
    src = Source(root, image_size=SIZE)
    assert [(e.task, e.procedure, e.length) for e in src.episodes] == [
        ("Centre the major papilla.", "ercp", 10),
        ("Centre the lesion.", "esophagoscopy", 10),
    ]
    view = src.read(src.episodes[0])
    assert view.frames.shape == (10, SIZE, SIZE, 3) and view.frames.dtype == np.uint8


def test_the_converter_refuses_videos_the_fps_does_not_divide_naming_them(converted, tmp_path):
    from lerobot_endowam.endomotion.recordings import convert

    d, _ = converted
    _write_video(tmp_path / "odd.mp4", 15, 15)
    shutil.copy(d / "a.mp4", tmp_path / "a.mp4")
    (tmp_path / "m.json").write_text(
        json.dumps(
            [
                {"video": "a.mp4", "instruction": "Centre the lesion.", "procedure": "esophagoscopy"},
                {"video": "odd.mp4", "instruction": "Centre the lesion.", "procedure": "esophagoscopy"},
            ]
        )
    )
    with pytest.raises(ValueError, match=r"odd.mp4 runs at 15 fps.*fps: \[15.0, 20.0\]"):
        convert(tmp_path / "m.json", tmp_path / "out", "local/x", fps=10, image_size=SIZE)
    assert not (tmp_path / "out").exists()
    (tmp_path / "bad.csv").write_text("video,instruction,procedure\nmissing.mp4,,colonoscopy\n")
    with pytest.raises(ValueError, match="missing.mp4 does not exist.*no instruction.*colonoscopy"):
        convert(tmp_path / "bad.csv", tmp_path / "out", "local/x")


def test_grounding_dino_with_a_tiny_random_config_runs_the_whole_annotation(plain, tmp_path, capsys):
    """The tiny random Grounding DINO saved to a folder, endowam-annotate end to end: an EndoMotion dataset
    with the simulator build's features and card; a rerun reports it; other settings are refused."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_endowam.endomotion.detectors.grounding_dino import save_random_model

    source, kept = plain
    model = save_random_model(tmp_path / "gdino", "test", SIZE)
    out = tmp_path / "annotated"
    argv = [
        "--dataset",
        source,
        "--root",
        out,
        "--repo-id",
        "local/annotated",
        "--detector",
        "grounding-dino",
        "--detector-model",
        model,
        "--image-size",
        SIZE,
        "--rolls",
        2,
        "--box-threshold",
        0.0,
        "--text-threshold",
        0.0,
        "--no-progress",
    ]
    code, res = run(argv, capsys)
    assert code == 0, res.err[-2000:]
    summary = json.loads(res.out.strip().splitlines()[-1])
    assert summary["episodes"] == 2 and summary["recorded_frames"] == kept["frames"]
    ds = LeRobotDataset("local/annotated", root=out, video_backend="pyav")
    for key, ft in dataset_features(SIZE).items():
        assert ds.features[key]["dtype"] == ft["dtype"] and tuple(ds.features[key]["shape"]) == tuple(
            ft["shape"]
        )
    assert ds.num_frames == 2 * kept["frames"] and ds[0]["task"].startswith("Pass the pylorus")
    plan = json.loads((out / BUILD_INFO).read_text())["plan"]
    assert plan["detector"]["name"] == "grounding-dino" and plan["detector"]["weights"]
    assert "endowam-annotate --detector grounding-dino" in (out / "README.md").read_text()
    code, res = run(argv, capsys)
    assert code == 0 and json.loads(res.out.strip().splitlines()[-1])["already_complete"]
    with pytest.raises(SystemExit):
        run([*argv[:-1], "--box-threshold", 0.5], capsys)
    assert "detector.box_threshold: 0.0 -> 0.5" in capsys.readouterr().err


def test_a_recording_through_the_pixel_path_and_the_simulator_path_gives_the_same_labels(plain):
    """Given the same detections, endowam-annotate's path over the recorded dataset and the builder's over
    the recording give identical labels, boxes, states and phases: the stages after detection are shared."""
    from lerobot_endowam.endomotion.build import _env
    from lerobot_endowam.endomotion.rollouts import record

    root, kept = plain
    rec = record(_env("ercp", SIZE), kept["seed"])
    config = annotator_config("off")
    rule = LabelRule.for_task("ercp")
    built = list(augment(rec, annotate(rec, config), 2, rule))

    class Replay:  # the simulator detector's detections of the recording, whatever frames it is handed
        name, needs_renders = "replay", False

        def plan(self):
            return {"name": self.name}

        def detect(self, view, branch):
            return SimulatorDetector(config.noise, config.rule).detect(view_of(rec), branch)

    source = Source(root, image_size=SIZE)
    view = source.read(source.episodes[0])
    np.testing.assert_array_equal(view.states, rec.states)  # the recorded dataset is that recording
    cfg = AnnotateConfig(root / "unused", "local/x", source, Replay(), rolls=2, annotator=config)
    rec2, ann2 = annotate_episode(cfg, view)
    annotated = list(augment(rec2, ann2, 2, rule))
    for a, b in zip(built, annotated, strict=True):
        assert set(a) == set(b)
        for key in a:
            if key != schema.IMAGE:
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_a_detector_that_sees_nothing_for_a_stretch_coasts_then_marks_the_frames_lost():
    """Frames 20-39 without a detection: the track coasts max_coast frames (labels still valid, the
    detection flag off), then is dropped: the labels are invalid and the command is the recovery one,
    never a guess; a new detection starts a new track."""
    from lerobot_endowam.endomotion.episodes import annotate_view
    from lerobot_endowam.endomotion.kalman import TrackerConfig
    from lerobot_endowam.endomotion.rollouts import Recording

    box = np.array([0.6, 0.4, 0.2, 0.2, 0.0])
    seen = [i < 20 or i >= 40 for i in range(60)]

    class Gappy:
        name, needs_renders = "gappy", False

        def plan(self):
            return {}

        def detect(self, view, branch):
            return [FrameDetections(None, Detection(box.copy(), 0.0, 50) if s else None) for s in seen]

    view = EpisodeView(
        np.zeros((60, 32, 32, 3), np.uint8), "x", "esophagoscopy", 0, np.zeros((60, 3), np.float32)
    )
    ann = annotate_view(view, Gappy(), annotator_config("off"))
    rec = Recording(
        "esophagoscopy",
        0,
        "x",
        "recorded",
        view.frames,
        None,
        None,
        view.states,
        np.zeros(60, np.int64),
        np.zeros(60, bool),
    )
    (ep,) = augment(rec, ann, 1, LabelRule.for_task("esophagoscopy"))
    valid, detected = ep[schema.ACTION_VALID][:, 0], ep[schema.TARGET_VALID][:, 0]
    coast = TrackerConfig().max_coast
    assert valid[:20].all() and detected[:20].all()
    assert valid[20 : 20 + coast].all() and not detected[20 : 20 + coast].any()  # coasting
    lost = slice(20 + coast, 40)
    assert not valid[lost].any() and not ep[schema.TARGET_OBB][lost].any()
    np.testing.assert_array_equal(ep[schema.ACTION][lost], np.tile(LOST_COMMAND, (40 - 20 - coast, 1)))
    assert valid[40:].all() and detected[40:].all()


def test_bad_sources_are_refused_before_any_work_naming_what_is_wrong(plain, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    root, _ = plain
    with pytest.raises(
        ValueError, match=r"no video camera 'observation.images.wrist'.*observation.images.endoscope"
    ):
        Source(root, camera_key="observation.images.wrist")
    with pytest.raises(ValueError, match="recorded at 10 fps; --fps 3 must divide it"):
        Source(root, fps=3)
    mixed = tmp_path / "mixed"
    shutil.copytree(root, mixed)
    info = json.loads((mixed / "meta/info.json").read_text())
    info["features"][schema.IMAGE]["info"]["video.fps"] = 30
    (mixed / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="encoded at 30 fps but the dataset says 10.*mixed fps"):
        Source(mixed)
    untasked = tmp_path / "untasked"
    shutil.copytree(root, untasked)
    (f,) = (untasked / "meta/episodes").glob("*/*.parquet")
    t = pq.read_table(f)
    t = t.set_column(
        t.column_names.index("tasks"), "tasks", pa.array([[]], type=t.schema.field("tasks").type)
    )
    pq.write_table(t, f)
    with pytest.raises(ValueError, match="episode 0 has no task"):
        Source(untasked)


def test_a_detector_model_that_is_neither_a_folder_nor_reachable_says_how_to_get_the_weights(tmp_path):
    from lerobot_endowam.endomotion.detectors import make_detector

    with pytest.raises(ValueError, match="no such folder.*huggingface-cli download"):
        make_detector("grounding-dino", model=str(tmp_path / "nowhere"))
    with pytest.raises(
        ValueError, match="neither a local Grounding DINO folder nor reachable.*huggingface-cli"
    ):
        make_detector("grounding-dino", model="nobody-here/no-such-detector")
    with pytest.raises(ValueError, match="needs --detector-model"):
        make_detector("grounding-dino")
    with pytest.raises(ValueError, match="perception_probe --save-net"):
        make_detector("perception-net", model=str(tmp_path / "net.pt"))


def test_an_interrupted_annotation_resumes_and_an_existing_output_is_never_overwritten(
    converted, tmp_path, capsys, monkeypatch
):
    from lerobot_endowam.endomotion import annotate_dataset

    _, source = converted
    out = tmp_path / "ann"
    argv = [
        "--dataset",
        source,
        "--root",
        out,
        "--repo-id",
        "local/ann",
        "--detector",
        "lumen-pixel",
        "--image-size",
        SIZE,
        "--rolls",
        1,
        "--no-progress",
    ]
    real, calls = annotate_dataset.annotate_part, []

    def stop_at_second(config, ep):
        calls.append(ep.index)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(config, ep)

    monkeypatch.setattr(annotate_dataset, "annotate_part", stop_at_second)
    code, res = run(argv, capsys)
    assert code == 130 and "rerun the same command to resume" in res.err and not out.exists()
    monkeypatch.setattr(annotate_dataset, "annotate_part", real)
    code, res = run(argv, capsys)
    summary = json.loads(res.out.strip().splitlines()[-1])
    assert code == 0 and summary["resumed_parts"] == 1 and summary["source_episodes"] == 2
    other = tmp_path / "taken"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit):
        run([*argv[:3], other, *argv[4:]], capsys)
    assert (
        "is not a LeRobot dataset" in capsys.readouterr().err and (other / "notes.txt").read_text() == "mine"
    )


def test_the_speed_command_reports_each_detector_and_the_stages_after_detection(tmp_path, capsys):
    out = tmp_path / "speed.json"
    code, res = run(
        ["speed", "--detectors", "lumen-pixel", "--frames", 4, "--image-size", 32, "--out", out], capsys
    )
    assert code == 0, res.err[-2000:]
    speed = json.loads(out.read_text())
    assert speed["detectors"]["lumen-pixel"]["frames_per_s"] > 0
    assert (
        speed["whole_annotation_frames_per_s"]["lumen-pixel"]
        <= speed["detectors"]["lumen-pixel"]["frames_per_s"]
    )
    assert speed["after_detection"]["labels_and_8_rolls_frames_per_s"] > 0


def test_the_committed_annotation_tables_are_generated_from_their_json():
    """pixel_only.md (endowam-annotate compare) and closed_loop.md (endowam-analyze rule_closed_loop
    --out) are their JSON's tables, so neither can drift from the numbers."""
    from pathlib import Path

    from lerobot_endowam.endomotion.compare import closed_loop_table, table

    results = Path(__file__).resolve().parents[2] / "results" / "annotation"
    data = json.loads((results / "pixel_only.json").read_text())
    assert (results / "pixel_only.md").read_text() == table(data) + "\n"
    runs = json.loads((results / "closed_loop.json").read_text())
    assert (results / "closed_loop.md").read_text() == closed_loop_table(runs) + "\n"
    assert "privileged" in runs and "lumen-pixel" in runs


def test_the_perception_net_detector_reads_the_net_it_is_handed(tmp_path):
    """The command loads the net (analysis code) and hands it to the detector: a net that sees the
    target as a disc in the middle of every frame gives a target box there on every frame."""
    import torch

    from lerobot_endowam.endomotion.detectors import EpisodeView, make_detector
    from lerobot_env_endoscope.scene import SEG_TARGET, SEG_WALL

    n = 32
    yy, xx = np.mgrid[:n, :n]
    disc = torch.from_numpy(((yy - n / 2) ** 2 + (xx - n / 2) ** 2 < 16).astype(np.float32))

    class Net:
        image_size, reads_insertion = n, False
        seg_of_class = np.asarray([SEG_WALL, SEG_TARGET], dtype=np.uint8)
        seen = []

        def __call__(self, x, instruction, insertion):
            self.seen.append(int(instruction[0]))
            logits = torch.stack([1 - disc, disc])[None].repeat(len(x), 1, 1, 1)
            return logits, torch.full((len(x), n, n), float(np.log(10.0)))

        def instruction_index(self, description):
            return 7

    detector = make_detector("perception-net", net=Net(), model=str(tmp_path / "net.pt"))
    view = EpisodeView(np.zeros((3, n, n, 3), np.uint8), "reach the papilla", "ercp", 0)
    dets = detector.detect(view, branch=False)
    assert len(dets) == 3 and Net.seen == [7]
    for d in dets:
        assert d.target is not None and d.target.pixels == int(disc.sum())
        assert d.target.depth_mm == pytest.approx(10.0, rel=1e-4)
    with pytest.raises(ValueError, match="reads 32 px frames"):
        detector.detect(EpisodeView(np.zeros((1, 16, 16, 3), np.uint8), "x", "ercp", 0), branch=False)
