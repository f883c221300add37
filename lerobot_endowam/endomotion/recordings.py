"""Recordings into plain LeRobotDatasets, the input of `endowam-annotate`.

- `convert`: a folder of procedure videos and a small manifest (video -> instruction, procedure)
  into a LeRobotDataset: one episode per video, the camera as `observation.images.endoscope`,
  the procedure as `endomotion.procedure_index`, the instruction as the episode's task.
- `record_sim`: simulator episodes as a plain recording (frames, state, task; no segmentation, no
  depth): the same noisy-expert rollouts `endowam-build-dataset` annotates from its renders, so a
  pixel-only annotation of them can be compared with the privileged build of the same episodes.

Manifest: a CSV with a header, or a JSON list of objects, with the fields `video` (a path, relative to
the manifest's folder), `instruction`, and `procedure` (one of the env's procedures; optional when the
instruction is one of the env's own). Every row is checked (file, fps, frame size, procedure) before
anything is written; the output root must not exist.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from lerobot_env_endoscope.procedures import PROCEDURES

from . import schema
from .source import procedure_of_task, square

ROBOT_TYPE = "endoscope"


def plain_features(image_size: int, state: bool, phase: bool = False) -> dict:
    feats = {
        schema.IMAGE: {
            "dtype": "video",
            "shape": (image_size, image_size, 3),
            "names": ["height", "width", "channels"],
        },
        schema.PROCEDURE: schema.EPISODE_FEATURES[schema.PROCEDURE],
        schema.SOURCE_SEED: schema.EPISODE_FEATURES[schema.SOURCE_SEED],
    }
    if state:
        feats[schema.STATE] = {"dtype": "float32", "shape": (3,), "names": schema.STATE_NAMES}
    if phase:
        feats[schema.PHASE] = {"dtype": "float32", "shape": (1,), "names": ["phase"]}
    return feats


def read_manifest(path: Path) -> list[dict]:
    """The manifest's rows, each with `video` resolved and `procedure` filled; ValueError on any bad row."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--manifest {path}: no such file")
    if path.suffix.lower() == ".json":
        rows = json.loads(path.read_text())
        if not isinstance(rows, list):
            raise ValueError(
                f"{path}: a JSON manifest is a list of {{video, instruction, procedure}} objects"
            )
    else:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path} lists no videos")
    out, problems = [], []
    for i, row in enumerate(rows):
        video = (row.get("video") or "").strip()
        instruction = (row.get("instruction") or "").strip()
        proc = (row.get("procedure") or "").strip() or procedure_of_task(instruction)
        where = f"row {i + 1} ({video or 'no video'})"
        if not video:
            problems.append(f"{where}: no video")
            continue
        file = (path.parent / video).resolve()
        if not file.is_file():
            problems.append(f"{where}: {file} does not exist")
        if not instruction:
            problems.append(f"{where}: no instruction (the episode's task)")
        if proc not in PROCEDURES:
            problems.append(f"{where}: procedure {proc!r} is not one of {list(PROCEDURES)}")
        out.append({"video": file, "instruction": instruction, "procedure": proc})
    if problems:
        raise ValueError(f"{path}: " + "; ".join(problems))
    return out


def _probe(video: Path) -> tuple[float, int, int, int]:
    """(fps, frames, height, width) of a video's first stream."""
    import av

    with av.open(str(video)) as c:
        s = c.streams.video[0]
        rate = s.average_rate or s.base_rate or s.guessed_rate
        return float(rate or 0), int(s.frames or 0), int(s.codec_context.height), int(s.codec_context.width)


def _frames(video: Path, stride: int):
    import av

    with av.open(str(video)) as c:
        for i, frame in enumerate(c.decode(video=0)):
            if i % stride == 0:
                yield frame.to_ndarray(format="rgb24")


def convert(
    manifest: Path, root: Path, repo_id: str, fps: int = 10, image_size: int = 128, progress: bool = True
) -> dict:
    """Write the manifest's videos as a LeRobotDataset at `root` (which must not exist)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    root = Path(root)
    if root.exists():
        raise ValueError(f"--root {root} exists; the converter never overwrites: choose another or delete it")
    rows = read_manifest(manifest)
    problems = []
    for row in rows:
        src_fps, _, h, w = _probe(row["video"])
        row["stride"] = round(src_fps / fps) if src_fps else 0
        if not src_fps or abs(src_fps - row["stride"] * fps) > 1e-3 * src_fps or row["stride"] < 1:
            problems.append(
                f"{row['video'].name} runs at {src_fps:.4g} fps, which --fps {fps} does not divide"
            )
        if min(h, w) < image_size // 2:
            problems.append(f"{row['video'].name} is {w}x{h}, too small for --image-size {image_size}")
    rates = {round(_probe(r["video"])[0], 3) for r in rows}
    if problems:
        raise ValueError(
            "; ".join(problems) + (f" (the videos' fps: {sorted(rates)})" if len(rates) > 1 else "")
        )
    ds = LeRobotDataset.create(
        repo_id,
        fps,
        plain_features(image_size, state=False),
        root=root,
        robot_type=ROBOT_TYPE,
        use_videos=True,
    )
    frames = 0
    for k, row in enumerate(tqdm(rows, desc="convert", unit="video", disable=not progress)):
        proc = np.array([PROCEDURES.index(row["procedure"])], dtype=np.int64)
        n = 0
        for img in _frames(row["video"], row["stride"]):
            ds.add_frame(
                {
                    schema.IMAGE: square(img[None], image_size)[0],
                    schema.PROCEDURE: proc,
                    schema.SOURCE_SEED: np.array([k], dtype=np.int64),
                    "task": row["instruction"],
                }
            )
            n += 1
        if n == 0:
            raise ValueError(f"{row['video']} decodes to no frames")
        ds.save_episode()
        frames += n
    ds.finalize()
    return {"root": str(root), "episodes": len(rows), "frames": frames, "fps": fps}


def record_sim(
    root: Path,
    repo_id: str,
    tasks: list[str],
    episodes_per_task: int,
    seed: int = 0,
    image_size: int = 128,
    phase: bool = False,
    progress: bool = True,
) -> dict:
    """Simulator episodes as a plain LeRobotDataset: the expert rollouts (and retries) of
    `endowam-build-dataset --episodes-per-task N --seed S` (its default action noise), frames, state
    and task only (`phase`: the env's phase too)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    from .build import BuildConfig, _env
    from .export import FPS
    from .rollouts import record

    root = Path(root)
    if root.exists():
        raise ValueError(f"--root {root} exists; choose another or delete it")
    config = BuildConfig(
        root=root,
        repo_id=repo_id,
        episodes_per_task=episodes_per_task,
        seed=seed,
        tasks=tuple(tasks),
        image_size=image_size,
    )
    slots = config.slots()
    ds = LeRobotDataset.create(
        repo_id,
        FPS,
        plain_features(image_size, state=True, phase=phase),
        root=root,
        robot_type=ROBOT_TYPE,
        use_videos=True,
    )
    kept = []
    for slot in tqdm(slots, desc="record-sim", unit="traj", disable=not progress):
        env = _env(slot.task, image_size)
        for s in slot.seeds:
            rec = record(env, s, config.noise, target=slot.target)
            if rec.outcome == "success":
                break
        else:
            continue
        for i in range(len(rec)):
            frame = {
                schema.IMAGE: rec.frames[i],
                schema.STATE: rec.states[i].astype(np.float32),
                schema.PROCEDURE: np.array([PROCEDURES.index(rec.task)], dtype=np.int64),
                schema.SOURCE_SEED: np.array([rec.seed], dtype=np.int64),
                "task": rec.instruction,
            }
            if phase:
                frame[schema.PHASE] = np.array([rec.phases[i]], dtype=np.float32)
            ds.add_frame(frame)
        ds.save_episode()
        kept.append({"task": rec.task, "seed": rec.seed, "frames": len(rec)})
    ds.finalize()
    return {"root": str(root), "episodes": len(kept), "frames": sum(k["frames"] for k in kept), "kept": kept}
