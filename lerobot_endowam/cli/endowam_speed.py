"""`endowam-speed`: parameters and control frequency of EndoWAM, in one run with LeRobot's diffusion policy.

    endowam-speed                          # small preset, 128x128, this machine's CPU
    endowam-speed --device cuda --preset cosmos-predict2.5-2b --dtype bfloat16   # on a GPU (random weights)

Three measurements on the same observation (one image + the task string, batch 1):
  single pass   EndoWAM's inference: one DiT pass up to block k + the action expert (what
                lerobot-eval runs per chunk).
  iterative     the same model used the way a video-first policy must be: --denoise-steps Euler
                steps of the full DiT to denoise the future latents, then a feature pass on them
                and the action expert (the paper's Cosmos-Policy comparison, Table 4).
  diffusion     LeRobot's diffusion policy with its defaults (100 DDPM steps, 2 observation steps)
                at the same image size, offline weights (--pretrained_backbone_weights None,
                use_group_norm True).
A chunk inference yields chunk_size actions, of which n_action_steps are executed: actions/s is
chunks/s x n_action_steps, the control rate the policy sustains. Weights are random (speed does not
depend on them). On a CPU one torch thread is used unless --threads says otherwise. Pass --json to
write the numbers.

    endowam-speed --train --dataset-root data/endomotion   # training samples/s, before vs after

--train measures training throughput instead (lerobot_endowam.benchmark.train_speed): full training
steps of the small preset on an EndoMotion dataset, the old data layout and thread settings against
the current ones, in alternating rounds of one run, and prints both and their ratio.

    endowam-speed --env [--sizes 128 224] [--env-steps 1000] [--tasks ...]   # the env's steps/s

--env measures the env alone (lerobot_endowam.benchmark.env_speed): steps per second of a full step
with its rendered frame and the time of a reset, per procedure and image size; no torch or LeRobot
is imported.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from lerobot_endowam.cli.args import image_size, positive_int

if TYPE_CHECKING:  # torch is imported where a measurement needs it: --env starts without it
    import torch

TASK = "Navigate the ureteroscope up the ureter into the renal pelvis and reach the kidney stone in the upper calyx."


def _features(image_size: int) -> tuple[dict, dict]:
    from lerobot.configs import FeatureType, PolicyFeature

    image = PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size))
    state = PolicyFeature(type=FeatureType.STATE, shape=(3,))
    action = PolicyFeature(type=FeatureType.ACTION, shape=(3,))
    return {"observation.images.endoscope": image, "observation.state": state}, {"action": action}


def _rate(fn: Callable[[], object], iters: int, warmup: int, device: str) -> float:
    """Calls per second of fn (after warmup; synchronised on CUDA)."""
    import torch

    for _ in range(warmup):
        fn()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return iters / (time.perf_counter() - t0)


def _params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def build_endowam(args: argparse.Namespace):
    import torch

    from lerobot_endowam.policies.endowam.configuration_endowam import EndoWAMConfig
    from lerobot_endowam.policies.endowam.modeling_endowam import EndoWAMPolicy

    inputs, outputs = _features(args.image_size)
    cfg = EndoWAMConfig(
        preset=args.preset,
        image_size=args.image_size,
        device=args.device,
        dtype=args.dtype,
        input_features=inputs,
        output_features=outputs,
        **({"text_encoder": "hashed"} if args.preset != "small" else {}),
    )
    with torch.device(args.device):  # build the weights where they run (the 2B preset: no 8 GB CPU detour)
        policy = EndoWAMPolicy(cfg)
    return policy.to(args.device).eval()


def endowam_rates(policy, args: argparse.Namespace) -> dict:
    import torch

    device = args.device
    obs = {
        "observation.images.endoscope": torch.rand(1, 3, args.image_size, args.image_size, device=device),
        "observation.state": torch.zeros(1, 3, device=device),
        "task": [TASK],
    }
    model, cfg = policy.model, policy.config
    wm = model.world_model

    def single() -> object:
        return policy.predict_action_chunk(obs)

    def iterative() -> object:
        cond, ctx, mask = policy.conditioning(obs)
        future = wm.denoise(cond, policy.n_generated, ctx, mask, steps=args.denoise_steps)
        return policy.actions(wm.features_at(cond, future, cond.new_zeros(1), ctx, mask))

    with torch.inference_mode():
        single_hz = _rate(single, args.iters, args.warmup, device)
        iter_hz = _rate(iterative, max(2, args.iters // args.denoise_steps), 1, device)
        blocks = wm.backbone.transformer.transformer_blocks
        work = {"single": _blocks_run(single, blocks), "iterative": _blocks_run(iterative, blocks)}
    # What runs at inference: world model (encoder has no weights in the small preset) + action expert.
    deploy = _params(policy) - (_params(model.grounding) if model.grounding is not None else 0)
    return {
        "params_total": _params(policy),
        "params_inference": deploy,
        "params_world_model": _params(wm),
        "params_action_expert": _params(model.action_expert),
        "feature_block": cfg.feature_block,
        "num_blocks": wm.backbone.num_blocks,
        "chunk_size": cfg.chunk_size,
        "n_action_steps": cfg.n_action_steps,
        "chunks_per_s": single_hz,
        "actions_per_s": single_hz * cfg.n_action_steps,
        "iterative_steps": args.denoise_steps,
        "iterative_chunks_per_s": iter_hz,
        "single_vs_iterative": single_hz / iter_hz,
        # The work behind that ratio, independent of the machine's load: transformer blocks per chunk.
        "blocks_single": work["single"],
        "blocks_iterative": work["iterative"],
    }


def _blocks_run(fn: Callable[[], object], blocks: torch.nn.ModuleList) -> int:
    """How many transformer blocks one call of `fn` runs (counted with forward hooks)."""
    count = [0]

    def hook(*_: object) -> None:
        count[0] += 1

    handles = [b.register_forward_hook(hook) for b in blocks]
    try:
        fn()
    finally:
        for h in handles:
            h.remove()
    return count[0]


def diffusion_rates(args: argparse.Namespace) -> dict:
    import torch
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    inputs, outputs = _features(args.image_size)
    crop = (84, 84) if args.image_size >= 84 else None  # the default crop, when it fits
    cfg = DiffusionConfig(
        input_features=inputs,
        output_features=outputs,
        device=args.device,
        pretrained_backbone_weights=None,
        use_group_norm=True,
        crop_shape=crop,
    )
    policy = DiffusionPolicy(cfg).to(args.device).eval()
    n = cfg.n_obs_steps
    batch = {
        "observation.images.endoscope": torch.rand(
            1, n, 3, args.image_size, args.image_size, device=args.device
        ),
        "observation.state": torch.zeros(1, n, 3, device=args.device),
    }
    with torch.inference_mode():
        hz = _rate(lambda: policy.predict_action_chunk(batch), args.diffusion_iters, 1, args.device)
    return {
        "params_total": _params(policy),
        "num_inference_steps": cfg.num_inference_steps or cfg.num_train_timesteps,
        "n_action_steps": cfg.n_action_steps,
        "chunks_per_s": hz,
        "actions_per_s": hz * cfg.n_action_steps,
    }


def run(args: argparse.Namespace) -> dict:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device_name = (
        torch.cuda.get_device_name(0)
        if args.device.startswith("cuda")
        else f"CPU, {torch.get_num_threads()} threads"
    )
    result = {
        "image_size": args.image_size,
        "device": device_name,
        "preset": args.preset,
        "dtype": args.dtype,
    }
    result["endowam"] = endowam_rates(build_endowam(args), args)
    if not args.skip_diffusion:
        result["diffusion"] = diffusion_rates(args)
        result["endowam_vs_diffusion"] = (
            result["endowam"]["chunks_per_s"] / result["diffusion"]["chunks_per_s"]
        )
    return result


def report(result: dict) -> str:
    e = result["endowam"]
    lines = [
        f"device: {result['device']}   image: {result['image_size']}x{result['image_size']}   "
        f"preset: {result['preset']} ({result['dtype']})",
        f"EndoWAM      params {e['params_total'] / 1e6:8.2f} M (inference path {e['params_inference'] / 1e6:.2f} M; "
        f"H = block {e['feature_block']} of {e['num_blocks']})",
        f"  single pass  {e['chunks_per_s']:8.1f} chunks/s  {e['actions_per_s']:8.1f} actions/s  "
        f"({e['chunk_size']} actions per chunk, {e['n_action_steps']} executed)",
        f"  iterative    {e['iterative_chunks_per_s']:8.2f} chunks/s  "
        f"({e['iterative_steps']} denoising steps + feature pass)",
        f"  single / iterative: {e['single_vs_iterative']:.1f}x",
    ]
    if "diffusion" in result:
        d = result["diffusion"]
        lines += [
            f"Diffusion    params {d['params_total'] / 1e6:8.2f} M   {d['chunks_per_s']:8.2f} chunks/s  "
            f"{d['actions_per_s']:8.1f} actions/s  ({d['num_inference_steps']} denoising steps)",
            f"EndoWAM / diffusion (chunks/s): {result['endowam_vs_diffusion']:.1f}x",
        ]
    return "\n".join(lines)


def env_speed(p: argparse.ArgumentParser, args: argparse.Namespace) -> dict:
    """The --env measurement: steps/s and reset ms per procedure and size, printed as a table."""
    from lerobot_endowam.benchmark.env_speed import bench
    from lerobot_env_endoscope.procedures import PROCEDURES

    tasks = args.tasks or list(PROCEDURES)
    unknown = [t for t in tasks if t not in PROCEDURES]
    if unknown:
        p.error(f"--tasks: unknown procedures {unknown}; choose from {list(PROCEDURES)}")
    rows, resets = {}, {}
    for size in args.sizes:
        for task in tasks:
            sps, reset_ms = bench(task, size, args.env_steps)
            rows[f"{task}@{size}"], resets[f"{task}@{size}"] = round(sps, 1), round(reset_ms, 1)
            print(f"{task + '@' + str(size):24s} {sps:8.1f} steps/s   reset {reset_ms:6.1f} ms")
    # On a shared CPU the load average says how far to trust the numbers.
    return {"steps_per_s": rows, "reset_ms": resets, "loadavg_1min": round(os.getloadavg()[0], 2)}


def main(argv: list[str] | None = None) -> int:
    # Nothing is ever downloaded here: every policy is built from a config or a local folder.
    # Set before LeRobot (and huggingface_hub) are imported below, so a stray Hub call fails at once.
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", default="small", choices=["small", "cosmos-predict2.5-2b"])
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    p.add_argument("--iters", type=int, default=60, help="timed single-pass inferences (others scale down)")
    p.add_argument(
        "--warmup", type=int, default=10, help="untimed calls (inference) or steps (--train) first"
    )
    p.add_argument(
        "--diffusion-iters", type=int, default=3, help="timed diffusion-policy inferences (slow on CPU)"
    )
    p.add_argument("--denoise-steps", type=int, default=10, help="Euler steps of the iterative baseline")
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads; 0 = torch's default. Batch-1 inference of small matrices gains little from more "
        "threads, and on a shared CPU contended threads are several times slower than one.",
    )
    p.add_argument("--skip-diffusion", action="store_true")
    train = p.add_argument_group("training throughput (--train)")
    train.add_argument("--train", action="store_true", help="measure training samples/s, before vs after")
    train.add_argument("--dataset-root", type=Path, help="an EndoMotion LeRobotDataset folder (128x128)")
    train.add_argument("--repo-id", default="local/endomotion", help="its repo id (only a name here)")
    train.add_argument("--batch-size", type=positive_int, default=16)
    train.add_argument(
        "--train-steps",
        type=positive_int,
        default=30,
        help="timed steps per round and set-up (after --warmup steps that drain the prefetch)",
    )
    train.add_argument("--rounds", type=positive_int, default=2, help="alternating rounds per set-up")
    train.add_argument(
        "--setups",
        nargs="+",
        default=None,
        help="set-ups of lerobot_endowam.benchmark.train_speed (before, after, compiled, fast_old, "
        "fast: the last two need a CPU with bfloat16 arithmetic); the ratio is the last over "
        "the first; default before after compiled, and fast_old fast on such a CPU",
    )
    env = p.add_argument_group("the env's own speed (--env)")
    env.add_argument(
        "--env", action="store_true", help="measure env steps/s (with the rendered frame) instead"
    )
    env.add_argument(
        "--sizes", type=image_size, nargs="+", default=[128, 224], help="image sizes (default 128 224)"
    )
    env.add_argument(
        "--env-steps", type=positive_int, default=1000, help="timed env steps per procedure and size"
    )
    env.add_argument("--tasks", nargs="+", default=None, metavar="TASK", help="procedures (default all)")
    p.add_argument("--json", default=None, help="also write the numbers to this file")
    args = p.parse_args(argv)
    if args.env and args.train:
        p.error("--env and --train measure different things: give one")
    if args.env:
        result = env_speed(p, args)
    elif args.train:
        from lerobot_endowam.benchmark import train_speed

        if args.dataset_root is None:
            p.error("--train needs --dataset-root (build one with endowam-build-dataset)")
        if not (args.dataset_root / "meta" / "info.json").is_file():
            p.error(f"--dataset-root {args.dataset_root} is not a LeRobotDataset (no meta/info.json)")
        args.setups = args.setups or list(train_speed.default_setups())
        unknown = [n for n in args.setups if n not in train_speed.SETUPS]
        if unknown or len(set(args.setups)) != len(args.setups):
            p.error(f"--setups: each of {sorted(train_speed.SETUPS)} at most once; got {args.setups}")
        result = train_speed.measure(
            args.dataset_root,
            args.repo_id,
            batch_size=args.batch_size,
            setups=tuple(train_speed.SETUPS[n] for n in args.setups),
            steps=args.train_steps,
            warmup=args.warmup,
            rounds=args.rounds,
        )
        print(train_speed.report(result))
    else:
        result = run(args)
        print(report(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
