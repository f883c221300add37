"""The MuJoCo scene: lumen mesh, mucosa material, tip camera and spotlight, landmarks, lens debris.

Built with MjSpec from the `Lumen` data. Kept cheap to render on a CPU (DESIGN.md section 2):
no shadows, no MSAA, an offscreen buffer of exactly the image size, and 2-5k triangles.
Deformation moves the mesh vertices and re-uploads them to the GL context. The wall is the
chunked `lumen_mesh.LumenMesh`, each chunk its own MuJoCo mesh: a frame draws and re-uploads
only the chunks that can be in the camera's view cone (`view_culling.ViewCuller`), so what is
drawn is exactly the full deformed wall at the current time.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from collections.abc import Iterable, Iterator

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

from .anatomy import Lumen  # noqa: E402
from .deformation import Deformation  # noqa: E402
from .lumen_mesh import LumenMesh  # noqa: E402
from .optics import HALF_FOV_DEG  # noqa: E402
from .procedures import Appearance  # noqa: E402
from .texture import TEX_SIZE, mucosa_texture  # noqa: E402
from .view_culling import ViewCuller  # noqa: E402

N_BUBBLES = 3
N_DEBRIS = 2
_HIDDEN_GROUP = 5  # a geom group the default mjvOption does not draw

# Segmentation classes returned by `Scene.render_annotations` (per pixel). SEG_BRANCH: the wall of
# the side branch that holds the instructed target (the "{where} calyx"); main-lumen targets have none.
SEG_WALL, SEG_TARGET, SEG_DISTRACTOR, SEG_OCCLUDER, SEG_BRANCH, SEG_NONE = 0, 1, 2, 3, 4, 255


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


@functools.cache
def _owned_gl_context(cls: type) -> type:
    """`cls` (`mujoco.GLContext`, the backend MUJOCO_GL chose) without a finaliser of its own, so that
    under cyclic garbage collection `_TipRenderer` still frees its MjrContext inside the live GL
    context before freeing that. Made on first use: with MUJOCO_GL=disable there is no GLContext."""
    return type(f"_Owned{cls.__name__}", (cls,), {"__del__": lambda self: None})


class _TipRenderer:
    """Offscreen RGB, segmentation and depth renders of one camera, with mesh re-upload.

    What `mujoco.Renderer` does, through MuJoCo's public classic-rendering API (`mujoco.GLContext`,
    `MjrContext`, `mjv_updateScene`, `mjr_render`, `mjr_readPixels`): `mujoco.Renderer` keeps its
    GL context and MjrContext private, and `mjr_uploadMesh` needs both (the context current).
    """

    def __init__(self, model: mujoco.MjModel, size: int, max_geom: int, camera: str):
        self._gl = self._con = None  # for close() if this fails half-way
        self._model = model
        self._scn = mujoco.MjvScene(model=model, maxgeom=max_geom)
        self._opt = mujoco.MjvOption()
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        if self._cam.fixedcamid < 0:
            raise ValueError(f"no camera {camera!r} in the model")
        self._rect = mujoco.MjrRect(0, 0, size, size)
        self._gl = _owned_gl_context(mujoco.GLContext)(size, size)
        self._gl.make_current()
        self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        # Metric depth from the depth buffer (reversed Z: window depth = NDC depth): the float32
        # glFrustum terms of the camera's near and far planes, then the projection undone in float64.
        extent = model.stat.extent
        znear, zfar = np.float32(model.vis.map.znear * extent), np.float32(model.vis.map.zfar * extent)
        c = -(zfar + znear) / (zfar - znear)
        d = -(np.float32(2) * zfar * znear) / (zfar - znear)
        self._depth_c, self._depth_d = np.float32(-0.5) * c - np.float32(0.5), np.float32(-0.5) * d

    def upload_meshes(self, mesh_ids: Iterable[int]) -> None:
        """Send the meshes' current `model.mesh_vert` to the GL context."""
        self._gl.make_current()
        for i in mesh_ids:
            mujoco.mjr_uploadMesh(self._model, self._con, i)

    def update_scene(self, data: mujoco.MjData) -> None:
        mujoco.mjv_updateScene(
            self._model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value, self._scn
        )

    def _draw(self, rgb: np.ndarray | None, depth: np.ndarray | None, ids: bool) -> None:
        """Draw the scene (segment ids as colours with `ids`) and read it back, bottom row first."""
        flags = self._scn.flags
        saved = flags.copy()
        try:
            if ids:
                flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
            self._gl.make_current()
            mujoco.mjr_render(self._rect, self._scn, self._con)
            mujoco.mjr_readPixels(rgb, depth, self._rect, self._con)
        finally:
            np.copyto(flags, saved)

    def rgb(self) -> np.ndarray:
        """HxWx3 uint8 image."""
        buf = np.empty((self._rect.height, self._rect.width, 3), np.uint8)
        self._draw(buf, None, ids=False)
        return np.flipud(buf).copy()

    def segmentation_and_depth(self) -> tuple[np.ndarray, np.ndarray]:
        """HxW int32 id of the object drawn at each pixel (geoms: the geom id; -1: none) and HxW
        float32 distance along the optical axis (model units), from one draw with segment colours
        (`mujoco.Renderer` draws its depth images so too: more accurate far away)."""
        rgb = np.empty((self._rect.height, self._rect.width, 3), np.uint8)
        depth = np.empty((self._rect.height, self._rect.width), np.float32)
        self._draw(rgb, depth, ids=True)
        img = rgb.astype(np.uint32)
        segid = img[..., 0] + img[..., 1] * (2**8) + img[..., 2] * (2**16)  # segid + 1, 0: background
        geoms = [g for g in self._scn.geoms[: self._scn.ngeom] if g.segid != -1]
        objid = np.full(self._scn.ngeom + 1, -1, np.int32)
        objid[np.array([g.segid + 1 for g in geoms], np.int32)] = np.array([g.objid for g in geoms], np.int32)
        metric = (self._depth_d / (depth.astype(np.float64) + self._depth_c)).astype(np.float32)
        return np.flipud(objid[segid]).copy(), np.flipud(metric).copy()

    def close(self) -> None:
        if self._con is not None:
            self._gl.make_current()  # the MjrContext's GL objects live in it
            self._con.free()
            self._con = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self, _exiting=sys.is_finalizing) -> None:
        # At interpreter exit the GL display (every context in it) and the modules may be gone
        # before this runs (hence the bound default).
        if not _exiting():
            self.close()


class Scene:
    """Compiled model, data and a lazily created offscreen renderer (one per process)."""

    def __init__(
        self, lumen: Lumen, app: Appearance, deform: Deformation, rng: np.random.Generator, image_size: int
    ):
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

        tex = spec.add_texture(
            name="mucosa", type=mujoco.mjtTexture.mjTEXTURE_2D, width=TEX_SIZE, height=TEX_SIZE, nchannel=3
        )
        tex.data = mucosa_texture(app, rng).tobytes()
        mat = spec.add_material(
            name="mucosa",
            specular=float(rng.uniform(*app.specular)),
            shininess=float(rng.uniform(*app.shininess)),
            reflectance=0.0,
        )
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "mucosa"

        verts = self.mesh.vertices(deform, 0.0)
        self._chunk_names = [f"lumen{c}" for c in range(len(self.mesh.chunks))]
        for name, (idx, faces) in zip(self._chunk_names, self.mesh.chunks, strict=True):
            spec.add_mesh(
                name=name,
                uservert=verts[idx].reshape(-1).tolist(),
                usernormal=(-self.mesh.radial[idx]).reshape(-1).tolist(),
                usertexcoord=self.mesh.texcoord[idx].reshape(-1).tolist(),
                userface=faces.reshape(-1).tolist(),
                inertia=mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL,
            )
            spec.worldbody.add_geom(
                name=name,
                type=mujoco.mjtGeom.mjGEOM_MESH,
                meshname=name,
                material="mucosa",
                contype=0,
                conaffinity=0,
                group=0,
            )

        tip = spec.worldbody.add_body(name="tip", mocap=True)
        tip.add_camera(name="tip", fovy=2 * HALF_FOV_DEG)
        tip.add_light(
            name="tip_light",
            type=mujoco.mjtLightType.mjLIGHT_SPOT,
            castshadow=False,
            dir=[0, 0, -1],
            pos=[0, 0, 0],
            range=1000.0,
            cutoff=75.0,
            exponent=3.0,
            attenuation=[0.15, 0.0, 0.0025],
            diffuse=[1.0, 0.97, 0.92],
            specular=[0.6, 0.6, 0.6],
            ambient=[0.02, 0.02, 0.02],
        )

        self.landmark_geoms: list[int] = []
        shape = {
            "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
            "box": mujoco.mjtGeom.mjGEOM_BOX,
            "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
        }[app.target_shape]
        for k, lm in enumerate(lumen.landmarks):
            body = spec.worldbody.add_body(name=f"lm{k}", mocap=True)
            rgb = np.array(app.target_rgb) * (1.0 if lm.is_target else rng.uniform(0.92, 1.08))
            body.add_geom(
                name=f"lm{k}",
                type=shape,
                size=[lm.size[1], lm.size[2], lm.size[0]],
                rgba=[*np.clip(rgb, 0, 1), 1.0],
                contype=0,
                conaffinity=0,
            )
        for k in range(N_BUBBLES):
            b = spec.worldbody.add_body(name=f"bubble{k}", mocap=True)
            b.add_geom(
                name=f"bubble{k}",
                type=mujoco.mjtGeom.mjGEOM_SPHERE,
                size=[0.5, 0, 0],
                rgba=[0.92, 0.95, 1.0, 0.22],
                contype=0,
                conaffinity=0,
            )
        for k in range(N_DEBRIS):
            b = spec.worldbody.add_body(name=f"debris{k}", mocap=True)
            b.add_geom(
                name=f"debris{k}",
                type=mujoco.mjtGeom.mjGEOM_ELLIPSOID,
                size=[0.6, 0.35, 0.25],
                rgba=[0.35, 0.22, 0.12, 1.0],
                contype=0,
                conaffinity=0,
            )

        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self._init_chunks(deform)
        self.culler = ViewCuller(lumen, self.mesh, deform)
        self._cam_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, "tip")
        self._samples = lumen.samples()  # the rest centreline samples and balls of `wall_state`
        self._samples_ps = np.concatenate([t.path_offset + t.s for t in lumen.tubes.values()])
        self._geom_ids = {
            name: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)
            for name in [f"lm{k}" for k in range(len(lumen.landmarks))]
            + [f"bubble{k}" for k in range(N_BUBBLES)]
            + [f"debris{k}" for k in range(N_DEBRIS)]
        }
        self._mocap = {
            name: self.model.body_mocapid[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)]
            for name in ["tip"]
            + [f"lm{k}" for k in range(len(lumen.landmarks))]
            + [f"bubble{k}" for k in range(N_BUBBLES)]
            + [f"debris{k}" for k in range(N_DEBRIS)]
        }
        self._occluder_alpha = {
            name: float(self.model.geom_rgba[gid, 3])
            for name, gid in self._geom_ids.items()
            if name.startswith(("bubble", "debris"))
        }
        self._occluder_gids = np.array([self._geom_ids[name] for name in self._occluder_alpha], int)
        lms = lumen.landmarks
        self._lm_mocap = np.array([self._mocap[f"lm{k}"] for k in range(len(lms))], int)
        self._lm_ps = np.array([lumen.tubes[lm.tube].path_offset + lm.s for lm in lms], float)
        self._lm_centre = np.array(
            [lumen.tubes[lm.tube].points[lumen.tubes[lm.tube].nearest(lm.position)[0]] for lm in lms], float
        ).reshape(-1, 3)
        self._lm_position = np.array([lm.position for lm in lms], float).reshape(-1, 3)
        self.data.mocap_quat[self._lm_mocap] = np.array([_quat_z_to(lm.normal) for lm in lms]).reshape(-1, 4)
        self._renderer: _TipRenderer | None = None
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
        self._chunk_geoms = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in self._chunk_names]
        )
        branch = self.lumen.target.tube
        self._branch_geoms = np.array(
            [
                g
                for g, (tube, _, _) in zip(self._chunk_geoms, self.mesh.chunk_span, strict=True)
                if tube == branch and branch != "main"
            ],
            int,
        )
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
        # Wall time of each chunk's vertices in model.mesh_vert (and so in the GL context, which
        # always gets a chunk right after it is written); chunks before the onset never move.
        self._chunk_t = np.zeros(len(src))
        self._chunk_still = np.array([bool(np.all(deform.still(mesh.path_s[idx]))) for idx in src])
        self._shown: np.ndarray | None = None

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
            self.data.mocap_pos[self._lm_mocap] = (
                c + (self._lm_position - c) * scale + self.deform.offset(ps, wall_t)
            )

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
    def _ensure_renderer(self) -> _TipRenderer:
        # Created on first use so vector-env workers each open their own GL context.
        if self._renderer is None:
            # max_geom: MjvScene preallocates per geom, so the default 10000 makes every reset slow.
            # LP_NUM_THREADS=0 (read by Mesa's llvmpipe when the first context opens the display):
            # rasterise in the calling thread. At small frames its worker threads cost more in
            # synchronisation than they save.
            with _defaults_while(LP_NUM_THREADS="0"):
                self._renderer = _TipRenderer(
                    self.model, self.image_size, max_geom=self.model.ngeom + 8, camera="tip"
                )
        return self._renderer

    def chunks_in_view(self, portals: bool = True) -> np.ndarray:
        """Which wall chunks can have a pixel from the tip camera (`view_culling.ViewCuller.in_view`;
        with `portals`, also culled behind the rings of the main lumen)."""
        pos = self.data.cam_xpos[self._cam_id]
        fwd = -self.data.cam_xmat[self._cam_id].reshape(3, 3)[:, 2]
        return self.culler.in_view(pos, fwd, *self.wall_state(), portals=portals)

    def _prepare_wall(self, renderer: _TipRenderer) -> None:
        """Re-shape and re-upload the stale chunks in view; draw only the chunks in view."""
        show = (
            self.chunks_in_view(self.portal_cull)
            if self.partial_upload
            else np.ones(len(self._chunk_t), bool)
        )
        stale = show & (self._chunk_t != self.wall_t) & ~self._chunk_still
        if self._shown is None or not np.array_equal(show, self._shown):
            self.model.geom_group[self._chunk_geoms] = np.where(show, 0, _HIDDEN_GROUP)
            self._shown = show
        if not stale.any():
            return
        rows = np.repeat(stale, self._chunk_nvert)
        deform, t = self.deform, self.wall_t
        s = self._row_s[rows]
        self.model.mesh_vert[rows] = (
            self._row_c[rows]
            + deform.offset_along(s, t)[:, None] * self._row_d[rows]
            + self._row_q[rows] * deform.radius_scale(s, t)[:, None]
        )
        self._chunk_t[stale] = t
        renderer.upload_meshes(self._chunk_meshes[c] for c in np.flatnonzero(stale))

    def _prepare(self) -> _TipRenderer:
        r = self._ensure_renderer()
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self._prepare_wall(r)
        r.update_scene(self.data)
        return r

    def render(self) -> np.ndarray:
        return self._prepare().rgb()

    def render_annotations(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel class (SEG_*) and depth (mm) of the current view, for the annotator."""
        r = self._prepare()
        seg, depth = r.segmentation_and_depth()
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
            self._wall_state = (
                centres + self.deform.offset(ps, self.wall_t),
                radii * self.deform.radius_scale(ps, self.wall_t),
            )
            self._wall_state_t = self.wall_t
            self.culler.set_wall(self._wall_state[0], self.wall_t)  # for `chunks_in_view`
        return self._wall_state

    def landmark_position(self, k: int) -> np.ndarray:
        return self.data.mocap_pos[self._mocap[f"lm{k}"]].copy()


__all__ = [
    "N_BUBBLES",
    "N_DEBRIS",
    "SEG_BRANCH",
    "SEG_DISTRACTOR",
    "SEG_NONE",
    "SEG_OCCLUDER",
    "SEG_TARGET",
    "SEG_WALL",
    "Scene",
]
