"""Content digests: a dataset's fingerprint (what a build produced, comparable across machines) and
a file's digest (a checkpoint's weights: which evaluation or build belongs to it).

The hash covers every frame's numbers (state, action, labels, boxes, indices), read column by
column in episode order, not the parquet bytes (their layout depends on the pyarrow version) nor
the videos (an AV1 encoder's output depends on its build). Two builds from the same command and
seed give the same fingerprint; results record it next to every number trained on the dataset.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np


def file_digest(path: str | Path) -> str:
    """First 12 hex digits of a file's sha256."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:12]


def dataset_fingerprint(root: str | Path) -> str:
    """sha256 (first 16 hex digits) of the frame table of the LeRobotDataset at `root`."""
    import pyarrow.parquet as pq

    files = sorted((Path(root) / "data").glob("**/*.parquet"))
    if not files:
        raise FileNotFoundError(f"{root} has no data/**/*.parquet: not a LeRobotDataset v3")
    tables = [pq.read_table(f) for f in files]
    columns = sorted(set().union(*(t.column_names for t in tables)))
    order = np.concatenate([t.column("index").to_numpy() for t in tables])
    h = hashlib.sha256()
    for name in columns:
        if name == "timestamp":  # float seconds derived from frame_index and fps
            continue
        values = np.concatenate(
            [
                np.stack(t.column(name).to_numpy(zero_copy_only=False))
                if name in t.column_names
                else np.full(len(t), np.nan)
                for t in tables
            ]
        )
        values = values[np.argsort(order, kind="stable")]
        h.update(name.encode())
        h.update(np.ascontiguousarray(values.astype(np.float64)).tobytes())
    return h.hexdigest()[:16]
