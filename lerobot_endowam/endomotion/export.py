"""Writing EndoMotion with LeRobot's own writer: parts, then one merged LeRobotDataset v3.

Why parts. LeRobot's writer is append-only and only consistent after `finalize()`: a process
killed mid-build leaves a data parquet without its footer and an info.json ahead of the episode
index. So every trajectory (its `rolls` episodes) is written as its own small dataset with
`create / add_frame / save_episode / finalize` into `<name>.tmp/` and renamed to `<name>/` only
when complete. A rerun deletes leftover `.tmp` parts and builds only the missing ones: nothing is
duplicated or half-written, workers never share a writer, and the final dataset is the merge of
the parts by LeRobot's `aggregate_datasets` (the same tool that merges shards), written to a
temporary folder and renamed to `--root` at the very end.

Video: `streaming_encoding` (frames go straight to the AV1 encoder thread instead of a PNG round
trip) with a queue longer than any episode: LeRobot's streaming encoder drops frames when its
queue is full, which a faster-than-real-time builder would otherwise hit.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from . import schema

PART_INFO = "part.json"  # inside every finished part (a failed slot is a part with no dataset)
BUILD_INFO = "meta/endomotion_build.json"  # inside the final dataset: the build's plan and results
ROBOT_TYPE = "endoscope"
FPS = 10


def dataset_features(image_size: int) -> dict:
    return {**schema.features(image_size), **schema.EPISODE_FEATURES}


def is_dataset(path: Path) -> bool:
    return (Path(path) / "meta" / "info.json").is_file()


def write_part(
    part_dir: Path,
    repo_id: str,
    image_size: int,
    instruction: str,
    episodes: Iterable[dict],
    max_frames: int,
    info: dict,
    fps: int = FPS,
) -> dict:
    """Write the episodes as one finished part; returns seconds spent {'augmentation', 'encoding'}.

    `episodes` is consumed lazily: time spent producing an episode counts as augmentation, time in
    LeRobot's writer as encoding.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    tmp = part_dir.with_name(part_dir.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    seconds = {"augmentation": 0.0, "encoding": 0.0}
    t0 = time.perf_counter()
    ds = LeRobotDataset.create(
        repo_id,
        fps,
        dataset_features(image_size),
        root=tmp,
        robot_type=ROBOT_TYPE,
        use_videos=True,
        streaming_encoding=True,
        encoder_queue_maxsize=max_frames + 1,
    )
    seconds["encoding"] += time.perf_counter() - t0
    it = iter(episodes)
    while True:
        t0 = time.perf_counter()
        ep = next(it, None)
        seconds["augmentation"] += time.perf_counter() - t0
        if ep is None:
            break
        t0 = time.perf_counter()
        n = len(ep[schema.IMAGE])
        for i in range(n):
            ds.add_frame({**{k: v[i] for k, v in ep.items()}, "task": instruction})
        ds.save_episode()
        seconds["encoding"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    ds.finalize()
    seconds["encoding"] += time.perf_counter() - t0
    _write_json(tmp / PART_INFO, {**info, "seconds": {**info.get("seconds", {}), **seconds}})
    os.replace(tmp, part_dir)  # atomic: a part directory exists only once complete
    return seconds


def write_empty_part(part_dir: Path, info: dict) -> None:
    """A slot whose every attempt failed: recorded (not retried on resume), holds no episodes."""
    tmp = part_dir.with_name(part_dir.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    _write_json(tmp / PART_INFO, info)
    os.replace(tmp, part_dir)


def read_part(part_dir: Path) -> dict:
    return json.loads((Path(part_dir) / PART_INFO).read_text())


def merge(part_dirs: list[Path], repo_id: str, out: Path) -> None:
    """Merge finished parts (in this order) into a new dataset at `out` (must not exist).

    One video and one data file per part are kept (concatenate_*=False): LeRobot's concatenation
    rewrites the growing destination file for every source, quadratic at the full 0.98M-frame
    scale, while copying is linear.
    """
    from lerobot.datasets.aggregate import aggregate_datasets

    if not part_dirs:
        raise ValueError("nothing to merge: no part holds an episode")
    aggregate_datasets(
        repo_ids=[repo_id] * len(part_dirs),
        aggr_repo_id=repo_id,
        roots=list(part_dirs),
        aggr_root=out,
        concatenate_videos=False,
        concatenate_data=False,
    )


def read_frames(root: Path, columns: list[str]) -> dict[str, np.ndarray]:
    """Selected per-frame columns of a dataset, straight from its parquet files (rows x values)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted((Path(root) / "data").glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"no data files under {root}/data")
    table = pa.concat_tables([pq.read_table(f, columns=columns) for f in files])
    out = {}
    for c in columns:
        col = table.column(c).combine_chunks()
        if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type):
            out[c] = col.flatten().to_numpy().reshape(len(col), -1)
        else:
            out[c] = col.to_numpy().reshape(len(col), 1)
    return out


def _write_json(path: Path, obj: dict) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=True))
