"""The MuJoCo scene: lumen mesh, mucosa material, tip camera and spotlight, landmarks, lens debris.

Built with MjSpec from the `Lumen` data. Kept cheap to render on a CPU (DESIGN.md section 2):
no shadows, no MSAA, an offscreen buffer of exactly the image size, and 2-5k triangles.
Deformation moves the mesh vertices and re-uploads them to the GL context. The wall is split
into chunks of a few rings along each tube (neighbouring chunks share their boundary ring), each
its own MuJoCo mesh: a frame draws and re-uploads only the chunks that can be in the camera's
view cone, so what is drawn is exactly the full deformed wall at the current time.
"""

from __future__ import annotations

import contextlib
import itertools
import os
from collections.abc import Iterator

import numpy as np


@contextlib.contextmanager
def _defaults_while(**defaults: str) -> Iterator[None]:
    """Set the unset environment variables among `defaults` for the block only: the library that
    reads them inside sees them, the process environment (and every child process) is left as it
    was. A value the user set is never touched."""
    added = [k for k in defaults if k not in os.environ]
    os.environ.update({k: defaults[k] for k in added})
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


# MuJoCo picks its GL backend once, on first import: EGL renders headless on a CPU (Mesa) and a
# GPU alike. Set MUJOCO_GL yourself to choose another (and import this module before mujoco).
with _defaults_while(MUJOCO_GL="egl"):
    import mujoco

from .anatomy import Lumen, Tube, ring_spacing  # noqa: E402
from .deformation import Deformation  # noqa: E402
from .procedures import Appearance  # noqa: E402

HALF_FOV_DEG = 55.0  # endoscope optics: 110 degree field of view
N_BUBBLES = 3
N_DEBRIS = 2
TEX_SIZE = 128
CHUNK_RINGS = 3  # rings per wall chunk (drawn and re-uploaded as a unit)
JOIN_MARGIN_MM = 0.3  # a face inside another tube by this much is dropped (LumenMesh)
# Half-angle of a cone holding the whole square image (its corners): atan(sqrt(2) tan 55 deg)
# = 63.7 deg, with a margin. A chunk whose bounding sphere misses this cone has no pixel.
_CULL_HALF_ANGLE = np.radians(66.0)
_HIDDEN_GROUP = 5  # a geom group the default mjvOption does not draw

# Segmentation classes returned by `Scene.render_annotations` (per pixel). SEG_BRANCH: the wall of
# the side branch that holds the instructed target (the "{where} calyx"); main-lumen targets have none.
SEG_WALL, SEG_TARGET, SEG_DISTRACTOR, SEG_OCCLUDER, SEG_BRANCH, SEG_NONE = 0, 1, 2, 3, 4, 255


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


def _ring_indices(tube: Tube) -> np.ndarray:
    """Subset of the fine centreline samples drawn as rings (always both ends)."""
    out, last = [0], 0.0
    for i in range(1, len(tube.s) - 1):
        if tube.s[i] - last >= ring_spacing(float(tube.radius[i])) or tube.radius[i] < 0.5 * tube.radius[out[-1]]:
            out.append(i)
            last = tube.s[i]
    out.append(len(tube.s) - 1)
    return np.array(out)


class LumenMesh:
    """Vertex data of the lumen as rings around every tube's centreline (faces point inward)."""

    def __init__(self, lumen: Lumen, segments_main: int = 18, segments_branch: int = 12, tex_repeat: float = 8.0,
                 chunk_rings: int = CHUNK_RINGS, join_margin: float = JOIN_MARGIN_MM):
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
            rad = (np.cos(ang)[None, :, None] * tube.normal[rings][:, None, :]
                   + np.sin(ang)[None, :, None] * tube.binormal[rings][:, None, :]).reshape(-1, 3)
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
            faces.append(np.stack([np.stack([a, b, b + m], 1), np.stack([a, b + m, a + m], 1)], 1).reshape(-1, 3))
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


def _in_cones(centre: np.ndarray, radius: np.ndarray, apex: np.ndarray, axis: np.ndarray,
              sin_half: np.ndarray | float) -> np.ndarray:
    """(spheres, cones) bool: sphere (centre, radius) meets the cone from `apex` along unit `axis`
    with half-angle asin(sin_half). The distance to the cone's surface is bounded below by
    perp cos - along sin (exact beside the cone, smaller behind the apex): conservative."""
    sin_half = np.broadcast_to(np.asarray(sin_half, float), (len(axis),))
    cos_half = np.sqrt(1.0 - sin_half**2)
    d = centre - apex
    along = d @ axis.T
    perp = np.sqrt(np.maximum((d * d).sum(1)[:, None] - along**2, 0.0))
    return perp * cos_half[None, :] - along * sin_half[None, :] < radius[:, None]


def _quat_from_frame(frame: np.ndarray) -> np.ndarray:
    """MuJoCo quaternion of a body whose axes are (right, up, -forward): the camera convention."""
    mat = np.stack([frame[:, 0], frame[:, 1], -frame[:, 2]], axis=1)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, mat.reshape(-1))
    return q


def _quat_z_to(normal: np.ndarray) -> np.ndarray:
    q = np.zeros(4)
    mujoco.mju_quatZ2Vec(q, normal.astype(float))
    return q


class Scene:
    """Compiled model, data and a lazily created offscreen renderer (one per process)."""

    def __init__(self, lumen: Lumen, app: Appearance, deform: Deformation, rng: np.random.Generator,
                 image_size: int):
        self.lumen, self.deform, self.image_size = lumen, deform, image_size
        self.mesh = LumenMesh(lumen, tex_repeat=float(rng.uniform(*app.texture_scale)))
        spec = mujoco.MjSpec()
        spec.modelname = f"endoscope_{lumen.procedure}"
        vis = spec.visual
        vis.global_.offwidth = image_size
        vis.global_.offheight = image_size
        vis.quality.shadowsize = 0
        vis.quality.offsamples = 0
        vis.quality.numslices = 12  # spheres/ellipsoids (targets, bubbles) with few triangles
        vis.quality.numstacks = 8
        vis.headlight.active = 0
        vis.headlight.ambient = [0.0, 0.0, 0.0]
        vis.headlight.diffuse = [0.0, 0.0, 0.0]
        vis.map.znear = 0.001
        vis.map.zfar = 2.0
        spec.stat.extent = 200.0

        tex = spec.add_texture(name="mucosa", type=mujoco.mjtTexture.mjTEXTURE_2D, width=TEX_SIZE,
                               height=TEX_SIZE, nchannel=3)
        tex.data = mucosa_texture(app, rng).tobytes()
        mat = spec.add_material(name="mucosa", specular=float(rng.uniform(*app.specular)),
                                shininess=float(rng.uniform(*app.shininess)), reflectance=0.0)
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "mucosa"

        verts = self.mesh.vertices(deform, 0.0)
        self._chunk_names = [f"lumen{c}" for c in range(len(self.mesh.chunks))]
        for name, (idx, faces) in zip(self._chunk_names, self.mesh.chunks, strict=True):
            spec.add_mesh(name=name, uservert=verts[idx].reshape(-1).tolist(),
                          usernormal=(-self.mesh.radial[idx]).reshape(-1).tolist(),
                          usertexcoord=self.mesh.texcoord[idx].reshape(-1).tolist(),
                          userface=faces.reshape(-1).tolist(), inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL)
            spec.worldbody.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name, material="mucosa",
                                    contype=0, conaffinity=0, group=0)

        tip = spec.worldbody.add_body(name="tip", mocap=True)
        tip.add_camera(name="tip", fovy=2 * HALF_FOV_DEG)
        tip.add_light(name="tip_light", type=mujoco.mjtLightType.mjLIGHT_SPOT, castshadow=False, dir=[0, 0, -1],
                      pos=[0, 0, 0], range=1000.0, cutoff=75.0, exponent=3.0, attenuation=[0.15, 0.0, 0.0025],
                      diffuse=[1.0, 0.97, 0.92], specular=[0.6, 0.6, 0.6], ambient=[0.02, 0.02, 0.02])

        self.landmark_geoms: list[int] = []
        shape = {"ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID, "box": mujoco.mjtGeom.mjGEOM_BOX,
                 "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER}[app.target_shape]
        for k, lm in enumerate(lumen.landmarks):
            body = spec.worldbody.add_body(name=f"lm{k}", mocap=True)
            rgb = np.array(app.target_rgb) * (1.0 if lm.is_target else rng.uniform(0.92, 1.08))
            body.add_geom(name=f"lm{k}", type=shape, size=[lm.size[1], lm.size[2], lm.size[0]], rgba=[*np.clip(rgb, 0, 1), 1.0],
                          contype=0, conaffinity=0)
        for k in range(N_BUBBLES):
            b = spec.worldbody.add_body(name=f"bubble{k}", mocap=True)
            b.add_geom(name=f"bubble{k}", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.5, 0, 0],
                       rgba=[0.92, 0.95, 1.0, 0.22], contype=0, conaffinity=0)
        for k in range(N_DEBRIS):
            b = spec.worldbody.add_body(name=f"debris{k}", mocap=True)
            b.add_geom(name=f"debris{k}", type=mujoco.mjtGeom.mjGEOM_ELLIPSOID, size=[0.6, 0.35, 0.25],
                       rgba=[0.35, 0.22, 0.12, 1.0], contype=0, conaffinity=0)

        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self._init_chunks(deform)
        self._geom_ids = {name: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)
                          for name in [f"lm{k}" for k in range(len(lumen.landmarks))]
                          + [f"bubble{k}" for k in range(N_BUBBLES)] + [f"debris{k}" for k in range(N_DEBRIS)]}
        self._mocap = {name: self.model.body_mocapid[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)]
                       for name in ["tip"] + [f"lm{k}" for k in range(len(lumen.landmarks))]
                       + [f"bubble{k}" for k in range(N_BUBBLES)] + [f"debris{k}" for k in range(N_DEBRIS)]}
        self._occluder_alpha = {name: float(self.model.geom_rgba[gid, 3]) for name, gid in self._geom_ids.items()
                                if name.startswith(("bubble", "debris"))}
        self._occluder_gids = np.array([self._geom_ids[name] for name in self._occluder_alpha], int)
        lms = lumen.landmarks
        self._lm_mocap = np.array([self._mocap[f"lm{k}"] for k in range(len(lms))], int)
        self._lm_ps = np.array([lumen.tubes[lm.tube].path_offset + lm.s for lm in lms], float)
        self._lm_centre = np.array([lumen.tubes[lm.tube].points[lumen.tubes[lm.tube].nearest(lm.position)[0]]
                                    for lm in lms], float).reshape(-1, 3)
        self._lm_position = np.array([lm.position for lm in lms], float).reshape(-1, 3)
        self.data.mocap_quat[self._lm_mocap] = np.array([_quat_z_to(lm.normal) for lm in lms]).reshape(-1, 4)
        self._renderer: mujoco.Renderer | None = None
        self.partial_upload = True  # False: re-upload and draw every chunk (the reference path)
        self.portal_cull = True  # also cull chunks hidden behind rings of the main lumen
        self.wall_t = 0.0
        self._wall_state_t: float | None = None
        self.hide_occluders()
        self.set_time(0.0)

    def _init_chunks(self, deform: Deformation) -> None:
        """Per-row tables of the chunk meshes in `model.mesh_vert` (all of it is the wall)."""
        m, chunks = self.model, self.mesh.chunks
        ids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_MESH, n) for n in self._chunk_names]
        self._chunk_geoms = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in self._chunk_names])
        branch = self.lumen.target.tube
        self._branch_geoms = np.array([g for g, (tube, _, _) in zip(self._chunk_geoms, self.mesh.chunk_span, strict=True)
                                       if tube == branch and branch != "main"], int)
        self._chunk_meshes = ids
        src, pos, rot = [], [], []
        for mid, (idx, _) in zip(ids, chunks, strict=True):
            nv = int(m.mesh_vertnum[mid])
            if nv != len(idx) or m.mesh_vertadr[mid] != sum(len(x) for x in src):
                raise RuntimeError(f"MuJoCo changed the lumen mesh ({nv} != {len(idx)} vertices)")
            src.append(idx)
            # MuJoCo stores mesh vertices in the mesh frame: keep it to write deformed vertices.
            r = np.zeros(9)
            mujoco.mju_quat2Mat(r, m.mesh_quat[mid])
            pos.append(np.repeat(m.mesh_pos[mid][None], nv, 0))
            rot.append(np.repeat(r.reshape(1, 3, 3), nv, 0))
        if m.nmeshvert != sum(len(x) for x in src):
            raise RuntimeError("the lumen chunks must be the only meshes")
        mesh = self.mesh
        rows = np.concatenate(src)
        row_pos, row_rot = np.concatenate(pos), np.concatenate(rot)
        # A deformed vertex in its mesh frame is c + along(s, t) d + q scale(s, t), with (see
        # LumenMesh.vertices and Deformation.offset) these per-row terms fixed at build time:
        self._row_c = np.einsum("ni,nij->nj", mesh.centre[rows] - row_pos, row_rot)
        self._row_q = np.einsum("ni,nij->nj", mesh.radial[rows] * mesh.radius[rows, None], row_rot)
        self._row_d = np.einsum("i,nij->nj", np.asarray(deform.breath_dir), row_rot)
        self._row_s = mesh.path_s[rows]
        self._chunk_nvert = np.array([len(x) for x in src])
        # Bounding sphere of each chunk: around its rest centre, carried along by the breathing
        # displacement at the chunk's middle (`_chunk_mid_s`); the radius adds how far the
        # radius wave and the change of breathing along the chunk can move a vertex from there.
        self._chunk_centre = np.zeros((len(src), 3))
        self._chunk_bound = np.zeros(len(src))
        self._chunk_mid_s = np.zeros(len(src))
        rest = mesh.vertices()
        for c, idx in enumerate(src):
            v, ps = rest[idx], mesh.path_s[idx]
            self._chunk_centre[c] = 0.5 * (v.min(0) + v.max(0))
            self._chunk_mid_s[c] = 0.5 * (ps.min() + ps.max())
            self._chunk_bound[c] = (np.linalg.norm(v - self._chunk_centre[c], axis=1).max()
                                    + abs(deform.peri_amp) * float(mesh.radius[idx].max())
                                    + abs(deform.breath_amp) * 0.5 * float(ps.max() - ps.min()) / 60.0 + 1e-3)
        self._init_portals(deform)
        # Wall time of each chunk's vertices in model.mesh_vert (and so in the GL context, which
        # always gets a chunk right after it is written); chunks before the onset never move.
        self._chunk_t = np.zeros(len(src))
        self._chunk_still = np.array([bool(np.all(deform.still(mesh.path_s[idx]))) for idx in src])
        self._shown: np.ndarray | None = None

    def _init_portals(self, deform: Deformation) -> None:
        """Portals: the rings between main-lumen chunks. The drawn main wall is a closed tube, so a
        ray from a camera inside it reaches the wall beyond a ring only through that ring's disk;
        a chunk beyond a ring is culled when its bounding sphere misses the cone from the camera
        through the disk. A branch is reached only through its mouth: it counts as lying over
        the stretch of the main lumen its vertices face (its zone, padded); rings with a mouth
        between them and the camera are not used (the joint of branch and main wall may leak)."""
        lumen, mesh = self.lumen, self.mesh
        main = lumen.main
        self._portal_i = mesh.portals
        self._portal_s = main.s[mesh.portals]
        self._portal_tan = main.tangent[mesh.portals]
        # Drawn ring radii (the contact balls are smaller on a domed end, see anatomy._domed).
        self._portal_rest_r, self._portal_ps = main.radius[mesh.portals], main.path_offset + self._portal_s
        self._cam_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "tip")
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
        # First sample of each tube in `wall_state` (tubes concatenated in order, main first).
        if next(iter(lumen.tubes)) != "main" or list(zones) != list(lumen.tubes)[1:]:
            raise RuntimeError("the main lumen must be the first tube")
        self._tube_starts = np.cumsum([0] + [len(t.s) for t in lumen.tubes.values()])[:-1]
        self._main_s = main.s
        self._samples = lumen.samples()
        self._samples_ps = np.concatenate([t.path_offset + t.s for t in lumen.tubes.values()])

    # ------------------------------------------------------------------ state updates
    def set_time(self, wall_t: float) -> None:
        """Deform the wall (and move the landmarks with it) to time wall_t.

        The env re-shapes the wall every few steps (`wall_t` is held in between). The vertices
        are computed and uploaded at the next render, for the chunks in view only; a chunk out of
        view keeps its older shape until it comes into view (it is neither drawn nor touched by
        the contact model, which uses `wall_state`).
        """
        self.wall_t = wall_t
        if len(self._lm_mocap):
            ps = self._lm_ps
            scale = self.deform.radius_scale(ps, wall_t)[:, None]
            c = self._lm_centre
            self.data.mocap_pos[self._lm_mocap] = c + (self._lm_position - c) * scale + self.deform.offset(ps, wall_t)

    def set_tip(self, position: np.ndarray, frame: np.ndarray) -> None:
        mid = self._mocap["tip"]
        self.data.mocap_pos[mid] = position
        self.data.mocap_quat[mid] = _quat_from_frame(frame)

    def place_occluder(self, name: str, position: np.ndarray, size: float | None = None) -> None:
        gid = self._geom_ids[name]
        self.data.mocap_pos[self._mocap[name]] = position
        self.model.geom_rgba[gid, 3] = self._occluder_alpha[name]
        if size is not None:
            self.model.geom_size[gid, 0] = size

    def hide_occluders(self) -> None:
        # A fully transparent geom is skipped by mjv_updateScene: hidden occluders cost nothing.
        self.model.geom_rgba[self._occluder_gids, 3] = 0.0

    # ------------------------------------------------------------------ rendering
    def _ensure_renderer(self) -> mujoco.Renderer:
        # Created on first use so vector-env workers each open their own GL context.
        if self._renderer is None:
            # max_geom: MjvScene preallocates per geom; the default 10000 costs ~40 ms a reset.
            # LP_NUM_THREADS=0 (read by Mesa's llvmpipe when the first context opens the display):
            # rasterise in the calling thread. At 128x128 its worker threads cost more in
            # synchronisation than they save (measured: 0.8 ms vs 1.8 ms a frame on 2 cores).
            with _defaults_while(LP_NUM_THREADS="0"):
                self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size,
                                                 max_geom=self.model.ngeom + 8)
        return self._renderer

    def chunks_in_view(self, portals: bool = True) -> np.ndarray:
        """Which wall chunks can have a pixel: the bounding sphere is inside the camera's view
        cone and (with `portals`) inside the cone through every ring between camera and chunk
        (see `_init_portals`)."""
        pos = self.data.cam_xpos[self._cam_id]
        fwd = -self.data.cam_xmat[self._cam_id].reshape(3, 3)[:, 2]
        self.wall_state()  # the chunks' current centres
        axes, sins, beyond = fwd[None], np.array([np.sin(_CULL_HALF_ANGLE)]), None
        if portals and len(self._portal_i):
            got = self._portal_cones(pos)
            if got is not None:
                paxes, psins, beyond = got
                axes, sins = np.concatenate([axes, paxes]), np.concatenate([sins, psins])
        inside = _in_cones(self._chunk_centre_t, self._chunk_bound, pos, axes, sins)
        show = inside[:, 0]
        if beyond is not None:
            show &= ~(beyond & ~inside[:, 1:]).any(1)
        return show

    def _portal_cones(self, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(axes, sines of the half-angles, chunk-beyond-ring mask) of the usable rings."""
        centres, radii = self.wall_state()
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

    def _prepare_wall(self, renderer: mujoco.Renderer) -> None:
        """Re-shape and re-upload the stale chunks in view; draw only the chunks in view."""
        show = self.chunks_in_view(self.portal_cull) if self.partial_upload else np.ones(len(self._chunk_t), bool)
        stale = show & (self._chunk_t != self.wall_t) & ~self._chunk_still
        if self._shown is None or not np.array_equal(show, self._shown):
            self.model.geom_group[self._chunk_geoms] = np.where(show, 0, _HIDDEN_GROUP)
            self._shown = show
        if not stale.any():
            return
        rows = np.repeat(stale, self._chunk_nvert)
        deform, t = self.deform, self.wall_t
        s = self._row_s[rows]
        self.model.mesh_vert[rows] = (self._row_c[rows] + deform.offset_along(s, t)[:, None] * self._row_d[rows]
                                      + self._row_q[rows] * deform.radius_scale(s, t)[:, None])
        self._chunk_t[stale] = t
        renderer._gl_context.make_current()
        for c in np.flatnonzero(stale):
            mujoco.mjr_uploadMesh(self.model, renderer._mjr_context, self._chunk_meshes[c])

    def _prepare(self) -> mujoco.Renderer:
        r = self._ensure_renderer()
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self._prepare_wall(r)
        r.update_scene(self.data, camera="tip")
        return r

    def render(self) -> np.ndarray:
        return self._prepare().render()

    def render_annotations(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel class (SEG_*) and depth (mm) of the current view, for the annotator."""
        r = self._prepare()
        r.enable_segmentation_rendering()
        seg = r.render()[..., 0]
        r.disable_segmentation_rendering()
        r.enable_depth_rendering()
        depth = r.render().copy()
        r.disable_depth_rendering()
        out = np.full(seg.shape, SEG_NONE, np.uint8)
        out[np.isin(seg, self._chunk_geoms)] = SEG_WALL
        if len(self._branch_geoms):
            out[np.isin(seg, self._branch_geoms)] = SEG_BRANCH
        for k, lm in enumerate(self.lumen.landmarks):
            out[seg == self._geom_ids[f"lm{k}"]] = SEG_TARGET if lm.is_target else SEG_DISTRACTOR
        for name, gid in self._geom_ids.items():
            if name.startswith(("bubble", "debris")):
                out[seg == gid] = SEG_OCCLUDER
        return out, depth

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ geometry at time t
    def wall_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Centreline samples (displaced) and contact-ball radii (Tube.balls) of all tubes at the wall time."""
        if self._wall_state_t != self.wall_t:
            ps, (centres, radii) = self._samples_ps, self._samples
            self._wall_state = (centres + self.deform.offset(ps, self.wall_t),
                                radii * self.deform.radius_scale(ps, self.wall_t))
            self._wall_state_t = self.wall_t
            # The rings between main chunks as drawn now (padded a little), for `chunks_in_view`.
            self._portal_c = self._wall_state[0][self._portal_i]
            self._portal_r = self._portal_rest_r * self.deform.radius_scale(self._portal_ps, self.wall_t) + 0.05
            self._chunk_centre_t = self._chunk_centre + self.deform.offset(self._chunk_mid_s, self.wall_t)
        return self._wall_state

    def landmark_position(self, k: int) -> np.ndarray:
        return self.data.mocap_pos[self._mocap[f"lm{k}"]].copy()


__all__ = ["HALF_FOV_DEG", "Scene", "LumenMesh", "mucosa_texture"]
