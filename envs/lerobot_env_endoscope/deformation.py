"""Tissue deformation: peristalsis (a travelling radius wave) and breathing (the organ sways).

One function of (arc length along the path, time) used by both the renderer (it moves the mesh
vertices and the landmarks) and the contact check, so what is seen is where the wall is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .procedures import ProcedureSpec


@dataclass(frozen=True)
class Deformation:
    peri_amp: float  # fraction of the radius
    peri_wavelength: float  # mm
    peri_period: float  # s
    peri_phase: float
    breath_amp: float  # mm
    breath_period: float  # s
    breath_phase: float
    breath_dir: tuple[float, float, float]
    onset_s: float  # arc length where the organ starts moving (after the entrance)

    @classmethod
    def sample(cls, spec: ProcedureSpec, rng: np.random.Generator, onset_s: float) -> "Deformation":
        d = rng.normal(size=3)
        d[0] *= 0.3  # mostly lateral
        d /= np.linalg.norm(d)
        u = lambda r: float(rng.uniform(*r))  # noqa: E731
        return cls(
            u(spec.peristalsis_amplitude),
            u(spec.peristalsis_wavelength),
            u(spec.peristalsis_period),
            float(rng.uniform(0, 2 * np.pi)),
            u(spec.breathing_amplitude),
            u(spec.breathing_period),
            float(rng.uniform(0, 2 * np.pi)),
            tuple(float(x) for x in d),
            onset_s,
        )

    def still(self, path_s: np.ndarray) -> np.ndarray:
        """True where the wall never moves: up to the onset both peristalsis and breathing are 0."""
        return np.asarray(path_s) <= self.onset_s

    def max_displacement(self, radius: np.ndarray | float) -> np.ndarray | float:
        """Upper bound (mm) on how far a wall point of rest radius `radius` ever moves: the radius
        wave scales it by at most 1 +- peri_amp, breathing shifts it by at most breath_amp."""
        return abs(self.peri_amp) * np.asarray(radius) + abs(self.breath_amp)

    def _weight(self, path_s: np.ndarray) -> np.ndarray:
        # np.minimum/np.maximum: the same values as np.clip at a fraction of its call overhead.
        x = np.minimum(np.maximum((np.asarray(path_s) - self.onset_s) / 25.0, 0.0), 1.0)
        return x * x * (3.0 - 2.0 * x)

    def radius_scale(self, path_s: np.ndarray, t: float) -> np.ndarray:
        wave = np.sin(
            2 * np.pi * (np.asarray(path_s) / self.peri_wavelength - t / self.peri_period) + self.peri_phase
        )
        return 1.0 + self.peri_amp * wave * self._weight(path_s)

    def offset(self, path_s: np.ndarray, t: float) -> np.ndarray:
        """Breathing displacement (mm) of the wall at arc length path_s: the organ moves more the
        deeper it lies (0 at the entrance, full 60 mm past it), so the lumen ahead of the tip
        sways while the shaft is carried by the tissue around it."""
        return self.offset_along(path_s, t)[..., None] * np.asarray(self.breath_dir)

    def offset_along(self, path_s: np.ndarray, t: float) -> np.ndarray:
        """The breathing displacement as a signed length along `breath_dir` (mm)."""
        amp = self.breath_amp * np.sin(2 * np.pi * t / self.breath_period + self.breath_phase)
        w = np.minimum(np.maximum((np.asarray(path_s, dtype=float) - self.onset_s) / 60.0, 0.0), 1.0)
        return amp * w
