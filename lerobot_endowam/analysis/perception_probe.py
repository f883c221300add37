"""Is what the rule needs in the frame? A learned camera-side annotator drives the env.

The labelling rule, with the annotator reading the rendered segmentation and depth, navigates far
more often than a learned policy that sees only the RGB frame. This probe splits that gap in two. `PerceptionNet` learns the annotator's inputs from the RGB frame
and the instruction: each pixel's class (`SEG_CLASSES`: the instructed target, its look-alike, the
instructed branch's wall, lens debris, ...) and its depth. The unchanged annotator (detector, Kalman
tracks, region choice, search) and rule then drive the env on those predictions, with the detector's
simulated noise off (the net's errors are the noise); the env's renders are never read. If this
navigates, the frame holds what the commands need and a policy's failure lies in learning the
control law (its history, its steep thresholds) from demonstrations; if it does not, the frame does
not show it well enough at this size. `PerceivedRule(true_renders=...)` hands one render back, which
says which of the two (classes or depth) the episodes are lost on (results/analysis/perception_probe/
holds the runs).

The net is fully convolutional: a 4 x 4 patchify to 32 x 32, two stride-2
stages to 8 x 8, an instruction embedding added at 16 x 16 (which calyx, which lesion: the grounding
a prompted detector gets from its prompt), a U-Net-style decoder back to 32 x 32, and its class
logits and log-depth upsampled bilinearly to the frame. It trains on expert recordings
(`rollouts.record`: frames with their renders, action-noise bursts included) at the env's random
camera rolls of non-protocol seeds.

    endowam-analyze perception_probe --train-seeds 0 40 --epochs 6 --save-net outputs/perception/net.pt \
        --closed-loop-episodes 16 --out results/analysis/perception_probe/probe.json
    endowam-analyze perception_probe --load-net outputs/perception/net.pt --closed-loop-episodes 16 --out ...

Records expert episodes of `--train-seeds FIRST COUNT` per procedure (and `--heldout-seeds`, scored
per epoch), trains `PerceptionNet` on their renders, then drives `--closed-loop-episodes` development
seeds per procedure (from `--closed-loop-seed`, 3000) with the annotator + rule on the net's
predictions, reported as `endowam-analyze onpolicy` does (into <out> with .onpolicy.json / .onpolicy.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lerobot_endowam.cli.args import add_rule_options, non_negative_int, positive_int, rule_options
from lerobot_env_endoscope.procedures import PROCEDURES, SPECS, TARGET_CHOICES
from lerobot_env_endoscope.scene import (
    SEG_BRANCH,
    SEG_DISTRACTOR,
    SEG_NONE,
    SEG_OCCLUDER,
    SEG_TARGET,
    SEG_WALL,
)
from lerobot_env_endoscope.steering import from_bins, to_bins

from ..endomotion.annotate import Annotator, AnnotatorConfig, annotator_config, procedure_args
from ..endomotion.closed_loop import annotated_command
from ..endomotion.labels import LabelRule

SEG_CLASSES = (SEG_WALL, SEG_TARGET, SEG_DISTRACTOR, SEG_OCCLUDER, SEG_BRANCH, SEG_NONE)  # the net's class k
CLASS_NAMES = ("wall", "target", "distractor", "occluder", "branch", "none")  # SEG_CLASSES by name
_SEG_OF_CLASS = np.asarray(SEG_CLASSES, dtype=np.uint8)  # the net's class index -> SEG_* (the render's)
_CLASS_OF_SEG = np.zeros(
    256, dtype=np.uint8
)  # SEG_* -> the net's class index (seg_to_class checks the classes)
_CLASS_OF_SEG[_SEG_OF_CLASS] = np.arange(len(SEG_CLASSES), dtype=np.uint8)
DEPTH_RANGE_MM = (0.3, 400.0)  # the depth target is clipped to this (400: the renderer's far clip)
# Every instruction the env gives: (procedure, the instructed target's description), in a fixed order.
INSTRUCTIONS = tuple((p, where) for p in PROCEDURES for where in TARGET_CHOICES[p])
PROBE_FORMAT = (
    "endowam-perception-probe/1"  # the saved file's layout tag (save_net / load_net); saved files carry it
)

# (pixels HWC, instruction, the scope's insertion reading in mm) -> (seg, depth)
Eyes = Callable[[np.ndarray, str, float], "tuple[np.ndarray, np.ndarray]"]
# The insertion reading as the net reads it (about 0-1.5 over an episode).
INSERTION_SCALE_MM = 100.0


def instruction_index(description: str) -> int:
    """The index into INSTRUCTIONS of an env's task description (its language instruction)."""
    for k, (proc, where) in enumerate(INSTRUCTIONS):
        if SPECS[proc].instruction.format(where=where) == description:
            return k
    raise ValueError(
        f"{description!r} is none of the env's instructions; the perception probe knows the "
        f"{len(INSTRUCTIONS)} of {list(PROCEDURES)} (procedures.TARGET_CHOICES)"
    )


def seg_to_class(seg: np.ndarray) -> np.ndarray:
    """Render classes (SEG_*) -> the net's class indices (uint8)."""
    known = np.isin(seg, SEG_CLASSES)
    if not known.all():
        raise ValueError(
            f"segmentation classes {sorted(set(np.unique(seg[~known]).tolist()))} are not in SEG_CLASSES "
            f"{SEG_CLASSES}; extend SEG_CLASSES (and retrain) when the scene gains a class"
        )
    return _CLASS_OF_SEG[seg]


def record_views(tasks: tuple[str, ...], seeds: range, image_size: int = 128, progress: bool = True) -> dict:
    """Expert recordings of `seeds` per procedure (random camera roll: non-protocol seeds) as the
    net's training data: frames (N, 3, H, W) uint8, classes (N, H, W) uint8, log-depth (N, H, W)
    float16, the instruction index (N,), the scope's insertion reading (N,) float32 mm."""
    from tqdm import tqdm

    from lerobot_env_endoscope.env import EndoscopeEnv

    from ..endomotion.rollouts import record

    if any(1000 <= s < 2000 for s in seeds):
        raise ValueError(
            f"seeds {seeds.start}..{seeds.stop - 1} overlap the evaluation protocol's 1000-1999; "
            "train the perception probe on other seeds"
        )
    out: dict[str, list] = {"image": [], "cls": [], "logdepth": [], "instr": [], "insertion": []}
    with tqdm(total=len(tasks) * len(seeds), desc="recording views", disable=not progress) as bar:
        for task in tasks:
            env = EndoscopeEnv(task, image_size=image_size)
            try:
                for seed in seeds:
                    rec = record(env, seed)
                    out["image"].append(torch.from_numpy(rec.frames).permute(0, 3, 1, 2).contiguous())
                    out["cls"].append(torch.from_numpy(seg_to_class(rec.seg)))
                    out["logdepth"].append(
                        torch.from_numpy(np.log(np.clip(rec.depth, *DEPTH_RANGE_MM))).half()
                    )
                    out["instr"].append(torch.full((len(rec),), instruction_index(rec.instruction)))
                    out["insertion"].append(torch.from_numpy(rec.states[:, 0].astype(np.float32)))
                    bar.update()
            finally:
                env.close()
    return {k: torch.cat(v) for k, v in out.items()}


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1), nn.GELU())


class PerceptionNet(nn.Module):
    """RGB frame (uint8) + instruction index -> per-pixel class logits and log-depth at the frame's size.

    reads_insertion: the net also reads the scope's insertion reading (mm), mixed with the
    instruction by a small MLP: the instructed target and its look-alike are told apart by their
    order along the lumen, which the depth reached shows and the frame does not (landmark_order)."""

    def __init__(self, image_size: int = 128, reads_insertion: bool = False) -> None:
        super().__init__()
        if image_size % 16:
            raise ValueError(f"the perception probe needs an image side divisible by 16, got {image_size}")
        self.image_size = image_size
        self.reads_insertion = reads_insertion
        self.stem = nn.Sequential(nn.Conv2d(3, 32, 4, 4), nn.GELU(), _conv(32, 48))  # 1/4
        self.down1 = nn.Sequential(_conv(48, 64, 2), _conv(64, 64))  # 1/8
        self.instruction = nn.Embedding(len(INSTRUCTIONS), 64)
        if reads_insertion:
            self.context = nn.Sequential(nn.Linear(64 + 1, 64), nn.GELU(), nn.Linear(64, 64))
        self.down2 = nn.Sequential(_conv(64, 96, 2), _conv(96, 96))  # 1/16: the view's layout
        self.up1 = _conv(96 + 64, 64)
        self.up2 = _conv(64 + 48, 32)
        self.head = nn.Conv2d(32, len(SEG_CLASSES) + 1, 1)

    def forward(self, image: Tensor, instr: Tensor, insertion: Tensor | None = None) -> tuple[Tensor, Tensor]:
        context = self.instruction(instr)
        if self.reads_insertion:
            if insertion is None:
                raise ValueError(
                    "this perception net reads the insertion reading: pass insertion (mm) per frame"
                )
            context = context + self.context(
                torch.cat([context, insertion.float()[:, None] / INSERTION_SCALE_MM], 1)
            )
        s4 = self.stem(image.float() / 255.0 - 0.5)
        s8 = self.down1(s4) + context[:, :, None, None]
        s16 = self.down2(s8)
        x = self.up1(torch.cat([F.interpolate(s16, size=s8.shape[-2:], mode="bilinear"), s8], 1))
        x = self.up2(torch.cat([F.interpolate(x, size=s4.shape[-2:], mode="bilinear"), s4], 1))
        out = F.interpolate(self.head(x), size=image.shape[-2:], mode="bilinear")
        return out[:, :-1], out[:, -1]

    def perceive(
        self, pixels: np.ndarray, description: str, insertion_mm: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """An env frame (H, W, 3 uint8), its instruction and the insertion reading (`agent_pos[0]`;
        needed by a net that `reads_insertion`, unread otherwise) -> (SEG_* classes, depth mm), as
        the env's `render_annotations` returns them."""
        if pixels.shape != (self.image_size, self.image_size, 3):
            raise ValueError(
                f"the perception probe reads {self.image_size} px RGB frames, got {pixels.shape}; "
                f"make the env at image_size={self.image_size}"
            )
        image = torch.from_numpy(np.ascontiguousarray(pixels)).permute(2, 0, 1)[None]
        with torch.inference_mode():
            insertion = None if insertion_mm is None else torch.tensor([float(insertion_mm)])
            logits, logdepth = self(image, torch.tensor([instruction_index(description)]), insertion)
        seg = _SEG_OF_CLASS[logits[0].argmax(0).numpy()]
        return seg, np.exp(logdepth[0].numpy()).astype(np.float32)


def _predictions(net: PerceptionNet, views: dict, batch: int = 128):
    """The net (in eval mode, no gradients; its mode restored after) over recorded views, in batches:
    yields (the batch's slice, class logits, log-depth)."""
    was = net.training
    net.eval()
    try:
        with torch.inference_mode():
            for s in range(0, len(views["image"]), batch):
                p = slice(s, s + batch)
                yield (p, *net(views["image"][p], views["instr"][p], views["insertion"][p]))
    finally:
        net.train(was)


def heldout_scores(net: PerceptionNet, views: dict) -> dict:
    """Per class the intersection over union of the predicted pixels (None where the class is absent
    from both), and the median |log depth error| (x 100: roughly a percentage) over every 7th pixel."""
    inter = np.zeros(len(SEG_CLASSES))
    union = np.zeros(len(SEG_CLASSES))
    errors = []
    for p, logits, logdepth in _predictions(net, views):
        pred, true = logits.argmax(1), views["cls"][p].long()
        for k in range(len(SEG_CLASSES)):
            inter[k] += ((pred == k) & (true == k)).sum().item()
            union[k] += ((pred == k) | (true == k)).sum().item()
        errors.append((logdepth - views["logdepth"][p].float()).abs().flatten()[::7])
    iou = {
        name: (round(float(inter[k] / union[k]), 3) if union[k] else None)
        for k, name in enumerate(CLASS_NAMES)
    }
    return {"iou": iou, "depth_log_error_median_x100": round(float(torch.cat(errors).median()) * 100, 1)}


def region_scores(pred: np.ndarray, true: np.ndarray) -> dict:
    """Region by region, as the annotator's detector reads them (`Detector.target_region` /
    `branch_region` on (N, H, W) class indices, predicted and rendered): per region the frames that
    show it, the share of those where it is found (recall), the frames where it is found and not
    shown, the share of found ones that are shown (precision), and where both, the median distance
    of the box centres (view units) and the frames with it above 0.2."""
    from ..endomotion.detect import Detector, DetectorNoise
    from ..endomotion.obb import view_offset

    if pred.shape != true.shape or pred.ndim != 3:
        raise ValueError(f"predicted {pred.shape} and rendered {true.shape} classes must both be (N, H, W)")
    det = Detector(true.shape[-1], np.random.default_rng(0), DetectorNoise.off())
    flat = np.ones(true.shape[1:], np.float32)  # the depth these regions' boxes do not use
    out = {}
    for name, region in (("target", det.target_region), ("branch", det.branch_region)):
        shown = found = both = 0
        dist = []
        for p, t in zip(pred, true, strict=True):
            a, b = region(_SEG_OF_CLASS[t], flat), region(_SEG_OF_CLASS[p], flat)
            shown += a is not None
            found += b is not None
            if a is not None and b is not None:
                both += 1
                dist.append(float(np.hypot(*np.subtract(view_offset(a.obb), view_offset(b.obb)))))
        if shown or found:
            out[name] = {
                "frames_shown": shown,
                "recall": round(both / shown, 3) if shown else None,
                "found_not_shown": found - both,
                "precision": round(both / found, 3) if found else None,
                "centre_error_median": round(float(np.median(dist)), 3) if dist else None,
                "centre_error_above_0.2": int(np.sum(np.asarray(dist) > 0.2)),
            }
    return out


def predict_classes(net: PerceptionNet, views: dict) -> np.ndarray:
    """The net's class indices (N, H, W) uint8 for recorded views."""
    return torch.cat([logits.argmax(1).byte() for _, logits, _ in _predictions(net, views)]).numpy()


RARE_CLASSES = tuple(
    CLASS_NAMES.index(c) for c in ("target", "distractor", "occluder", "branch")
)  # a few % of pixels


def soft_dice_loss(logits: Tensor, cls: Tensor) -> Tensor:
    """1 - soft Dice over the batch, averaged over RARE_CLASSES. Per-pixel cross-entropy alone is
    is ruled by the wall's pixels, which outnumber the target's by far: the rare classes get lost
    (docs/experiments.md has the numbers)."""
    p = logits.softmax(1)
    losses = []
    for k in RARE_CLASSES:
        y = (cls == k).float()
        losses.append(1.0 - (2.0 * (p[:, k] * y).sum() + 1.0) / (p[:, k].sum() + y.sum() + 1.0))
    return torch.stack(losses).mean()


def train_net(
    train: dict,
    heldout: dict,
    epochs: int = 4,
    batch_size: int = 32,
    lr: float = 2e-3,
    seed: int = 0,
    log=print,
    reads_insertion: bool = False,
) -> tuple[list[dict], PerceptionNet]:
    """Per-pixel cross-entropy + soft Dice on the classes, L1 on log-depth (AdamW, one-cycle); -> per epoch the
    held-out scores, and the trained net (eval mode; `reads_insertion` as PerceptionNet's)."""
    if len(train["image"]) < batch_size:
        raise ValueError(f"{len(train['image'])} training frames, fewer than one batch of {batch_size}")
    from .pixel_probe import one_cycle_epochs

    with torch.random.fork_rng():  # seeded initial weights, the caller's global RNG left as it was
        torch.manual_seed(seed)
        net = PerceptionNet(train["image"].shape[-1], reads_insertion)

    def loss_of(i: Tensor) -> Tensor:
        logits, logdepth = net(train["image"][i], train["instr"][i], train["insertion"][i])
        cls = train["cls"][i].long()
        return (
            F.cross_entropy(logits, cls)
            + soft_dice_loss(logits, cls)
            + (logdepth - train["logdepth"][i].float()).abs().mean()
        )

    curve = []
    for epoch, samples, seconds in one_cycle_epochs(
        net, len(train["image"]), loss_of, epochs, batch_size, lr, seed
    ):
        row = {
            "epoch": epoch,
            "samples": samples,
            "heldout": heldout_scores(net, heldout),
            "seconds": seconds,
        }
        curve.append(row)
        h = row["heldout"]
        log(
            f"epoch {epoch}: held-out IoU "
            + ", ".join(f"{k} {v}" for k, v in h["iou"].items() if v is not None)
            + f"; depth error {h['depth_log_error_median_x100']} %, {row['seconds']:.0f} s"
        )
    return curve, net.eval()


# Overlay colours per class (wall grey, target red, look-alike blue, debris yellow, branch green, none black).
PALETTE = np.array([[60, 60, 60], [255, 0, 0], [0, 0, 255], [255, 255, 0], [0, 255, 0], [0, 0, 0]], np.uint8)


def overlay(net: PerceptionNet, seed: int, path, at: tuple[float, ...] = (0.5, 0.7, 0.8, 0.9, 0.97)) -> None:
    """A picture of what the net sees: per procedure, frames of the expert episode `seed` (at the
    fractions `at` of it) over the rendered classes and the net's, written as PNG to `path`."""
    from pathlib import Path

    from PIL import Image

    rows = []
    for task in PROCEDURES:
        views = record_views((task,), range(seed, seed + 1), net.image_size, progress=False)
        idx = [min(int(len(views["image"]) * f), len(views["image"]) - 1) for f in at]
        views = {k: v[idx] for k, v in views.items()}
        frames = views["image"].permute(0, 2, 3, 1).numpy()
        rows.append(
            np.concatenate(
                [
                    np.concatenate([f, PALETTE[t], PALETTE[q]], 0)
                    for f, t, q in zip(frames, views["cls"].numpy(), predict_classes(net, views), strict=True)
                ],
                1,
            )
        )
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(rows, 0)).save(path)


def save_net(net: PerceptionNet, path) -> None:
    from pathlib import Path

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "format": PROBE_FORMAT,
            "image_size": net.image_size,
            "reads_insertion": net.reads_insertion,
            "state_dict": net.state_dict(),
        },
        path,
    )


def load_net(path) -> PerceptionNet:
    """A net saved by `save_net` (endowam-analyze perception_probe --save-net), in eval mode."""
    from .pixel_probe import read_saved_net

    blob = read_saved_net(
        path, PROBE_FORMAT, "perception probe", "endowam-analyze perception_probe --save-net"
    )
    net = PerceptionNet(
        blob["image_size"], bool(blob.get("reads_insertion", False))
    )  # older files: frame only
    net.load_state_dict(blob["state_dict"])
    return net.eval()


# What PerceivedRule's `true_renders` may take from the env instead of its eyes: its segmentation, its
# depth, or only its identity of the eyes' own target and look-alike blobs (name_blobs).
RENDERS = ("seg", "depth", "identity")


def name_blobs(seg: np.ndarray, true_seg: np.ndarray) -> np.ndarray:
    """The eyes' classes with each connected blob of their target pixels, and each of their
    look-alike pixels, named by the render: target where the render calls at least as many of its
    pixels target as look-alike, look-alike otherwise; a blob the render calls neither (a false
    detection) stays as it was. Shapes, positions and misses stay the eyes' own: what is left when
    only identity is solved."""
    from scipy import ndimage

    out = seg.copy()
    for cls in (SEG_TARGET, SEG_DISTRACTOR):  # a target touching a look-alike stays two blobs
        labels, n = ndimage.label(seg == cls)
        if n == 0:
            continue
        index = np.arange(1, n + 1)
        target = ndimage.sum(true_seg == SEG_TARGET, labels, index)
        lookalike = ndimage.sum(true_seg == SEG_DISTRACTOR, labels, index)
        # per blob (0 = background): the render's name, or 0 where it calls the blob neither
        named = np.concatenate(
            [
                [0],
                np.where(
                    target + lookalike == 0, 0, np.where(target >= lookalike, SEG_TARGET, SEG_DISTRACTOR)
                ),
            ]
        )[labels]
        out[named > 0] = named[named > 0]
    return out


class PerceivedRule:
    """The annotator + rule as a controller of one procedure (onpolicy.Act) that sees through `eyes`
    (PerceptionNet.perceive; the env's own renders give the privileged rule back exactly), executed
    as `n_bins` bins per axis like a policy's labels. The annotator's detector noise is off: the
    eyes' errors are the noise.

    true_renders: RENDERS the env's own render replaces the eyes' (a diagnostic: which of the two the
    episodes are lost on); the env must then be given with `attach(env)` (onpolicy.drive does)."""

    def __init__(
        self,
        eyes: Eyes,
        task: str,
        image_size: int,
        n_bins: int = LabelRule.n_bins,
        rule_options: dict | None = None,
        config: AnnotatorConfig | None = None,
        true_renders: tuple[str, ...] = (),
    ) -> None:
        unknown = sorted(set(true_renders) - set(RENDERS))
        if unknown:
            raise ValueError(f"true_renders {unknown}: choose from {list(RENDERS)}")
        if {"seg", "identity"} <= set(true_renders):
            raise ValueError(
                "true_renders 'seg' already holds the render's identity of every blob: drop 'identity'"
            )
        self.eyes, self.task, self.image_size, self.true_renders = eyes, task, image_size, tuple(true_renders)
        self.rule = LabelRule.for_task(task, n_bins, **(rule_options or {}))
        self.config = config or annotator_config("off")
        self.annotator: Annotator | None = None
        self.env = None

    def attach(self, env) -> None:
        """The env whose renders `true_renders` reads (its task must be this controller's)."""
        if env.task != self.task:
            raise ValueError(f"this controller drives {self.task}, the env is {env.task}")
        self.env = env

    def reset(self) -> None:
        if self.true_renders and self.env is None:
            raise RuntimeError(
                f"true_renders {list(self.true_renders)} reads the env's renders: attach(env) first"
            )
        self.annotator = Annotator(
            self.image_size, np.random.default_rng(0), self.config, **procedure_args(self.task)
        )

    def see(self, pixels: np.ndarray, description: str, insertion_mm: float) -> tuple[np.ndarray, np.ndarray]:
        seg, depth = self.eyes(pixels, description, insertion_mm)
        if self.true_renders:
            true_seg, true_depth = self.env.scene.render_annotations()
            seg = true_seg if "seg" in self.true_renders else seg
            seg = name_blobs(seg, true_seg) if "identity" in self.true_renders else seg
            depth = true_depth if "depth" in self.true_renders else depth
        return seg, depth

    def __call__(self, obs: dict, description: str) -> np.ndarray:
        if self.annotator is None:
            raise RuntimeError(
                "call reset() at the start of each episode (the annotator tracks across frames)"
            )
        seen = self.see(obs["pixels"], description, float(obs["agent_pos"][0]))
        cmd = annotated_command(self.annotator.update(*seen), obs, self.rule)
        return from_bins(to_bins(cmd, self.rule.n_bins), self.rule.n_bins)


def parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


__all__ = [
    "CLASS_NAMES",
    "DEPTH_RANGE_MM",
    "INSTRUCTIONS",
    "RENDERS",
    "SEG_CLASSES",
    "PerceivedRule",
    "PerceptionNet",
    "heldout_scores",
    "instruction_index",
    "load_net",
    "name_blobs",
    "overlay",
    "predict_classes",
    "region_scores",
    "record_views",
    "save_net",
    "seg_to_class",
    "train_net",
]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="endowam-analyze perception_probe",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--train-seeds",
        type=non_negative_int,
        nargs=2,
        metavar=("FIRST", "COUNT"),
        help="record and train on COUNT expert episodes per procedure from seed FIRST",
    )
    src.add_argument(
        "--load-net", type=Path, metavar="FILE", help="drive with a net saved by --save-net instead"
    )
    p.add_argument(
        "--heldout-seeds",
        type=non_negative_int,
        nargs=2,
        default=(5000, 4),
        metavar=("FIRST", "COUNT"),
        help="episodes per procedure scored after each epoch (default 5000 4)",
    )
    p.add_argument("--epochs", type=positive_int, default=6)
    p.add_argument("--seed", type=int, default=0, help="the net's initial weights and batch order")
    p.add_argument(
        "--insertion",
        action="store_true",
        help="the net also reads the scope's insertion reading (agent_pos[0]) beside the instruction: "
        "the target and its look-alike are told apart by their order along the lumen",
    )
    p.add_argument("--save-net", type=Path, default=None, metavar="FILE", help="keep the trained net here")
    p.add_argument(
        "--closed-loop-episodes",
        type=non_negative_int,
        default=0,
        help="drive this many development seeds per procedure with the learned annotator (needs --out)",
    )
    p.add_argument(
        "--closed-loop-seed", type=int, default=3000, help="first development seed of that (3000+)"
    )
    p.add_argument("--out", type=Path, help="write the result (args + per-epoch curve) as JSON here")
    p.add_argument(
        "--overlay",
        type=Path,
        default=None,
        metavar="PNG",
        help="also draw frames of the first held-out episode per procedure over the rendered and the "
        "predicted classes (rows: frame, render, net)",
    )
    p.add_argument(
        "--region-scores",
        action="store_true",
        help="score the net on the held-out seeds per procedure, region by region as the annotator's "
        "detector reads them (recall, precision, centre error of the target and branch boxes)",
    )
    p.add_argument(
        "--true-renders",
        nargs="+",
        default=[],
        choices=["seg", "depth", "identity"],
        help="drive with the env's own segmentation and/or depth in place of the net's (which of the two "
        "costs the episodes); identity: only which of the net's own target and look-alike blobs is "
        "the target, by the render",
    )
    add_rule_options(p)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    options = rule_options(p, args)
    if args.save_net is not None and args.save_net.exists():
        p.error(
            f"--save-net {args.save_net} exists; choose another file or remove it (nothing is overwritten)"
        )
    if args.load_net is not None and args.save_net is not None:
        p.error("--save-net keeps a net trained here; with --load-net there is none")
    if args.load_net is not None and args.insertion:
        p.error("--insertion is how a net is trained; a loaded net reads the insertion if it was trained to")
    if args.train_seeds is not None and args.train_seeds[1] < 1:
        p.error("--train-seeds: COUNT must be >= 1")
    if {"seg", "identity"} <= set(args.true_renders):
        p.error("--true-renders seg already holds the render's identity of every blob: drop identity")
    if args.closed_loop_episodes:
        from lerobot_endowam.analysis.onpolicy import check_dev_seeds

        if args.out is None:
            p.error("--closed-loop-episodes writes its report beside --out; give --out")
        try:
            check_dev_seeds(args.closed_loop_seed, args.closed_loop_episodes)
        except ValueError as e:
            p.error(str(e))
    elif args.load_net is not None and args.overlay is None and not args.region_scores:
        p.error(
            "--load-net only drives, draws or scores: give --closed-loop-episodes, --overlay or --region-scores"
        )
    if args.region_scores and args.out is None:
        p.error("--region-scores writes its scores into --out; give --out")
    import torch

    from lerobot_endowam.endomotion.labels import LabelRule
    from lerobot_env_endoscope.procedures import PROCEDURES

    torch.set_num_threads(2)
    result: dict = {"rule_options": options, "true_renders": args.true_renders}
    try:
        if args.load_net is not None:
            net = load_net(args.load_net)
            result["net"] = str(args.load_net)
            result["reads_insertion"] = net.reads_insertion
        else:
            first, count = args.train_seeds
            hfirst, hcount = args.heldout_seeds
            train = record_views(
                tuple(PROCEDURES), range(first, first + count), progress=not args.no_progress
            )
            heldout = record_views(
                tuple(PROCEDURES), range(hfirst, hfirst + hcount), progress=not args.no_progress
            )
            curve, net = train_net(
                train, heldout, args.epochs, seed=args.seed, reads_insertion=args.insertion
            )
            result.update(
                reads_insertion=args.insertion,
                train_seeds=[first, count],
                heldout_seeds=[hfirst, hcount],
                train_frames=len(train["image"]),
                heldout_frames=len(heldout["image"]),
                epochs=args.epochs,
                seed=args.seed,
                parameters=parameters(net),
                curve=curve,
            )
            del train, heldout
            if args.save_net is not None:
                save_net(net, args.save_net)
    except ValueError as e:
        p.error(str(e))
    if args.overlay is not None:
        overlay(net, args.heldout_seeds[0], args.overlay)
    if args.region_scores:
        hfirst, hcount = args.heldout_seeds
        result["region_scores"] = {"heldout_seeds": [hfirst, hcount]}
        for task in PROCEDURES:
            views = record_views((task,), range(hfirst, hfirst + hcount), net.image_size, progress=False)
            result["region_scores"][task] = region_scores(predict_classes(net, views), views["cls"].numpy())
            print(f"{task}: {result['region_scores'][task]}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    if args.closed_loop_episodes:
        from lerobot_endowam.analysis.onpolicy import drive, markdown, write

        true = f", the env's own {' + '.join(args.true_renders)}" if args.true_renders else ""
        name = f"learned annotator + rule ({args.out.name}{true})"
        rep = drive(
            lambda task: PerceivedRule(
                net.perceive,
                task,
                net.image_size,
                rule_options=options,
                true_renders=tuple(args.true_renders),
            ),
            name,
            LabelRule.n_bins,
            seed=args.closed_loop_seed,
            episodes=args.closed_loop_episodes,
            image_size=net.image_size,
            progress=not args.no_progress,
            rule_options=options,
        )
        write(rep, args.out.with_suffix(".onpolicy.json"))
        print(markdown(rep), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
