"""Procedural lumens: centrelines, radius profiles, side branches, targets and look-alikes.

A lumen is a set of tubes (the main lumen plus side branches such as calyces or a duodenal
diverticulum). Each tube is a sampled centreline with a parallel-transport frame and a radius
profile whose ends close as domes, so the same radius function describes both what is drawn and
where the wall is (the contact check in `Lumen.wall_penetration` uses it directly: MuJoCo does
not collide with the inside of a mesh).

Everything random comes from the `numpy.random.Generator` passed in, so a seed fixes a lumen.
Lengths are millimetres.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from .procedures import (
    ANTERIOR,
    CALYX_AZIMUTH_JITTER_DEG,
    MEDIAL,
    PAPILLA_AZIMUTH_JITTER_DEG,
    TARGET_CHOICES,
    ProcedureSpec,
)


def _u(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1]))


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def parallel_transport(points: np.ndarray, n0: np.ndarray | None = None) -> tuple[np.ndarray, ...]:
    """Tangent and two normals along a polyline, twisting as little as possible."""
    t = np.gradient(points, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    n = np.zeros_like(t)
    if n0 is None:
        a = np.array([0.0, 0.0, 1.0]) if abs(t[0, 2]) < 0.9 else np.array([0.0, 1.0, 0.0])
        n0 = np.cross(t[0], a)
    n0 = n0 - np.dot(n0, t[0]) * t[0]
    n[0] = n0 / np.linalg.norm(n0)
    for i in range(1, len(t)):
        v = n[i - 1] - np.dot(n[i - 1], t[i]) * t[i]
        n[i] = v / np.linalg.norm(v)
    b = np.cross(t, n)
    return t, n, b


@dataclass
class Tube:
    """One tube of the lumen. `s` is arc length from the tube's own start."""

    name: str
    points: np.ndarray  # (N, 3)
    radius: np.ndarray  # (N,)
    s: np.ndarray = field(init=False)
    tangent: np.ndarray = field(init=False)
    normal: np.ndarray = field(init=False)
    binormal: np.ndarray = field(init=False)
    path_offset: float = 0.0  # arc length of the tube start along the whole path (deformation phase)
    parent_s: float | None = None  # where a branch leaves the main lumen
    # Radius of each sample's ball in the contact model (the lumen is the union of the balls, see
    # Lumen.wall_clearance); None: the drawn radius. They differ only on the domed ends (_domed).
    balls: np.ndarray | None = None

    def __post_init__(self) -> None:
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.tangent, self.normal, self.binormal = parallel_transport(self.points)
        if self.balls is None:
            self.balls = self.radius
        # Contiguous coordinate columns for point_at (np.interp copies a strided column each call).
        self._columns = tuple(np.ascontiguousarray(self.points[:, k]) for k in range(3))

    def nearest(self, p: np.ndarray) -> tuple[int, float]:
        """Index of the nearest centreline sample and the distance to the centreline there."""
        d = np.linalg.norm(self.points - p, axis=1)
        i = int(np.argmin(d))
        return i, float(d[i])

    def point_at(self, s: float) -> np.ndarray:
        s = float(min(max(s, 0.0), self.s[-1]))  # np.clip's value, without its call overhead
        return np.array([np.interp(s, self.s, col) for col in self._columns])

    def radius_at(self, s: float) -> float:
        return float(np.interp(s, self.s, self.radius))


@dataclass
class Landmark:
    """A target or a look-alike distractor sitting on the wall."""

    name: str
    kind: str  # stone | lesion | polyp | papilla
    tube: str
    s: float  # arc length along its tube
    position: np.ndarray  # centre (mm), undeformed
    normal: np.ndarray  # wall normal pointing into the lumen
    size: np.ndarray  # ellipsoid half-axes (mm): (along normal, in-plane, in-plane)
    is_target: bool


_CLEARANCE_BLOCK = 1 << 16  # point-sample pairs per block in Lumen.wall_clearance


@dataclass
class Lumen:
    """The whole anatomy of one episode."""

    procedure: str
    tubes: dict[str, Tube]
    landmarks: list[Landmark]
    target_choice: str  # the instructed target's description ("lower", "distal", "major")
    entrance_s: float  # arc length of the entrance orifice on the main tube
    path: Tube  # the centreline from the start to the target (main, then the branch if any)
    target_path_s: float  # arc length on `path` of the point facing the target

    @property
    def main(self) -> Tube:
        return self.tubes["main"]

    @property
    def target(self) -> Landmark:
        return next(lm for lm in self.landmarks if lm.is_target)

    def wall_clearance(
        self, points: np.ndarray, centres: np.ndarray | None = None, radii: np.ndarray | None = None
    ) -> np.ndarray:
        """Signed distance from each point to the wall of the union of tubes (positive = inside).

        A tube is the union of balls (`Tube.balls`) around its (finely sampled) centreline, so the
        lumen is the union of all those balls: clearance = max_j (r_j - |p - c_j|).
        points: (K, 3) or (3,). centres / radii: all samples of all tubes at the current time
        (see `Lumen.samples` and the env's deformation); default: undeformed.
        """
        if centres is None:
            centres, radii = self.samples()
        pts = np.atleast_2d(points)
        if len(centres) == 0:
            return np.full(len(pts), -np.inf)
        if len(pts) == 1:  # the common query (a tip): one (N, 3) difference
            diff = centres - pts[0]
            return (radii - np.sqrt(np.add.reduce(diff * diff, axis=1))).max(keepdims=True)
        out = np.empty(len(pts))
        rows = max(1, _CLEARANCE_BLOCK // len(centres))  # bounds the (rows, N, 3) temporary
        for a in range(0, len(pts), rows):
            diff = pts[a : a + rows, None, :] - centres[None, :, :]
            out[a : a + rows] = (radii[None, :] - np.sqrt(np.add.reduce(diff * diff, axis=2))).max(axis=1)
        return out

    def samples(self) -> tuple[np.ndarray, np.ndarray]:
        """Centreline samples and ball radii of all tubes, concatenated (undeformed)."""
        return (
            np.concatenate([t.points for t in self.tubes.values()]),
            np.concatenate([t.balls for t in self.tubes.values()]),
        )


# ----------------------------------------------------------------------------- construction


def _profile(s: np.ndarray, knots: list[tuple[float, float]]) -> np.ndarray:
    """Piecewise smooth radius profile through (s, r) knots."""
    out = np.full_like(s, knots[0][1])
    for (s0, r0), (s1, r1) in itertools.pairwise(knots):
        m = (s >= s0) & (s <= s1)
        out[m] = r0 + (r1 - r0) * _smoothstep((s[m] - s0) / max(s1 - s0, 1e-6))
    out[s > knots[-1][0]] = knots[-1][1]
    return out


def _domed(
    s: np.ndarray, r: np.ndarray, start_dome: float | None, end_dome: float, balls: bool = False
) -> np.ndarray:
    """Close the tube ends with spherical caps of the given radius R.

    The drawn rings follow the cap: radius sqrt(R^2 - x^2) at x mm into it. The contact model's
    balls (`balls=True`) shrink linearly instead, R - x: each is inside the cap's sphere and
    touches it at the tip, so their union is that sphere. Balls of the ring radius would bulge
    up to 0.41 R past the drawn cap, where the tip could go and see the wall from behind.
    """

    def cap(x: np.ndarray, radius: float) -> np.ndarray:
        return radius - x if balls else np.sqrt(np.clip(radius**2 - x**2, 0.0, None))

    r = r.copy()
    if start_dome is not None:
        x = np.clip(start_dome - s, 0.0, start_dome)
        r = np.minimum(r, cap(x, start_dome) + 1e-3)
    x = np.clip(s - (s[-1] - end_dome), 0.0, end_dome)
    r = np.minimum(r, cap(x, end_dome) + 1e-3)
    return r


GEOMETRY_STEP_MM = 0.6


def ring_spacing(radius: float) -> float:
    """Distance between drawn rings: finer where the lumen is narrow."""
    return float(np.clip(0.45 * radius, 1.2, 4.0))


def azimuth_of(tube: Tube, s_at: float, direction: tuple[float, float, float]) -> float:
    """The azimuth (radians, in the tube's normal/binormal frame at arc length s_at, as _branch and
    wall_point read it) of `direction` projected across the tube's axis."""
    i = int(np.clip(np.searchsorted(tube.s, s_at), 0, len(tube.s) - 1))
    d = np.asarray(direction, dtype=np.float64)
    d = d - float(d @ tube.tangent[i]) * tube.tangent[i]
    return float(np.arctan2(d @ tube.binormal[i], d @ tube.normal[i]))


def build_lumen(
    spec: ProcedureSpec, rng: np.random.Generator, target: str | None = None, canonical: bool = False
) -> Lumen:
    """Draw one lumen of `spec`'s procedure (all ranges documented in procedures.py). `target`
    replaces the drawn target choice (one of TARGET_CHOICES) after the draw, so the rest of the
    lumen (geometry, appearance) is the one the generator's state gives without it. `canonical`
    (Endoscope-v1) lays the calyces and the papilla out around the patient's axes
    (procedures.ANTERIOR, MEDIAL) with their natural jitter instead of at a uniform azimuth."""
    ante_r = _u(rng, spec.antechamber_radius)
    orifice_r = _u(rng, spec.orifice_radius)
    lumen_r = _u(rng, spec.lumen_radius)
    end_r = _u(rng, spec.end_radius)
    length = _u(rng, spec.lumen_length)

    ante_len = 1.6 * ante_r
    taper = 14.0
    s_orifice = ante_len + taper
    s_lumen = s_orifice + 5.0
    s_end0 = s_lumen + length
    end_len = 2.2 * end_r
    s_total = s_end0 + end_len
    knots = [
        (0.0, ante_r),
        (ante_len, ante_r),
        (s_orifice, orifice_r),
        (s_orifice + 2.0, orifice_r),
        (s_lumen + 4.0, lumen_r),
        (s_end0 - 6.0, lumen_r),
        (s_end0 + 4.0, end_r),
        (s_total, end_r),
    ]

    # Fine samples: the contact check takes the max over the samples' balls (the mesh uses a
    # subset of them as rings, see lumen_mesh.LumenMesh).
    s = np.linspace(0.0, s_total, int(np.ceil(s_total / GEOMETRY_STEP_MM)) + 1)
    profile = _profile(s, knots)
    radius = _domed(s, profile, start_dome=ante_r, end_dome=end_r)
    balls = _domed(s, profile, start_dome=ante_r, end_dome=end_r, balls=True)

    # Centreline: straight through the antechamber (the orifice lies ahead of the start), then
    # smooth random bends in two lateral directions, ramped in after the entrance.
    amp = _u(rng, spec.bend_amplitude)
    waves = _u(rng, spec.bend_waves)
    phase = rng.uniform(0, 2 * np.pi, size=2)
    az = rng.uniform(0, 2 * np.pi)
    u = np.clip((s - s_lumen) / (s_end0 - s_lumen), 0.0, 1.0)
    ramp = _smoothstep((s - s_orifice) / 20.0)
    lat1 = amp * ramp * (np.sin(np.pi * waves * u + phase[0]) - np.sin(phase[0]))
    lat2 = 0.5 * amp * ramp * (np.sin(np.pi * waves * u * 1.3 + phase[1]) - np.sin(phase[1]))
    e1 = np.array([0.0, np.cos(az), np.sin(az)])
    e2 = np.array([0.0, -np.sin(az), np.cos(az)])
    # Integrate a curve whose lateral offset is lat(s) while keeping arc length ~ s.
    pts = np.stack([s, np.zeros_like(s), np.zeros_like(s)], axis=1) + lat1[:, None] * e1 + lat2[:, None] * e2
    main = Tube("main", pts, radius, balls=balls)
    tubes = {"main": main}

    landmarks: list[Landmark] = []
    choices = TARGET_CHOICES[spec.name]
    choice = choices[int(rng.integers(len(choices)))]
    if target is not None:
        if target not in choices:
            raise ValueError(
                f"target {target!r} is not a target of {spec.name}; valid choices: {', '.join(choices)}"
            )
        choice = target
    tsize = _u(rng, spec.target_size) * _u(rng, spec.appearance.target_size_scale)

    def wall_point(tube: Tube, s_at: float, azimuth: float, size: np.ndarray, embed: float) -> tuple:
        i = int(np.searchsorted(tube.s, s_at))
        i = min(max(i, 0), len(tube.s) - 1)
        radial = np.cos(azimuth) * tube.normal[i] + np.sin(azimuth) * tube.binormal[i]
        r = tube.radius[i]
        pos = tube.points[i] + radial * (r - embed * size[0])
        return pos, -radial

    if spec.name == "ureteroscopy":
        # Calyces leave the renal pelvis; the instructed one holds the stone, another a look-alike.
        # The radius profile's knots are in the centreline's parameter s (its axial coordinate);
        # _branch takes arc length, which the bends make longer: convert, or the calyces leave
        # the ureter before the pelvis (wider than the ureter, they broke its wall open).
        s_branch = {
            name: float(np.interp(at, s, main.s))
            for name, at in (
                ("upper", s_total - 0.9 * end_r),
                ("middle", s_end0 + 0.7 * end_r),
                ("lower", s_end0 + 1.1 * end_r),
            )
        }
        if canonical:  # upper towards the front, lower towards the back, middle to the side
            jitter = np.radians(CALYX_AZIMUTH_JITTER_DEG)
            az_of = {
                name: azimuth_of(main, s_branch[name], ANTERIOR) + turn + rng.uniform(-jitter, jitter)
                for name, turn in (("upper", 0.0), ("middle", np.pi / 2), ("lower", np.pi))
            }
        else:
            base_az = rng.uniform(0, 2 * np.pi)
            az_of = {"upper": base_az, "middle": base_az + np.pi * 0.6, "lower": base_az + np.pi * 1.3}
        angle_of = {"upper": rng.uniform(15.0, 28.0)}
        for name in spec.branches:
            ang = np.radians(angle_of.get(name, _u(rng, spec.branch_angle)))
            tubes[name] = _branch(
                main,
                name,
                s_branch[name],
                az_of[name],
                ang,
                _u(rng, spec.branch_radius),
                _u(rng, spec.branch_length),
                rng,
            )
        distractor_calyx = [c for c in spec.branches if c != choice][
            int(rng.integers(len(spec.branches) - 1))
        ]
        for calyx, is_target in ((choice, True), (distractor_calyx, False)):
            tube = tubes[calyx]
            size = np.array([0.8, 1.0, 0.9]) * (tsize if is_target else tsize * _u(rng, (0.85, 1.1)))
            s_at = tube.s[-1] - tube.radius.max() * 1.1
            pos, nrm = wall_point(tube, s_at, rng.uniform(0, 2 * np.pi), size, embed=0.2)
            landmarks.append(
                Landmark(
                    "stone" if is_target else "stone_lookalike",
                    "stone",
                    calyx,
                    s_at,
                    pos,
                    nrm,
                    size,
                    is_target,
                )
            )
        path = _join_path(main, tubes[choice])
    else:
        if spec.name == "esophagoscopy":
            # A flat lesion and a look-alike raised polyp; the instruction names which by position.
            s_a = s_lumen + length * rng.uniform(0.45, 0.6)
            s_b = s_lumen + length * rng.uniform(0.85, 0.95)
            s_target, s_distr = (s_a, s_b) if choice == "proximal" else (s_b, s_a)
            t_size = np.array([0.35, 1.2, 1.0]) * tsize
            d_size = np.array([0.6, 1.0, 0.9]) * tsize * _u(rng, (0.9, 1.1))
            kinds = ("lesion", "polyp")
        else:  # ercp: the major papilla on the medial wall, the minor papilla proximal to it
            s_target = s_lumen + length * rng.uniform(0.75, 0.9)
            s_distr = s_target - rng.uniform(18.0, 26.0)
            t_size = np.array([0.9, 1.0, 1.1]) * tsize
            d_size = np.array([0.8, 0.75, 0.8]) * tsize
            kinds = ("papilla", "papilla_minor")
            s_div = s_target - rng.uniform(8.0, 12.0)
            tubes["diverticulum"] = _branch(
                main,
                "diverticulum",
                s_div,
                rng.uniform(0, 2 * np.pi),
                np.radians(_u(rng, spec.branch_angle)),
                _u(rng, spec.branch_radius),
                _u(rng, spec.branch_length),
                rng,
            )
        if canonical and spec.name == "ercp":  # the major papilla on the medial wall
            jitter = np.radians(PAPILLA_AZIMUTH_JITTER_DEG)
            az_t = azimuth_of(main, s_target, MEDIAL) + rng.uniform(-jitter, jitter)
        else:
            az_t = rng.uniform(0, 2 * np.pi)
        az_d = az_t + rng.uniform(-0.8, 0.8)
        pos, nrm = wall_point(main, s_target, az_t, t_size, embed=0.3)
        landmarks.append(Landmark(kinds[0], kinds[0], "main", s_target, pos, nrm, t_size, True))
        pos, nrm = wall_point(main, s_distr, az_d, d_size, embed=0.3)
        landmarks.append(Landmark(kinds[1], kinds[1], "main", s_distr, pos, nrm, d_size, False))
        path = main

    target = next(lm for lm in landmarks if lm.is_target)
    # The point on the path that faces the target (for phase logic and the expert's approach).
    i = int(np.argmin(np.linalg.norm(path.points - target.position, axis=1)))
    return Lumen(spec.name, tubes, landmarks, choice, s_orifice, path, float(path.s[i]))


def _branch(
    main: Tube,
    name: str,
    s_at: float,
    azimuth: float,
    angle: float,
    radius: float,
    length: float,
    rng: np.random.Generator,
) -> Tube:
    """A side branch leaving `main` at arc length s_at, tilted `angle` from its axis."""
    i = int(np.clip(np.searchsorted(main.s, s_at), 0, len(main.s) - 1))
    t, n, b = main.tangent[i], main.normal[i], main.binormal[i]
    radial = np.cos(azimuth) * n + np.sin(azimuth) * b
    d0 = np.cos(angle) * t + np.sin(angle) * radial
    # Start at the main wall (inside the main lumen there is nothing to draw) and curve gently.
    start = main.points[i] + radial * main.radius[i] * 0.55 + d0 * 0.0
    total = length + main.radius[i]
    m = max(4, int(np.ceil(total / GEOMETRY_STEP_MM)) + 1)
    tt = np.linspace(0.0, total, m)
    curl = rng.normal(0.0, 0.15) * radial
    dirs = d0[None, :] + (tt / total)[:, None] ** 2 * curl[None, :]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pts = start + np.concatenate([[np.zeros(3)], np.cumsum(dirs[1:] * np.diff(tt)[:, None], axis=0)])
    r = np.full(m, radius)
    tube = Tube(
        name,
        pts,
        _domed(tt, r, start_dome=None, end_dome=radius),
        path_offset=float(main.s[i]),
        parent_s=float(main.s[i]),
        balls=_domed(tt, r, start_dome=None, end_dome=radius, balls=True),
    )
    return tube


def _join_path(main: Tube, branch: Tube) -> Tube:
    """The centreline from the start of main to the end of branch (through its mouth)."""
    j = int(np.searchsorted(main.s, branch.parent_s))
    pts = np.concatenate([main.points[: j + 1], branch.points[1:]])
    rad = np.concatenate([main.radius[: j + 1], branch.radius[1:]])
    return Tube("path", pts, rad)
