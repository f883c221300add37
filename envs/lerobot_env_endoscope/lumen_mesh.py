"""The lumen wall as a triangle mesh: rings around every tube's centreline, split into chunks.

Faces point inward (back-face culling keeps the inside). Where tubes meet, the faces of one tube
that lie inside another are dropped. The wall is split into chunks of a few rings along each tube
(neighbouring chunks share their boundary ring) so that the scene can draw and re-upload only the
chunks in view (scene.Scene, view_culling.ViewCuller).
"""

from __future__ import annotations

import itertools

import numpy as np

from .anatomy import Lumen, Tube, ring_spacing
from .deformation import Deformation

CHUNK_RINGS = 3  # rings per wall chunk (drawn and re-uploaded as a unit)
JOIN_MARGIN_MM = 0.3  # a face inside another tube by this much is dropped (LumenMesh)


def _ring_indices(tube: Tube) -> np.ndarray:
    """Subset of the fine centreline samples drawn as rings (always both ends)."""
    out, last = [0], 0.0
    for i in range(1, len(tube.s) - 1):
        if (
            tube.s[i] - last >= ring_spacing(float(tube.radius[i]))
            or tube.radius[i] < 0.5 * tube.radius[out[-1]]
        ):
            out.append(i)
            last = tube.s[i]
    out.append(len(tube.s) - 1)
    return np.array(out)


class LumenMesh:
    """Vertex data of the lumen as rings around every tube's centreline (faces point inward)."""

    def __init__(
        self,
        lumen: Lumen,
        segments_main: int = 18,
        segments_branch: int = 12,
        tex_repeat: float = 8.0,
        chunk_rings: int = CHUNK_RINGS,
        join_margin: float = JOIN_MARGIN_MM,
    ):
        centres, radials, radius, path_s, texc, faces, face_chunk = [], [], [], [], [], [], []
        n_chunks, chunk_info = 0, []
        self.portals = np.zeros(0, int)  # main-tube samples of the rings between main chunks
        base = 0
        for name, tube in lumen.tubes.items():
            m = segments_main if name == "main" else segments_branch
            rings = _ring_indices(tube)
            ang = 2 * np.pi * np.arange(m) / m
            nr = len(rings)
            c = np.repeat(tube.points[rings], m, axis=0)
            rad = (
                np.cos(ang)[None, :, None] * tube.normal[rings][:, None, :]
                + np.sin(ang)[None, :, None] * tube.binormal[rings][:, None, :]
            ).reshape(-1, 3)
            centres.append(c)
            radials.append(rad)
            radius.append(np.repeat(tube.radius[rings], m))
            path_s.append(np.repeat(tube.path_offset + tube.s[rings], m))
            u = np.tile(np.arange(m) / m * tex_repeat, nr)
            circumference = 2 * np.pi * float(np.median(tube.radius))
            v = np.repeat(tube.s[rings] / circumference * tex_repeat, m)
            texc.append(np.stack([u, v], axis=1))
            i, j = np.meshgrid(np.arange(nr - 1), np.arange(m), indexing="ij")
            a = (base + i * m + j).ravel()
            b = (base + i * m + (j + 1) % m).ravel()
            # Two triangles per quad between consecutive rings.
            faces.append(
                np.stack([np.stack([a, b, b + m], 1), np.stack([a, b + m, a + m], 1)], 1).reshape(-1, 3)
            )
            # Chunk of each quad row (rows k*chunk_rings.. of this tube; a short tail joins the last).
            nc = max(1, int(round((nr - 1) / chunk_rings)))
            face_chunk.append(n_chunks + np.repeat(np.minimum(i.ravel() // chunk_rings, nc - 1), 2))
            bounds = [0] + [k * chunk_rings for k in range(1, nc)] + [nr - 1]
            chunk_info += [(name, int(rings[a]), int(rings[b])) for a, b in itertools.pairwise(bounds)]
            if name == "main":
                self.portals = rings[bounds[1:-1]]
            n_chunks += nc
            base += nr * m
        self.centre = np.concatenate(centres)
        self.radial = np.concatenate(radials)
        self.radius = np.concatenate(radius)
        self.path_s = np.concatenate(path_s)
        self.texcoord = np.concatenate(texc)
        faces = np.concatenate(faces).astype(np.int64)
        verts = self.vertices()
        # Orient every face inward (toward the centreline) so back-face culling keeps the inside.
        n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
        inward = -self.radial[faces[:, 0]]
        flip = np.einsum("ij,ij->i", n, inward) < 0
        faces[flip] = faces[flip][:, [0, 2, 1]]
        # Where tubes meet, drop the faces of one tube that lie inside another (the branch's start
        # inside the main lumen, the main wall across a mouth): a face goes only when all three
        # corners are inside the other tube by `join_margin`, so faces that straddle the joint stay
        # and overlap a little instead of leaving a gap to the far plane.
        tube_of = np.concatenate([np.full(len(c), k) for k, c in enumerate(centres)])[faces[:, 0]]
        keep = np.ones(len(faces), bool)
        for k, tube in enumerate(lumen.tubes.values()):
            inside = lumen.wall_clearance(verts, tube.points, tube.balls) > join_margin  # this tube's balls
            keep &= ~((tube_of != k) & inside[faces].all(axis=1))
        self.faces = faces[keep]
        # Chunks: (vertex indices, faces in those local indices). Vertices of a boundary ring
        # belong to both neighbours, so adjacent chunks meet without a seam.
        fc = np.concatenate(face_chunk)[keep]
        # chunk_span: (tube name, first and last centreline sample of its rings).
        self.chunks: list[tuple[np.ndarray, np.ndarray]] = []
        self.chunk_span: list[tuple[str, int, int]] = []
        for c in range(n_chunks):
            f = self.faces[fc == c]
            if len(f):
                idx = np.unique(f)
                self.chunks.append((idx, np.searchsorted(idx, f)))
                self.chunk_span.append(chunk_info[c])

    def vertices(self, deform: Deformation | None = None, t: float = 0.0) -> np.ndarray:
        """Wall vertices with peristalsis and breathing at time t."""
        if deform is None:
            return self.centre + self.radial * self.radius[:, None]
        r = self.radius * deform.radius_scale(self.path_s, t)
        return self.centre + deform.offset(self.path_s, t) + self.radial * r[:, None]


__all__ = ["CHUNK_RINGS", "JOIN_MARGIN_MM", "LumenMesh"]
