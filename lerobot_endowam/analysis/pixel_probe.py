"""Can the labels be read off the pixels at all? A plain CNN on the current frame (+ state and
procedure) trained on a training build and scored on a held-out build, per phase.

`localization_probe` asks how well the labels follow from the annotated box; this asks the
question a one-frame policy faces: from the image. Its two knobs separate the causes of a policy's
low accuracy in the final approach:

- `lowpass_luma`: the CNN sees only what the small preset's block-DCT latents keep (luma DCT
  diagonals u + v < lowpass_luma, chroma u + v < 2; 4 is the encoder's own 16 channels). Its gap
  to the full-resolution CNN is what the encoder throws away before any transformer sees a frame.
- `trajectories`: train on the first N expert trajectories per procedure (all their rolls). How
  the held-out accuracy grows with N says whether more recorded approaches would help.
- `history`: the CNN also sees frame t - history (the episode's first frame where there is none),
  as extra input channels. Its gain says how much a few past frames, which a video world model can
  condition on, tell about the annotator's state (its region choice, the approach's progress).

The CNN (about 1.7 M parameters, 4 x 4 patchify, four 3 x 3 convolutions to an 8 x 8 grid at
128 px, an MLP head with the state and a procedure one-hot) sees each frame as it is stored (the
rolls are the build's augmentation). Trained, it can also drive the env (`ProbeDriver`, the
command's `--closed-loop-episodes`): whether a frame classifier of a given offline accuracy
navigates at all, reported like a policy's rollouts (analysis/onpolicy.py).

    endowam-analyze pixel_probe --train outputs/recipe_clean/endomotion --heldout outputs/recipe_clean/heldout \
        [--lowpass-luma 4] [--trajectories 10] [--history 3] [--epochs 8] [--stride 3] \
        [--out results/analysis/pixel_probe/NAME.json]

`--closed-loop-episodes N` lets the trained CNN drive N development seeds per procedure (from
`--closed-loop-seed`, 3000) and reports them as `endowam-analyze onpolicy` does (into <out> with
.onpolicy.json / .onpolicy.md). `--save-net F` keeps the trained CNN, which
`endowam-build-dataset --driver-policy F` can roll out for DAgger (scripts/analysis/dagger_pixel_probe.sh).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from lerobot_endowam.cli.args import non_negative_int, positive_int
from lerobot_endowam.endomotion import schema
from lerobot_env_endoscope.env import PHASES


def first_trajectories(procedure: np.ndarray, seed: np.ndarray, n: int) -> np.ndarray:
    """Mask of the frames of the first `n` source seeds of each procedure (every roll of them)."""
    keep = np.zeros(len(procedure), dtype=bool)
    for p in np.unique(procedure):
        seeds = np.unique(seed[procedure == p])
        if len(seeds) < n:
            raise ValueError(
                f"--trajectories {n}: procedure index {int(p)} has only {len(seeds)} trajectories "
                "in this build; ask for at most that many"
            )
        keep |= (procedure == p) & np.isin(seed, seeds[:n])
    return keep


def load_frames(
    root,
    stride: int = 1,
    trajectories: int | None = None,
    lowpass_luma: int | None = None,
    progress: bool = True,
    history: int = 0,
) -> dict[str, Tensor]:
    """Every `stride`-th frame of an EndoMotion build (of its first `trajectories` per procedure), as
    uint8 images (optionally through the block-DCT low-pass; with `history`, frame t - history of the
    same episode stacked behind it) with their labels, state and phase."""
    if history < 0:
        raise ValueError(f"history must be >= 0 frames, got {history}")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    from lerobot_endowam.policies.endowam.world_model.encoders import block_dct_lowpass, dct_kept

    kept = None if lowpass_luma is None else dct_kept(lowpass_luma, 2)
    ds = LeRobotDataset("local/pixel_probe", root=root)
    idx = np.arange(0, ds.num_frames, stride)
    if trajectories is not None:
        cols = ds.hf_dataset.select_columns([schema.PROCEDURE, schema.SOURCE_SEED]).with_format("numpy")[:]
        keep = first_trajectories(
            np.asarray(cols[schema.PROCEDURE]).ravel(),
            np.asarray(cols[schema.SOURCE_SEED]).ravel(),
            trajectories,
        )
        idx = idx[keep[idx]]
    if not idx.size:
        raise ValueError(f"{root}: no frames selected (stride {stride}, trajectories {trajectories})")

    def picture(item) -> Tensor:
        image = item[schema.IMAGE][None]
        image = block_dct_lowpass(image, kept) if kept is not None else image
        return (image[0] * 255.0).round().to(torch.uint8)

    recent: dict[int, Tensor] = {}  # the pictures of the last `history` indices: a past frame decodes once
    out: dict[str, list] = {k: [] for k in ("image", "state", "bins", "valid", "phase", "proc")}
    for i in tqdm(idx.tolist(), desc=f"frames of {root}", disable=not progress, mininterval=5):
        item = ds[i]  # one item: its image and its labels cannot come apart
        image = picture(item)
        if history:
            j = i - min(history, int(item["frame_index"]))  # frame_index counts within the episode
            past = recent[j] if j in recent else picture(ds[j])
            recent = {k: v for k, v in recent.items() if k > i - history} | {i: image}
            image = torch.cat([image, past])
        out["image"].append(image)
        out["state"].append(item[schema.STATE].float())
        out["bins"].append(item[schema.ACTION_BINS].long())
        out["valid"].append(item[schema.ACTION_VALID].float())
        out["phase"].append(item[schema.PHASE].long().reshape(()))
        out["proc"].append(item[schema.PROCEDURE].long().reshape(()))
    return {k: torch.stack(v) for k, v in out.items()}


class PixelProbeNet(nn.Module):
    """Frame (uint8) + state + procedure -> (B, 3, n_bins) logits."""

    def __init__(
        self, image_size: int, state_mean: Tensor, state_std: Tensor, n_bins: int, in_channels: int = 3
    ) -> None:
        super().__init__()
        if image_size % 16:
            raise ValueError(f"the pixel probe needs an image side divisible by 16, got {image_size}")
        self.n_bins, self.image_size = n_bins, image_size
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, 32, 4, 4),
            nn.GELU(),
            nn.Conv2d(32, 48, 3, 1, 1),
            nn.GELU(),
            nn.Conv2d(48, 64, 3, 2, 1),
            nn.GELU(),
            nn.Conv2d(64, 64, 3, 1, 1),
            nn.GELU(),
            nn.Conv2d(64, 96, 3, 2, 1),
            nn.GELU(),
        )
        cells = (image_size // 16) ** 2
        self.head = nn.Sequential(nn.Linear(96 * cells + 3 + 3, 256), nn.GELU(), nn.Linear(256, 3 * n_bins))
        self.register_buffer("state_mean", state_mean)
        self.register_buffer("state_std", state_std)

    def forward(self, image: Tensor, state: Tensor, proc: Tensor) -> Tensor:
        h = self.conv(image.float() / 255.0 - 0.5).flatten(1)
        s = (state - self.state_mean) / self.state_std
        return self.head(torch.cat([h, s, F.one_hot(proc, 3).float()], 1)).view(-1, 3, self.n_bins)


def accuracy_by_phase(net: PixelProbeNet, frames: dict[str, Tensor], limit: int | None = None) -> dict:
    """Per-axis accuracy of the argmax bins on (the first `limit` of) `frames`: all and per phase."""
    n = len(frames["bins"]) if limit is None else min(limit, len(frames["bins"]))
    was = net.training
    net.eval()
    with torch.inference_mode():
        parts = [slice(s, min(s + 256, n)) for s in range(0, n, 256)]
        pred = torch.cat(
            [net(frames["image"][p], frames["state"][p], frames["proc"][p]).argmax(-1) for p in parts]
        )
    net.train(was)
    hit, valid, phase = (pred == frames["bins"][:n]).float(), frames["valid"][:n], frames["phase"][:n]

    def acc(sel):
        v = valid[sel]
        return (
            None
            if v.sum() == 0
            else [round(float(x), 3) for x in (hit[sel] * v).sum(0) / v.sum(0).clamp_min(1)]
        )

    return {"all": acc(slice(None)), **{name: acc(phase == p) for p, name in enumerate(PHASES)}}


def one_cycle_epochs(net: nn.Module, n: int, loss_of, epochs: int, batch_size: int, lr: float, seed: int):
    """Train `net` on `n` in-memory samples: AdamW (weight decay 1e-4), a one-cycle schedule, seeded
    shuffles, `loss_of(indices)` the batch's loss. Yields (epoch, samples seen, seconds) after each epoch."""
    per_epoch = n // batch_size
    opt = torch.optim.AdamW(net.parameters(), lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=epochs * per_epoch, pct_start=0.1)
    g = torch.Generator().manual_seed(seed)
    for epoch in range(1, epochs + 1):
        t0 = time.perf_counter()
        perm = torch.randperm(n, generator=g)
        for s in range(per_epoch):
            loss = loss_of(perm[s * batch_size : (s + 1) * batch_size])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
        yield epoch, epoch * per_epoch * batch_size, round(time.perf_counter() - t0, 1)


def train_probe(
    train: dict[str, Tensor],
    heldout: dict[str, Tensor],
    n_bins: int,
    epochs: int = 8,
    batch_size: int = 64,
    lr: float = 1e-3,
    seed: int = 0,
    fit_frames: int = 6000,
    log=print,
) -> tuple[list[dict], PixelProbeNet]:
    """Train the CNN (AdamW, one-cycle schedule); -> per epoch the held-out accuracy and the fit on
    the first `fit_frames` training frames, and the trained net (in eval mode)."""
    if len(train["bins"]) < batch_size:
        raise ValueError(f"{len(train['bins'])} training frames, fewer than one batch of {batch_size}")
    if int(train["bins"].max()) >= n_bins or int(heldout["bins"].max()) >= n_bins:
        raise ValueError(
            f"labels reach bin {int(max(train['bins'].max(), heldout['bins'].max()))}, "
            f"outside the builds' {n_bins} bins"
        )
    state = train["state"]
    with torch.random.fork_rng():  # seeded initial weights, the caller's global RNG left as it was
        torch.manual_seed(seed)
        net = PixelProbeNet(
            train["image"].shape[-1], state.mean(0), state.std(0) + 1e-6, n_bins, train["image"].shape[1]
        )

    def loss_of(i: Tensor) -> Tensor:
        logits = net(train["image"][i], train["state"][i], train["proc"][i])
        ce = F.cross_entropy(logits.flatten(0, 1), train["bins"][i].flatten(), reduction="none").view(-1, 3)
        m = train["valid"][i]
        return (ce * m).sum() / m.sum().clamp_min(1.0)

    curve = []
    for epoch, samples, seconds in one_cycle_epochs(
        net, len(train["bins"]), loss_of, epochs, batch_size, lr, seed
    ):
        row = {
            "epoch": epoch,
            "samples": samples,
            "heldout": accuracy_by_phase(net, heldout),
            "train_fit": accuracy_by_phase(net, train, fit_frames),
            "seconds": seconds,
        }
        curve.append(row)
        log(
            f"epoch {epoch}: held-out {_fmt(row['heldout']['all'])}, localization {_fmt(row['heldout']['localization'])}"
            f" (fit {_fmt(row['train_fit']['localization'])}), {row['seconds']:.0f} s"
        )
    return curve, net.eval()


PROBE_FORMAT = (
    "endowam-pixel-probe/1"  # the saved file's layout tag (save_probe / load_probe); saved files carry it
)


def save_probe(net: PixelProbeNet, path) -> None:
    """The trained CNN as one file (weights + the sizes that rebuild it), e.g. a DAgger driver."""
    from pathlib import Path

    spec = {
        "format": PROBE_FORMAT,
        "image_size": net.image_size,
        "n_bins": net.n_bins,
        "in_channels": net.conv[0].in_channels,
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    torch.save({**spec, "state_dict": net.state_dict()}, path)


def read_saved_net(path, layout: str, what: str, writer: str) -> dict:
    """The dict a probe's save function wrote (`layout` its "format" tag), or a ValueError that names
    `what` it should have been and the `writer` command that makes one."""
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file gets the same advice
        raise ValueError(
            f"{path} is not a saved {what} ({type(e).__name__}: {e}); write one with {writer}"
        ) from None
    if not isinstance(blob, dict) or blob.get("format") != layout:
        found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise ValueError(
            f"{path} is not a saved {what} of layout {layout} (found {found!r}); write one with {writer}"
        )
    return blob


def load_probe(path) -> PixelProbeNet:
    """A CNN saved by `save_probe` (endowam-analyze pixel_probe --save-net), in eval mode."""
    blob = read_saved_net(path, PROBE_FORMAT, "pixel probe", "endowam-analyze pixel_probe --save-net")
    sd = blob["state_dict"]
    net = PixelProbeNet(
        blob["image_size"], sd["state_mean"], sd["state_std"], blob["n_bins"], blob["in_channels"]
    )
    net.load_state_dict(sd)
    return net.eval()


def require_current_frame(net: PixelProbeNet) -> None:
    """Only a probe of the current frame can drive the env (a past frame is not what it is handed)."""
    if net.conv[0].in_channels != 3:
        raise ValueError(
            f"this probe reads {net.conv[0].in_channels} channels (trained with history); "
            "only a current-frame probe (history 0) can drive the env"
        )


class ProbeDriver:
    """A trained probe as the controller of one procedure (onpolicy.Act, rollouts.Driver): the env's
    frame, state and procedure -> its argmax bins' centres. The procedure is fixed here because the
    env hands a controller only its language instruction. Only for the current frame (a probe
    trained with `history` refused)."""

    def __init__(self, net: PixelProbeNet, task: str) -> None:
        from lerobot_env_endoscope.procedures import PROCEDURES

        require_current_frame(net)
        if task not in PROCEDURES:
            raise ValueError(f"the probe knows the procedures {PROCEDURES}, got {task!r}")
        self.net, self.proc = net.eval(), torch.tensor([PROCEDURES.index(task)])

    def reset(self) -> None:
        """Nothing to clear: each command reads only the current frame."""

    def __call__(self, obs: dict, task: str) -> np.ndarray:
        from lerobot_env_endoscope.steering import from_bins

        if obs["pixels"].shape[:2] != (self.net.image_size,) * 2:
            raise ValueError(
                f"the env renders {obs['pixels'].shape[:2]} frames, the probe was trained on "
                f"{self.net.image_size} px; make the env at image_size={self.net.image_size}"
            )
        image = torch.from_numpy(np.ascontiguousarray(obs["pixels"])).permute(2, 0, 1)[
            None
        ]  # HWC uint8 -> 1CHW
        state = torch.from_numpy(np.asarray(obs["agent_pos"], dtype=np.float32))[None]
        with torch.inference_mode():
            bins = self.net(image, state, self.proc).argmax(-1)[0].numpy()
        return from_bins(bins, self.net.n_bins)


def probe_driver(path, task: str) -> ProbeDriver:
    """The `ProbeDriver` of procedure `task` from the probe saved at `path`: a module-level factory,
    so that a DAgger build's worker processes can receive it (endomotion.dagger.DriverSpec)."""
    return ProbeDriver(load_probe(path), task)


def is_probe_file(path) -> bool:
    """A driver given as one file is a saved pixel probe; a folder is a LeRobot pretrained_model."""
    from pathlib import Path

    return Path(path).is_file()


def _fmt(v) -> str:
    return "-" if v is None else " / ".join(f"{x:.2f}" for x in v)


def print_table(result: dict) -> None:
    last = result["curve"][-1]
    print(
        f"pixel probe after {last['epoch']} epochs ({last['samples']} samples), insertion / roll / bending:"
    )
    print("| frames | all | entrance | traversal | localization |")
    print("|---|---|---|---|---|")
    for key, name in (("heldout", "held-out build"), ("train_fit", "its training frames (fit)")):
        print(f"| {name} | " + " | ".join(_fmt(last[key][k]) for k in ("all", *PHASES)) + " |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="endowam-analyze pixel_probe",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--train", type=Path, required=True, help="the training EndoMotion build")
    p.add_argument(
        "--heldout", type=Path, required=True, help="the held-out EndoMotion build (every frame is scored)"
    )
    p.add_argument("--stride", type=positive_int, default=3, help="use every n-th training frame")
    p.add_argument(
        "--trajectories",
        type=positive_int,
        default=None,
        help="train on the first N trajectories per procedure (default: all)",
    )
    p.add_argument(
        "--lowpass-luma",
        type=int,
        default=None,
        choices=range(1, 16),
        metavar="{1..15}",
        help="keep only luma DCT diagonals u+v < this (chroma u+v < 2), 4 = the small preset's encoder",
    )
    p.add_argument(
        "--history",
        type=non_negative_int,
        default=0,
        help="also show the CNN frame t - HISTORY of the same episode (default 0: the current frame only)",
    )
    p.add_argument("--epochs", type=positive_int, default=8)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="also write the result (args + per-epoch curve) as JSON here")
    p.add_argument(
        "--closed-loop-episodes",
        type=non_negative_int,
        default=0,
        help="after training, drive this many development seeds per procedure with the CNN (needs --out)",
    )
    p.add_argument(
        "--closed-loop-seed", type=int, default=3000, help="first development seed of that (3000+)"
    )
    p.add_argument(
        "--save-net",
        type=Path,
        default=None,
        metavar="FILE",
        help="save the trained CNN here (a DAgger driver for endowam-build-dataset --driver-policy)",
    )
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.save_net is not None and args.save_net.exists():
        p.error(
            f"--save-net {args.save_net} exists; choose another file or remove it (nothing is overwritten)"
        )
    if args.closed_loop_episodes:
        from lerobot_endowam.analysis.onpolicy import check_dev_seeds

        if args.out is None:
            p.error("--closed-loop-episodes writes its report beside --out; give --out")
        if args.history:
            p.error("--closed-loop-episodes: only a current-frame CNN (--history 0) can drive the env")
        if args.lowpass_luma is not None:
            p.error("--closed-loop-episodes: the env's frames are not low-passed; drop --lowpass-luma")
        try:
            check_dev_seeds(args.closed_loop_seed, args.closed_loop_episodes)
        except ValueError as e:
            p.error(str(e))
    for name in ("train", "heldout"):
        if not (getattr(args, name) / "meta" / "info.json").is_file():
            p.error(f"--{name} {getattr(args, name)} is not a LeRobotDataset (no meta/info.json)")
    from lerobot_endowam.benchmark.learning_curve import dataset_bins

    bins = {name: dataset_bins(getattr(args, name)) for name in ("train", "heldout")}
    if bins["train"] != bins["heldout"]:
        p.error(
            f"the builds were labelled with different bins per axis: --train {bins['train']}, "
            f"--heldout {bins['heldout']}; rebuild one with --bins to match"
        )
    try:
        train = load_frames(
            args.train, args.stride, args.trajectories, args.lowpass_luma, not args.no_progress, args.history
        )
        heldout = load_frames(args.heldout, 1, None, args.lowpass_luma, not args.no_progress, args.history)
        curve, net = train_probe(train, heldout, bins["train"], args.epochs, seed=args.seed)
    except ValueError as e:
        p.error(str(e))
    result = {
        "train": str(args.train),
        "heldout": str(args.heldout),
        "stride": args.stride,
        "trajectories": args.trajectories,
        "lowpass_luma": args.lowpass_luma,
        "history": args.history,
        "n_bins": bins["train"],
        "train_frames": len(train["bins"]),
        "heldout_frames": len(heldout["bins"]),
        "curve": curve,
    }
    print_table(result)
    if args.save_net is not None:
        save_probe(net, args.save_net)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    if args.closed_loop_episodes:
        side = int(train["image"].shape[-1])
        del train, heldout  # the frames (gigabytes at full size) are not needed to drive
        from lerobot_endowam.analysis.onpolicy import drive, markdown, write

        rep = drive(
            lambda task: ProbeDriver(net, task),
            f"pixel probe ({args.out.name})",
            bins["train"],
            seed=args.closed_loop_seed,
            episodes=args.closed_loop_episodes,
            image_size=side,
            progress=not args.no_progress,
        )
        write(rep, args.out.with_suffix(".onpolicy.json"))
        print(markdown(rep), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
