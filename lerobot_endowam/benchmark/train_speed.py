"""Training throughput of EndoWAM: samples/s of a full `lerobot-train` step, set-ups side by side.

A step here is what `lerobot-train` does per batch: wait for the DataLoader (LeRobotDataset with
the policy's delta timestamps, video decoded by the workers), the policy pre-processor, forward,
backward, gradient clipping, AdamW, on the recipe's model (configs/endowam_small.json). The
`TrainSetup`s are timed in alternating rounds of one process on one dataset, so all see the
same machine in the same minutes:

- `BEFORE`: the data layout and settings the project trained with until the labels were derived
  from the action chunk: every `observation.*` key, the camera included, loaded at the whole
  chunk (8 decoded frames a sample, of which the model reads 2), 2 torch threads with 4
  data-loader workers, the video loss on the whole batch, diffusers' per-token AdaLN modulation
  and torch's per-parameter AdamW loop.
- `AFTER`: only the frames the model reads, 1 torch thread with 1 worker (on 2 cores, threads
  that share a core with the workers or another job stall at every parallel region), the video
  loss on a quarter of the batch, the AdaLN modulation once per latent frame (`frame_modulation`)
  and the fused AdamW (`optimizer_fused`).
- `COMPILED`: `AFTER` with compiled transformer blocks (`compile_model`).
- `FAST`: `COMPILED` plus bfloat16 autocast with float32 weights (`use_amp`, math SDPA kernel on
  a CPU). Only for a CPU with bfloat16 arithmetic (AVX512-BF16 or AMX): elsewhere bfloat16 runs
  in software and a step is an order of magnitude slower.
- `FAST_OLD`: `FAST` with diffusers' per-token modulation and the per-parameter AdamW: the fastest
  set-up before those two, beside `FAST` to show what they add.

Each set-up trains its own copy of the model (same seed, same initial weights), because
compiling changes a model in place. `endowam-speed --train --dataset-root <EndoMotion>` prints
them and the ratio of the last to the first (`default_setups()`: `fast` last where the CPU has
bfloat16 arithmetic, `compiled` elsewhere).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch

from lerobot_endowam.endomotion.schema import IMAGE


@dataclass(frozen=True)
class TrainSetup:
    name: str
    threads: int  # torch intra-op threads of the training process
    workers: int  # DataLoader worker processes
    video_batch_fraction: float  # EndoWAMConfig.video_batch_fraction
    decode_chunk: bool  # load every observation key at the whole action chunk (the old layout)
    amp: bool = False  # EndoWAMConfig.use_amp
    compile: bool = False  # EndoWAMConfig.compile_model
    frame_modulation: bool = True  # EndoWAMConfig.frame_modulation
    fused_adamw: bool = True  # EndoWAMConfig.optimizer_fused

    def __post_init__(self) -> None:
        if self.threads < 1 or self.workers < 0 or not 0.0 < self.video_batch_fraction <= 1.0:
            raise ValueError(f"bad TrainSetup {self}: threads >= 1, workers >= 0, fraction in (0, 1]")

    def policy_fields(self) -> dict:
        """The EndoWAMConfig fields this set-up sets (the rest comes from the recipe's config)."""
        return {
            "video_batch_fraction": self.video_batch_fraction,
            "use_amp": self.amp,
            "compile_model": self.compile,
            "frame_modulation": self.frame_modulation,
            "optimizer_fused": self.fused_adamw,
        }


BEFORE = TrainSetup(
    "before",
    threads=2,
    workers=4,
    video_batch_fraction=1.0,
    decode_chunk=True,
    frame_modulation=False,
    fused_adamw=False,
)
AFTER = TrainSetup("after", threads=1, workers=1, video_batch_fraction=0.25, decode_chunk=False)
COMPILED = replace(AFTER, name="compiled", compile=True)
FAST = replace(COMPILED, name="fast", amp=True)
FAST_OLD = replace(FAST, name="fast_old", frame_modulation=False, fused_adamw=False)
SETUPS = {s.name: s for s in (BEFORE, AFTER, COMPILED, FAST_OLD, FAST)}


def default_setups() -> tuple[str, ...]:
    """The set-ups `endowam-speed --train` measures: bfloat16 ones only on a CPU that does bfloat16
    arithmetic (elsewhere it is emulated and an order of magnitude slower); the last is the best
    this machine has, and the printed ratio is it over `before`."""
    from lerobot_endowam.policies.endowam.modeling_endowam import cpu_has_bfloat16

    return ("before", "after", "compiled") + (("fast_old", "fast") if cpu_has_bfloat16() else ())


def _dataset(root: Path, repo_id: str, cfg: Any, decode_chunk: bool):
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    delta = resolve_delta_timestamps(cfg, meta)
    if decode_chunk:
        old = sorted(set(range(cfg.chunk_size)) | set(cfg.observation_delta_indices))
        delta = {
            k: ([i / meta.fps for i in old] if k.startswith("observation.") else v) for k, v in delta.items()
        }
    return LeRobotDataset(repo_id, root=root, delta_timestamps=delta), meta


def _round(
    policy,
    opt,
    pre,
    dataset,
    s: TrainSetup,
    batch_size: int,
    steps: int,
    warmup: int,
    seed: int,
    positions: list[int] | None,
    clip: float,
    bar,
) -> tuple[float, float]:
    """One round of a set-up: warmup + steps training steps on a fresh DataLoader -> (seconds of
    the timed steps, seconds they waited for data)."""
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=True,
        num_workers=s.workers,
        drop_last=True,
        generator=torch.Generator().manual_seed(seed),
        prefetch_factor=2 if s.workers else None,
        multiprocessing_context="fork" if s.workers else None,
    )
    it = iter(loader)
    t0, wait = time.perf_counter(), 0.0
    for i in range(warmup + steps):
        if i == warmup:
            t0, wait = time.perf_counter(), 0.0
        tw = time.perf_counter()
        batch = next(it)
        wait += time.perf_counter() - tw
        if positions is not None:
            batch = _select(batch, positions)
        loss, _ = policy.forward(pre(batch))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), clip)
        opt.step()
        opt.zero_grad(set_to_none=True)
        if bar is not None:
            bar.update(1)
    elapsed = time.perf_counter() - t0
    del it, loader
    return elapsed, wait


def _decoder_cache():
    from lerobot.datasets import video_utils

    return video_utils._default_decoder_cache


def _select(batch: dict, positions: list[int]) -> dict:
    """Keep the policy's observation indices of a batch loaded at the whole chunk."""
    out = {}
    for k, v in batch.items():
        if k.startswith("observation.") and isinstance(v, torch.Tensor) and v.ndim >= 2:
            out[k] = v[:, positions]
        else:
            out[k] = v
    return out


RECIPE_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "endowam_small.json"
# What a TrainSetup sets itself; the rest of the model comes from the recipe's config.
SETUP_FIELDS = tuple(BEFORE.policy_fields())


def recipe_policy_fields(path: Path = RECIPE_CONFIG) -> dict:
    """The recipe's policy fields (configs/endowam_small.json) less its type and the set-up's own."""
    import json

    fields = json.loads(path.read_text())["policy"]
    return {k: v for k, v in fields.items() if k != "type" and k not in SETUP_FIELDS}


def measure(
    root: str | Path,
    repo_id: str = "local/endomotion",
    setups: tuple[TrainSetup, ...] | None = None,
    batch_size: int = 16,
    steps: int = 8,
    warmup: int = 2,
    rounds: int = 2,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """samples/s per set-up and round (rounds alternate between the set-ups)."""
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_endowam.policies.endowam.configuration_endowam import EndoWAMConfig

    if batch_size < 1 or steps < 1 or warmup < 0 or rounds < 1:
        raise ValueError("batch_size, steps and rounds must be >= 1, warmup >= 0")
    setups = setups or tuple(SETUPS[n] for n in default_setups())
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(
            f"{root} is not a LeRobotDataset (no meta/info.json); build one with "
            "endowam-build-dataset --root <dir> ..."
        )
    policy_fields = recipe_policy_fields()
    cfg = EndoWAMConfig(device="cpu", **policy_fields)
    data = {}
    for s in setups:
        if s.decode_chunk not in data:
            data[s.decode_chunk] = _dataset(root, repo_id, cfg, s.decode_chunk)
    ds, meta = data[setups[0].decode_chunk]
    if tuple(meta.features[IMAGE]["shape"][:2]) != (cfg.image_size, cfg.image_size):
        raise ValueError(
            f"the dataset's frames are {meta.features[IMAGE]['shape'][:2]}, the small preset reads "
            f"{cfg.image_size}x{cfg.image_size}"
        )
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    trainers = {}
    for s in setups:  # one model per set-up, all from the same initial weights
        torch.manual_seed(seed)
        c = EndoWAMConfig(device="cpu", **{**policy_fields, **s.policy_fields()})
        policy = make_policy(c, ds_meta=meta)
        policy.train()
        # The optimizer lerobot-train builds: the policy's preset (AdamW, fused or not).
        trainers[s.name] = (policy, c.get_optimizer_preset().build(policy.get_optim_params()))
    positions = cfg.observation_delta_indices
    old_positions = [sorted(set(range(cfg.chunk_size)) | set(positions)).index(i) for i in positions]
    results: dict[str, dict] = {
        s.name: {"setup": asdict(s), "samples_per_s": [], "data_wait_s": []} for s in setups
    }
    threads_before = torch.get_num_threads()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=rounds * len(setups) * (steps + warmup), desc="train steps", unit="step")
    try:
        for _ in range(rounds):
            for s in setups:
                torch.set_num_threads(s.threads)
                policy, opt = trainers[s.name]
                dataset = data[s.decode_chunk][0]
                # LeRobot keeps one module-level cache of open decoders; workers forked after a
                # set-up that decoded in this process (0 workers) would share those file handles
                # and read each other's offsets ("Invalid data found when processing input").
                _decoder_cache().clear()
                elapsed, wait = _round(
                    policy,
                    opt,
                    pre,
                    dataset,
                    s,
                    batch_size,
                    steps,
                    warmup,
                    seed,
                    old_positions if s.decode_chunk else None,
                    cfg.optimizer_grad_clip_norm,
                    bar,
                )
                results[s.name]["samples_per_s"].append(steps * batch_size / elapsed)
                results[s.name]["data_wait_s"].append(wait / steps)
    finally:
        torch.set_num_threads(threads_before)
        if bar is not None:
            bar.close()
    for r in results.values():
        r["median_samples_per_s"] = statistics.median(r["samples_per_s"])
    names = [s.name for s in setups]
    out = {
        "batch_size": batch_size,
        "steps_per_round": steps,
        "rounds": rounds,
        "frames_per_sample": {s.name: len(data[s.decode_chunk][0].delta_timestamps[IMAGE]) for s in setups},
        "setups": results,
    }
    if len(names) >= 2:
        out["ratio"] = results[names[-1]]["median_samples_per_s"] / results[names[0]]["median_samples_per_s"]
        out["ratio_of"] = [names[-1], names[0]]
    return out


def report(result: dict) -> str:
    lines = [
        f"EndoWAM small training step, batch {result['batch_size']}, {result['rounds']} alternating rounds "
        f"of {result['steps_per_round']} steps"
    ]
    for name, r in result["setups"].items():
        s = r["setup"]
        rates = " ".join(f"{x:.1f}" for x in r["samples_per_s"])
        lines.append(
            f"  {name:8s} {r['median_samples_per_s']:6.1f} samples/s (rounds: {rates})  "
            f"{result['frames_per_sample'][name]} frames/sample, {s['threads']} threads, {s['workers']} workers, "
            f"video loss on {s['video_batch_fraction']:.2f} of the batch, amp {'on' if s['amp'] else 'off'}, "
            f"compiled blocks {'on' if s['compile'] else 'off'}, frame modulation "
            f"{'on' if s['frame_modulation'] else 'off'}, fused AdamW {'on' if s['fused_adamw'] else 'off'}, data wait "
            f"{statistics.median(r['data_wait_s']) * 1e3:.0f} ms/step"
        )
    if "ratio" in result:
        lines.append(f"  ratio {result['ratio_of'][0]} / {result['ratio_of'][1]}: {result['ratio']:.2f}x")
    return "\n".join(lines)
