"""`endowam-annotate speed`: frames/s of each detector and of the stages after detection.

The frames are synthetic endoscope-like views (a lit mucosa disc with a dark lumen and a coloured
blob) at `--image-size`; a detector's cost does not depend on what the frames show. grounding-dino
without --detector-model is Grounding DINO tiny's configuration with random weights, saved to a
temporary folder (its cost is the real model's). The stages after detection (tracks, region
choice, labels and the rolls) are timed on the lumen-pixel detections; encoding is the build's own
stage (its summary's `stages.encoding`).
"""

from __future__ import annotations

import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from .detectors import EpisodeView


def synthetic_frames(n: int, size: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] / (size / 2.0) - 1.0
    out = np.zeros((n, size, size, 3), dtype=np.uint8)
    for i in range(n):
        cx, cy = rng.uniform(-0.4, 0.4, 2)
        r = np.hypot(xx - cx, yy - cy)
        lum = np.clip(0.25 + r, 0, 1) * (np.hypot(xx, yy) <= 1)
        img = np.stack([lum * 0.9, lum * 0.45, lum * 0.4], -1)
        bx, by = rng.uniform(-0.6, 0.6, 2)
        blob = np.hypot(xx - bx, yy - by) < 0.08
        img[blob] = (0.9, 0.85, 0.2)
        out[i] = np.clip(img * 255 + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    return out


def _cpu() -> str:
    flags = ""
    try:
        text = Path("/proc/cpuinfo").read_text()
        flags = " ".join(f for f in ("avx512_bf16", "avx2") if f" {f}" in text)
    except OSError:
        pass
    return f"{platform.machine()} {flags}".strip()


def measure(args, detector_of) -> dict:
    import torch

    from .annotate import annotator_config
    from .episodes import annotate_view, augment
    from .labels import LabelRule
    from .rollouts import Recording

    if args.threads:
        torch.set_num_threads(args.threads)
    frames = synthetic_frames(args.frames, args.image_size)
    task = "ercp"
    from lerobot_env_endoscope.procedures import SPECS, TARGET_CHOICES

    instruction = SPECS[task].instruction.format(where=TARGET_CHOICES[task][0])
    view = EpisodeView(frames, instruction, task, 0, np.zeros((len(frames), 3), np.float32))
    out: dict = {
        "frames": len(frames),
        "image_size": args.image_size,
        "torch_threads": torch.get_num_threads(),
        "cpu": _cpu(),
        "device": args.device,
        "detectors": {},
    }
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.detectors:
            if name == "grounding-dino" and not args.detector_model:
                from .detectors.grounding_dino import save_random_model

                args.detector_model = str(save_random_model(Path(tmp) / "gdino_tiny", size="tiny"))
                model_note = "Grounding DINO tiny's configuration, random weights"
            else:
                model_note = args.detector_model
            detector = detector_of(args, name)
            detector.detect(EpisodeView(frames[:2], instruction, task, 0, view.states[:2]), False)  # warm up
            t0 = time.perf_counter()
            detector.detect(view, False)
            secs = time.perf_counter() - t0
            out["detectors"][name] = {"frames_per_s": round(len(frames) / secs, 2), "model": model_note}
    detector = detector_of(args, "lumen-pixel")
    config = annotator_config("off")
    t0 = time.perf_counter()
    ann = annotate_view(view, detector, config)
    t_all = time.perf_counter() - t0
    t0 = time.perf_counter()
    rec = Recording(
        task,
        0,
        instruction,
        "recorded",
        frames,
        None,
        None,
        view.states,
        np.zeros(len(frames), np.int64),
        np.zeros(len(frames), bool),
    )
    for _ in augment(rec, ann, 8, LabelRule.for_task(task)):
        pass
    t_aug = time.perf_counter() - t0
    lp = out["detectors"].get("lumen-pixel", {}).get("frames_per_s")
    t_det = len(frames) / lp if lp else 0.0
    after = max(t_all - t_det, 1e-9)
    out["after_detection"] = {
        "tracks_and_regions_frames_per_s": round(len(frames) / after, 1),
        "labels_and_8_rolls_frames_per_s": round(len(frames) / t_aug, 1),
    }
    post = after + t_aug
    out["whole_annotation_frames_per_s"] = {
        name: round(len(frames) / (len(frames) / d["frames_per_s"] + post), 2)
        for name, d in out["detectors"].items()
    }
    out["note"] = (
        "recorded frames per second (each gives `rolls` EndoMotion frames); video decoding and AV1 "
        "encoding not included. On a GPU, pass --device cuda to time grounding-dino there."
    )
    return out
