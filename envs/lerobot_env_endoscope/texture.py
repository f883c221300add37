"""Procedural mucosa texture of the lumen wall: band-limited noise and a vessel network."""

from __future__ import annotations

import numpy as np

from .procedures import Appearance

TEX_SIZE = 128  # side of the square mucosa texture, in texels


def _value_noise(rng: np.random.Generator, n: int, cells: int) -> np.ndarray:
    """Smooth, tileable noise in about [-1, 1] on an n x n grid, with features ~n/cells wide.

    White noise low-passed in the Fourier domain: periodic, so the texture tiles seamlessly.
    """
    f = np.fft.fftfreq(n)[:, None] ** 2 + np.fft.fftfreq(n)[None, :] ** 2
    cutoff = cells / n  # cycles per pixel
    spectrum = np.fft.fft2(rng.normal(size=(n, n))) * np.exp(-f / (2.0 * cutoff**2))
    out = np.real(np.fft.ifft2(spectrum))
    return out / (np.abs(out).max() + 1e-9)


def mucosa_texture(app: Appearance, rng: np.random.Generator) -> np.ndarray:
    """Procedural mucosa: mottled base colour, fine folds and a vessel network (HxWx3 uint8)."""
    n = TEX_SIZE
    base = np.array([rng.uniform(*c) for c in app.mucosa_rgb])
    if app.texture_kind == "striped":  # texture shift: longitudinal folds with strong contrast
        xx = np.mgrid[0:n, 0:n][1] / n
        shade = 0.72 + 0.28 * np.sign(np.sin(2 * np.pi * 6 * xx + 1.5 * _value_noise(rng, n, 4)))
        img = base[None, None, :] * shade[..., None]
        img[..., 2] = np.clip(img[..., 2] * 1.35, 0, 1)
    else:
        mott = 0.10 * _value_noise(rng, n, 8) + 0.05 * _value_noise(rng, n, 32)
        img = base[None, None, :] * (1.0 + mott)[..., None]
        # Vessels: thin ridges where two smooth noise fields cross zero.
        v1, v2 = _value_noise(rng, n, 6), _value_noise(rng, n, 12)
        ridge = np.clip(1.0 - np.abs(v1) / 0.05, 0, 1) + 0.6 * np.clip(1.0 - np.abs(v2) / 0.04, 0, 1)
        mask = np.clip(ridge, 0, 1)[..., None] * 0.55
        img = img * (1 - mask) + np.array(app.vessel_rgb) * mask
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


__all__ = ["TEX_SIZE", "mucosa_texture"]
