"""Which wall chunks can have a pixel in the tip camera's view (numpy only, no MuJoCo).

A chunk (lumen_mesh.LumenMesh) is drawn when its bounding sphere meets the camera's view cone
and, from inside the main lumen, the cone from the camera through every ring between the camera
and the chunk (a portal). The test is conservative: a culled chunk has no pixel.
"""

from __future__ import annotations

import numpy as np

from .anatomy import Lumen
from .deformation import Deformation
from .lumen_mesh import LumenMesh

# Half-angle of a cone holding the whole square image (its corners): atan(sqrt(2) tan 55 deg)
# = 63.7 deg, with a margin (optics.HALF_FOV_DEG). A chunk whose bounding sphere misses this
# cone has no pixel.
_CULL_HALF_ANGLE = np.radians(66.0)


def in_cones(
    centre: np.ndarray, radius: np.ndarray, apex: np.ndarray, axis: np.ndarray, sin_half: np.ndarray | float
) -> np.ndarray:
    """(spheres, cones) bool: sphere (centre, radius) meets the cone from `apex` along unit `axis`
    with half-angle asin(sin_half). The distance to the cone's surface is bounded below by
    perp cos - along sin (exact beside the cone, smaller behind the apex): conservative."""
    sin_half = np.broadcast_to(np.asarray(sin_half, float), (len(axis),))
    cos_half = np.sqrt(1.0 - sin_half**2)
    d = centre - apex
    along = d @ axis.T
    perp = np.sqrt(np.maximum((d * d).sum(1)[:, None] - along**2, 0.0))
    return perp * cos_half[None, :] - along * sin_half[None, :] < radius[:, None]


class ViewCuller:
    """Bounding spheres of a mesh's chunks and the portals of the main lumen, for `in_view`.

    Bounding sphere of each chunk: around its rest centre, carried along by the breathing
    displacement at the chunk's middle; the radius adds how far the radius wave and the change of
    breathing along the chunk can move a vertex from there.

    Portals: the rings between main-lumen chunks. The drawn main wall is a closed tube, so a ray
    from a camera inside it reaches the wall beyond a ring only through that ring's disk; a chunk
    beyond a ring is culled when its bounding sphere misses the cone from the camera through the
    disk. A branch is reached only through its mouth: it counts as lying over the stretch of the
    main lumen its vertices face (its zone, padded); rings with a mouth between them and the
    camera are not used (the joint of branch and main wall may leak).
    """

    def __init__(self, lumen: Lumen, mesh: LumenMesh, deform: Deformation):
        self.deform = deform
        n = len(mesh.chunks)
        self._chunk_centre = np.zeros((n, 3))
        self._chunk_bound = np.zeros(n)
        self._chunk_mid_s = np.zeros(n)
        rest = mesh.vertices()
        for c, (idx, _) in enumerate(mesh.chunks):
            v, ps = rest[idx], mesh.path_s[idx]
            self._chunk_centre[c] = 0.5 * (v.min(0) + v.max(0))
            self._chunk_mid_s[c] = 0.5 * (ps.min() + ps.max())
            self._chunk_bound[c] = (
                np.linalg.norm(v - self._chunk_centre[c], axis=1).max()
                + abs(deform.peri_amp) * float(mesh.radius[idx].max())
                + abs(deform.breath_amp) * 0.5 * float(ps.max() - ps.min()) / 60.0
                + 1e-3
            )
        main = lumen.main
        self._portal_i = mesh.portals
        self._portal_s = main.s[mesh.portals]
        self._portal_tan = main.tangent[mesh.portals]
        # Drawn ring radii (the contact balls are smaller on a domed end, see anatomy._domed).
        self._portal_rest_r, self._portal_ps = main.radius[mesh.portals], main.path_offset + self._portal_s
        zones = {}
        for name, tube in lumen.tubes.items():
            if name == "main":
                continue
            d = np.linalg.norm(tube.points[:, None, :] - main.points[None, :, :], axis=2)
            si = main.s[np.argmin(d, axis=1)]
            pad = float(tube.radius.max()) + deform.max_displacement(float(tube.radius.max())) + 2.0
            zones[name] = (float(si.min()) - pad, float(si.max()) + pad)
        self._zone_lo = np.array([z[0] for z in zones.values()])
        self._zone_hi = np.array([z[1] for z in zones.values()])
        lo, hi = [], []
        for name, a, b in mesh.chunk_span:
            z = (main.s[a], main.s[b]) if name == "main" else zones[name]
            lo.append(z[0])
            hi.append(z[1])
        self._chunk_lo, self._chunk_hi = np.array(lo), np.array(hi)
        # First sample of each tube in the wall state (tubes concatenated in order, main first).
        if next(iter(lumen.tubes)) != "main" or list(zones) != list(lumen.tubes)[1:]:
            raise RuntimeError("the main lumen must be the first tube")
        self._tube_starts = np.cumsum([0] + [len(t.s) for t in lumen.tubes.values()])[:-1]
        self._main_s = main.s

    def set_wall(self, centres: np.ndarray, t: float) -> None:
        """Move the portals and bounding spheres to wall time t; `centres`: the displaced
        centreline samples of all tubes at t (Scene.wall_state)."""
        # The rings between main chunks as drawn now (padded a little).
        self._portal_c = centres[self._portal_i]
        self._portal_r = self._portal_rest_r * self.deform.radius_scale(self._portal_ps, t) + 0.05
        self._chunk_centre_t = self._chunk_centre + self.deform.offset(self._chunk_mid_s, t)

    def in_view(
        self, pos: np.ndarray, fwd: np.ndarray, centres: np.ndarray, radii: np.ndarray, portals: bool = True
    ) -> np.ndarray:
        """Per chunk, whether it can have a pixel from a camera at `pos` looking along unit `fwd`;
        `centres`, `radii`: the wall state at the time of the last `set_wall`."""
        axes, sins, beyond = fwd[None], np.array([np.sin(_CULL_HALF_ANGLE)]), None
        if portals and len(self._portal_i):
            got = self._portal_cones(pos, centres, radii)
            if got is not None:
                paxes, psins, beyond = got
                axes, sins = np.concatenate([axes, paxes]), np.concatenate([sins, psins])
        inside = in_cones(self._chunk_centre_t, self._chunk_bound, pos, axes, sins)
        show = inside[:, 0]
        if beyond is not None:
            show &= ~(beyond & ~inside[:, 1:]).any(1)
        return show

    def _portal_cones(
        self, pos: np.ndarray, centres: np.ndarray, radii: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(axes, sines of the half-angles, chunk-beyond-ring mask) of the usable rings."""
        d = centres - pos
        clear = radii - np.sqrt(np.einsum("ij,ij->i", d, d))
        per_tube = np.maximum.reduceat(clear, self._tube_starts)
        ti = int(np.argmax(per_tube))
        # Only from well inside the lumen (the near plane must not cut through the wall).
        if per_tube[ti] < 1.0:
            return None
        ps, pc, pr = self._portal_s, self._portal_c, self._portal_r
        zl, zh = self._zone_lo, self._zone_hi
        if ti == 0:  # in the main lumen
            cam_lo = cam_hi = float(self._main_s[int(np.argmax(clear[: len(self._main_s)]))])
            side = np.einsum("ij,ij->i", pos - pc, self._portal_tan)
            ahead, behind = (ps > cam_hi) & (side < -0.5), (ps < cam_lo) & (side > 0.5)
        else:  # in a branch: the main lumen is seen through its mouth
            cam_lo, cam_hi = zl[ti - 1], zh[ti - 1]
            ahead, behind = ps > cam_hi, ps < cam_lo
            zl, zh = np.delete(zl, ti - 1), np.delete(zh, ti - 1)
        # No branch mouth between the camera and the ring: rings up to the nearest mouth ahead
        # (behind) of the camera only.
        ahead &= ps <= zl[zh > cam_hi].min(initial=np.inf)
        behind &= ps >= zh[zl < cam_lo].max(initial=-np.inf)
        axis = pc - pos
        dist = np.sqrt(np.einsum("ij,ij->i", axis, axis))
        use = (ahead | behind) & (dist > pr * 1.01)
        if not use.any():
            return None
        dist, ps_u, ahead = dist[use], ps[use], ahead[use]
        beyond = np.where(ahead, self._chunk_lo[:, None] >= ps_u, self._chunk_hi[:, None] <= ps_u)
        return axis[use] / dist[:, None], pr[use] / dist, beyond


__all__ = ["ViewCuller", "in_cones"]
