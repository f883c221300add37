"""Attention overlays (paper Fig. 5): where EndoWAM's action expert looks in H.

For each checkpoint (a row, e.g. "EndoWAM" and "w/o Grounding DiT") and each of a few frames of
ONE privileged-expert episode (the columns), the last action-expert layer's cross-attention to H,
averaged over heads and queries, restricted to the current frame's tokens (H also holds the
generated future latents, plus the state token when the expert has one; with `fine_tokens` the
current frame's fine tokens join it at the latent grid), renormalised to sum to 1, upsampled to the image and drawn as a heat overlay scaled to the panel's peak (each panel
notes its peak as a multiple of the uniform map's value, so diffuse and focused maps stay apart).

The policy batch is built as lerobot-eval's `rollout()` builds it: the vector env of the
registered `endoscope` config, `preprocess_observation`, the env's `task_description` as `task`,
then the checkpoint's own preprocessor. Writes `out_png` and, next to it, `out_png` with suffix
`.npz`: `labels`, `steps`, `images` (frames, H, W, 3) uint8, and per row i `maps_{i}`
(frames, h, w), each map summing to 1, and `mass_{i}` (frames,), the share of the attention that
fell on the current frame's tokens before renormalising.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..policies.loading import checkpoint_dir, load_saved_policy, saved_config
from .policy_speed import env_config

# Exact PNG geometry (pixels): every size is a whole number of inches at DPI, so savefig's
# pixel size is exactly LABEL_PX + cols * PANEL_PX by TITLE_PX + rows * PANEL_PX.
DPI = 100
PANEL_PX, LABEL_PX, TITLE_PX = 200, 200, 50
ALPHA, CMAP = 0.5, "jet"


def png_size(rows: int, cols: int) -> tuple[int, int]:
    """(width, height) in pixels of the overlay grid for rows checkpoints x cols frames."""
    return LABEL_PX + cols * PANEL_PX, TITLE_PX + rows * PANEL_PX


def load_endowam(path: str | Path, device: str = "cpu") -> tuple[Any, Any]:
    """(policy in eval mode, preprocessor) of a saved EndoWAM dir, on `device`."""
    d = checkpoint_dir(path)
    cfg = saved_config(d)
    if cfg.type != "endowam":
        raise ValueError(f"{d} holds a {cfg.type!r} policy; attention overlays need an EndoWAM checkpoint.")
    if not (d / "policy_preprocessor.json").is_file():
        raise FileNotFoundError(
            f"{d} has no policy_preprocessor.json: save the processors next to the weights "
            "(lerobot-train does; or make_pre_post_processors(cfg)[i].save_pretrained(dir))."
        )
    policy, pre, _ = load_saved_policy(d, device)
    return policy, pre


def expert_frames(task: str, seed: int, frames: int, image_size: int) -> list[dict]:
    """`frames` observations at evenly spaced steps (first to last) of one expert episode.

    Each item: {"step", "obs" (the vector env's batched observation), "task" (list[str])}. The
    last frame is the episode's end: after a success, the target centred in view."""
    from lerobot.envs.utils import NEW_ROLLOUT_OPTION

    from lerobot_env_endoscope.expert import Expert

    env_cfg = env_config(task, image_size)
    vec = env_cfg.create_envs(n_envs=1)[env_cfg.type][0]
    try:
        obs, _ = vec.reset(seed=[seed], options={NEW_ROLLOUT_OPTION: True})
        expert = Expert(vec.envs[0].unwrapped)
        episode = []
        for step in range(env_cfg.max_episode_steps):
            # The task string is read per step (as rollout() does); it is fixed within an episode.
            episode.append({"step": step, "obs": _copy(obs), "task": list(vec.call("task_description"))})
            obs, _, term, trunc, _ = vec.step(expert.act()[None])
            if term[0] or trunc[0]:
                break
    finally:
        vec.close()
    picks = np.linspace(0, len(episode) - 1, frames).round().astype(int)
    return [episode[i] for i in picks]


def _copy(obs: dict) -> dict:
    return {k: _copy(v) if isinstance(v, dict) else np.array(v, copy=True) for k, v in obs.items()}


def policy_batch(obs: dict, task: list[str], preprocessor: Any) -> dict:
    """lerobot-eval's observation path: preprocess_observation + task + the policy preprocessor."""
    from lerobot.envs.utils import preprocess_observation

    batch = preprocess_observation(obs)
    batch["task"] = task
    return preprocessor(batch)


def current_frame(policy: Any) -> int:
    """Index of the current camera frame in H's frames: EG conditions on [target crop, frame]."""
    return 1 if policy.config.variant == "eg" else 0


@torch.no_grad()
def attention_map(policy: Any, batch: dict) -> tuple[np.ndarray, float]:
    """(h, w) last-layer cross-attention on the current frame's tokens (sums to 1), and the
    share of the attention those tokens got before renormalising. With `fine_tokens` the map is at
    the latent grid (2h, 2w): each H token's weight spread evenly over the 4 cells it covers, plus
    the weight of each cell's fine token."""
    feats, state = policy.features(batch)  # the inference pass, fixed noise seed
    with policy.precision():  # bfloat16 H under use_amp: the expert runs as it does at inference
        _, maps = policy.model.action_expert.cross_attention(feats, state, policy.model.region_summary(feats))
    weights = maps[-1][0].mean(dim=(0, 1)).double()  # (N,): heads and queries averaged
    t, h, w = feats.grid
    i = current_frame(policy)
    amap = weights[i * h * w : (i + 1) * h * w].reshape(h, w)
    if policy.config.fine_tokens:
        lh, lw = feats.latent.shape[-2:]
        if lh % h or lw % w:
            raise ValueError(f"the latent grid {lh}x{lw} is not a whole multiple of H's token grid {h}x{w}")
        fine = weights[t * h * w : t * h * w + lh * lw].reshape(lh, lw)
        spread = amap.repeat_interleave(lh // h, 0).repeat_interleave(lw // w, 1) / ((lh // h) * (lw // w))
        amap = spread + fine
    mass = amap.sum()
    return (amap / mass).cpu().numpy(), float(mass)


def overlay(image: np.ndarray, amap: np.ndarray) -> np.ndarray:
    """Heat overlay: the map upsampled (bilinear) to the image, scaled to its peak, colormapped,
    alpha-blended onto the HxWx3 uint8 frame."""
    import matplotlib

    size = image.shape[:2]
    up = torch.nn.functional.interpolate(
        torch.from_numpy(amap).float()[None, None], size=size, mode="bilinear", align_corners=False
    )[0, 0].numpy()
    heat = matplotlib.colormaps[CMAP](up / max(float(up.max()), 1e-12))[..., :3]
    blend = (1.0 - ALPHA) * image.astype(np.float64) / 255.0 + ALPHA * heat
    return (blend.clip(0.0, 1.0) * 255).round().astype(np.uint8)


def draw_grid(
    out_png: Path, labels: list[str], steps: list[int], images: list[np.ndarray], maps: list[np.ndarray]
) -> None:
    """One row per checkpoint, one column per frame, at exactly png_size(rows, cols) pixels."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    rows, cols = len(labels), len(steps)
    width, height = png_size(rows, cols)
    fig = Figure(figsize=(width / DPI, height / DPI), dpi=DPI)  # no pyplot: no global backend state
    FigureCanvasAgg(fig)
    font = 12
    for c, step in enumerate(steps):
        x = (LABEL_PX + c * PANEL_PX) / width
        fig.text(
            x + PANEL_PX / width / 2,
            1 - TITLE_PX / height / 2,
            f"step {step}",
            ha="center",
            va="center",
            fontsize=font,
        )
    for r, label in enumerate(labels):
        y = 1 - (TITLE_PX + (r + 1) * PANEL_PX) / height
        fig.text(
            LABEL_PX / width / 2,
            y + PANEL_PX / height / 2,
            label,
            ha="center",
            va="center",
            fontsize=font,
            wrap=True,
        )
        for c in range(cols):
            ax = fig.add_axes(((LABEL_PX + c * PANEL_PX) / width, y, PANEL_PX / width, PANEL_PX / height))
            ax.imshow(overlay(images[c], maps[r][c]), interpolation="bilinear")
            ax.set_axis_off()
            # Colours are scaled to each panel's peak; this says how peaked it is (1x = uniform).
            peak = float(maps[r][c].max()) * maps[r][c].size
            ax.text(
                0.03,
                0.03,
                f"peak {peak:.1f}x",
                transform=ax.transAxes,
                fontsize=9,
                color="white",
                bbox={"facecolor": "black", "alpha": 0.5, "pad": 1.5, "linewidth": 0},
            )
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=DPI)


def attention_overlays(
    checkpoints: dict[str, str | Path],
    out_png: Path,
    task: str = "ureteroscopy",
    seed: int = 1000,
    frames: int = 3,
    image_size: int = 128,
) -> Path:
    """Fig. 5: write the overlay grid to out_png (and the raw maps to out_png.with_suffix('.npz'));
    returns out_png."""
    if not checkpoints:
        raise ValueError("attention_overlays needs at least one checkpoint ({label: pretrained_model dir}).")
    if frames < 1:
        raise ValueError(f"frames must be >= 1, got {frames}.")
    out_png = Path(out_png)
    if out_png.suffix.lower() != ".png":
        raise ValueError(f"out_png must end in .png, got {out_png}.")
    env_config(task, image_size)  # task and size checked before any model loads
    for d in checkpoints.values():
        checkpoint_dir(d)
    loaded = {label: load_endowam(d) for label, d in checkpoints.items()}
    for label, (policy, _) in loaded.items():
        if policy.config.image_size != image_size:
            raise ValueError(
                f"Checkpoint {label!r} takes {policy.config.image_size}x{policy.config.image_size} images; "
                f"got image_size={image_size}."
            )
    episode = expert_frames(task, seed, frames, image_size)
    labels, maps, masses = list(loaded), [], []
    for policy, pre in loaded.values():
        row = [attention_map(policy, policy_batch(f["obs"], f["task"], pre)) for f in episode]
        maps.append(np.stack([m for m, _ in row]))
        masses.append(np.array([s for _, s in row]))
    images = [f["obs"]["pixels"]["endoscope"][0] for f in episode]
    steps = [f["step"] for f in episode]
    draw_grid(out_png, labels, steps, images, maps)
    np.savez(
        out_png.with_suffix(".npz"),
        labels=np.array(labels),
        steps=np.array(steps),
        images=np.stack(images),
        **{f"maps_{i}": m for i, m in enumerate(maps)},
        **{f"mass_{i}": s for i, s in enumerate(masses)},
    )
    return out_png
