"""A recorded LeRobotDataset as the annotation's input: checked whole before any work, then read
episode by episode as detectors see it (detectors.EpisodeView).

What it reads, in the manner of `lerobot-annotate`'s frame provider
(lerobot/annotations/steerable_pipeline/frames.py): the dataset's metadata, each episode's task
(the instruction), and the camera's frames decoded from the episode's video span
(`decode_video_frames`, PyAV). Optional per-frame columns it passes on when present:
`observation.state` of 3 values (insertion, roll, bending: the labels' bend stop reads the
bending), `observation.phase`, `endomotion.procedure_index` and `endomotion.source_seed`
(what `endowam-annotate convert` and `record-sim` write).

The procedure of an episode (which label rule, which target size, whether a branch is named) is
that column, else `--procedure`, else the env's procedure whose instruction the task is.

Frames: the centre square of the camera's frames (an endoscope's circular view sits in the
middle of a wide frame), resized to `image_size`, one every `source fps / fps` frames.
"""

from __future__ import annotations

import string
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_env_endoscope.procedures import PROCEDURES, SPECS

from . import schema
from .detectors import EpisodeView

DEFAULT_CAMERA = schema.IMAGE


def _template_matches(template: str, text: str) -> bool:
    parts = [p for p, *_ in string.Formatter().parse(template)]
    pos = 0
    for i, part in enumerate(parts):
        if i == 0:
            if not text.startswith(part):
                return False
            pos = len(part)
        elif i == len(parts) - 1 and part:
            if not text.endswith(part) or len(text) - len(part) < pos:
                return False
        else:
            at = text.find(part, pos)
            if at < 0:
                return False
            pos = at + len(part)
    return True


def procedure_of_task(task: str) -> str | None:
    """The env procedure whose instruction template `task` fills, else None."""
    for name in PROCEDURES:
        if _template_matches(SPECS[name].instruction, task):
            return name
    return None


@dataclass
class SourceEpisode:
    index: int
    task: str
    procedure: str
    seed: int
    length: int  # frames in the source
    from_timestamp: float
    video: Path


def local_root(dataset: str, root: Path | None = None) -> Path:
    """A dataset folder: `root`, or `dataset` when it is a folder, or the Hub snapshot of repo id `dataset`."""
    if root is not None:
        return Path(root)
    path = Path(dataset).expanduser()
    if path.is_dir():
        return path
    if dataset.count("/") != 1 or dataset.startswith((".", "/", "~")):
        raise ValueError(f"--dataset {dataset}: no such folder, and not a Hub repo id (owner/name)")
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    try:
        return Path(snapshot_download(dataset, repo_type="dataset"))
    except (LocalEntryNotFoundError, HfHubHTTPError, OSError) as e:
        raise ValueError(
            f"--dataset {dataset}: not a local folder and not reachable on the Hub ({type(e).__name__}); "
            "download it with `huggingface-cli download --repo-type dataset "
            f"{dataset} --local-dir DIR` and pass --dataset DIR"
        ) from None


class Source:
    """A recorded LeRobotDataset, checked (`check` raises ValueError naming the episode) on opening."""

    def __init__(
        self,
        root: Path,
        camera_key: str = DEFAULT_CAMERA,
        fps: int = 10,
        image_size: int = 128,
        procedure: str | None = None,
        episodes: list[int] | None = None,
    ):
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        self.root = Path(root)
        if not (self.root / "meta" / "info.json").is_file():
            raise ValueError(f"{self.root} is not a LeRobotDataset (no meta/info.json)")
        self.meta = LeRobotDatasetMetadata("local/source", root=self.root)
        self.camera_key, self.fps, self.image_size = camera_key, fps, image_size
        if procedure is not None and procedure not in PROCEDURES:
            raise ValueError(f"--procedure must be one of {list(PROCEDURES)}, got {procedure!r}")
        self.procedure = procedure
        self.wanted = episodes
        self.episodes = self.check()

    # ------------------------------------------------------------------ checks (before any work)
    def check(self) -> list[SourceEpisode]:
        meta, key = self.meta, self.camera_key
        if key not in meta.video_keys:
            raise ValueError(
                f"{self.root} has no video camera {key!r}; its cameras are {meta.video_keys or 'none'}: "
                "pass one with --camera-key"
            )
        src_fps = int(meta.fps)
        if self.fps < 1 or src_fps % self.fps:
            raise ValueError(
                f"{self.root} is recorded at {src_fps} fps; --fps {self.fps} must divide it (frames are "
                "taken every source_fps / fps)"
            )
        video_fps = meta.features[key].get("info", {}).get("video.fps")
        if video_fps is not None and round(float(video_fps)) != src_fps:
            raise ValueError(
                f"{self.root}: camera {key} is encoded at {video_fps} fps but the dataset says {src_fps}; "
                "mixed fps: re-record or convert the videos at one fps"
            )
        if self.image_size < 16:
            raise ValueError(f"--image-size must be >= 16, got {self.image_size}")
        eps = meta.episodes
        n = len(eps)
        wanted = list(range(n)) if self.wanted is None else list(self.wanted)
        bad = [e for e in wanted if not 0 <= e < n]
        if bad:
            raise ValueError(f"--episodes {bad} are not in {self.root} (it has episodes 0..{n - 1})")
        columns = self._columns(wanted)
        out, problems = [], []
        checked_videos: dict[Path, float] = {}
        for e in wanted:
            row = eps[e]
            tasks = [t for t in (row.get("tasks") or []) if isinstance(t, str) and t.strip()]
            if not tasks:
                problems.append(f"episode {e} has no task (the instruction)")
                continue
            if len(tasks) > 1:
                problems.append(
                    f"episode {e} has {len(tasks)} tasks {tasks}; EndoMotion needs one instruction"
                )
                continue
            proc = columns.get(e, {}).get("procedure") or self.procedure or procedure_of_task(tasks[0])
            if proc is None:
                problems.append(
                    f"episode {e}'s task {tasks[0]!r} names no known procedure; pass --procedure "
                    f"(one of {list(PROCEDURES)})"
                )
                continue
            video = self.root / meta.get_video_file_path(e, key)
            if video not in checked_videos:
                checked_videos[video] = _video_fps(video)
            if round(checked_videos[video]) != src_fps:
                problems.append(
                    f"episode {e}'s video {video.name} runs at {checked_videos[video]:.3g} fps, the dataset "
                    f"at {src_fps} (mixed fps)"
                )
                continue
            seed = columns.get(e, {}).get("seed")
            out.append(
                SourceEpisode(
                    e,
                    tasks[0],
                    proc,
                    int(e if seed is None else seed),
                    int(row["length"]),
                    float(row[f"videos/{key}/from_timestamp"]),
                    video,
                )
            )
        if problems:
            raise ValueError(f"{self.root}: " + "; ".join(problems) + ". Nothing was annotated.")
        return out

    def _columns(self, wanted: list[int]) -> dict[int, dict]:
        """Per episode: the procedure and seed columns, where the dataset has them."""
        have = set(self.meta.features)
        cols = [c for c in (schema.PROCEDURE, schema.SOURCE_SEED) if c in have]
        if not cols:
            return {}
        table = self._table(["episode_index", *cols])
        out: dict[int, dict] = {}
        for e in wanted:
            rows = table[table["episode_index"] == e]
            if rows.empty:
                continue
            info = {}
            if schema.PROCEDURE in cols:
                p = int(np.ravel(rows[schema.PROCEDURE].iloc[0])[0])
                if not 0 <= p < len(PROCEDURES):
                    raise ValueError(f"episode {e}: {schema.PROCEDURE} {p} is no procedure index")
                info["procedure"] = PROCEDURES[p]
            if schema.SOURCE_SEED in cols:
                info["seed"] = int(np.ravel(rows[schema.SOURCE_SEED].iloc[0])[0])
            out[e] = info
        return out

    def _table(self, columns: list[str]):
        import pandas as pd
        import pyarrow.parquet as pq

        files = sorted((self.root / "data").glob("*/*.parquet"))
        return pd.concat([pq.read_table(f, columns=columns).to_pandas() for f in files], ignore_index=True)

    # ------------------------------------------------------------------ reading
    @property
    def stride(self) -> int:
        return int(self.meta.fps) // self.fps

    def read(self, ep: SourceEpisode) -> EpisodeView:
        """The episode's frames (every `stride`-th, centre square, `image_size`), state and task."""
        from lerobot.datasets.video_utils import decode_video_frames

        keep = np.arange(0, ep.length, self.stride)
        src_fps = float(self.meta.fps)
        timestamps = [float(ep.from_timestamp + int(i) / src_fps) for i in keep]
        frames = decode_video_frames(
            ep.video, timestamps, tolerance_s=0.5 / src_fps, backend="pyav", return_uint8=True
        )
        frames = square(frames.permute(0, 2, 3, 1).numpy(), self.image_size)
        have = set(self.meta.features)
        cols = [c for c in (schema.STATE, schema.PHASE) if c in have]
        states = np.zeros((len(keep), 3), dtype=np.float32)
        phases = None
        if cols:
            t = self._episode_rows(ep.index, cols)
            if schema.STATE in cols:
                s = np.stack(t[schema.STATE].to_numpy())
                if s.shape[1] == 3:
                    states = s[keep].astype(np.float32)
            if schema.PHASE in cols:
                phases = np.stack(t[schema.PHASE].to_numpy()).reshape(-1)[keep].astype(np.int64)
        return EpisodeView(frames, ep.task, ep.procedure, ep.seed, states, phases=phases)

    def _episode_rows(self, episode: int, columns: list[str]):
        import pyarrow.parquet as pq

        path = self.root / self.meta.get_data_file_path(episode)
        t = pq.read_table(path, columns=["episode_index", "frame_index", *columns]).to_pandas()
        return t[t["episode_index"] == episode].sort_values("frame_index")

    def record(self) -> dict:
        """The source as a build's plan records it (its content, not where it lies)."""
        from .fingerprint import dataset_fingerprint

        return {
            "fingerprint": dataset_fingerprint(self.root),
            "camera_key": self.camera_key,
            "fps": int(self.meta.fps),
            "episodes": [e.index for e in self.episodes],
        }


def _video_fps(path: Path) -> float:
    import av

    if not path.is_file():
        raise ValueError(f"video {path} is missing")
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        rate = s.average_rate or s.base_rate or s.guessed_rate
        return float(rate) if rate else float("nan")


def square(frames: np.ndarray, size: int) -> np.ndarray:
    """(T, H, W, 3) uint8 -> the centre square of each frame resized to (T, size, size, 3)."""
    t, h, w, _ = frames.shape
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    frames = frames[:, top : top + side, left : left + side]
    if side == size:
        return np.ascontiguousarray(frames)
    import torch
    import torch.nn.functional as F  # noqa: N812

    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=side > size, align_corners=False)
    return x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
