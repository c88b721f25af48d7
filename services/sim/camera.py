"""Eye-in-hand camera rendering for the simulation (Sec. 3.1, Table A.4).

Renders the PyBullet scene from the camera frame c (OpenCV convention) with the
pinhole intrinsics (3.1)-(3.5) of ``models.params.CAMERA`` (or a scaled copy), and
returns a BGR image as OpenCV expects it. Two backends:

* ``"tiny"`` (default): PyBullet's CPU TinyRenderer on the physics client itself.
* ``"egl"``: PyBullet's EGL plugin (hardware OpenGL; on a machine without a GPU Mesa's
  llvmpipe). It needs three work-arounds, all measured with pybullet 3.2.7 and Mesa 22.3:

  1. The plugin only draws bodies created *after* it was loaded into a client, and
     ``World`` builds its scene at construction. The renderer therefore keeps a
     **mirror client** (``p.DIRECT``, plugin loaded first) holding one visual-only body
     per visual shape of the physics client, and copies the link poses over before
     every frame (< 1 ms). Textures cannot be read back from PyBullet, so textured
     bodies are named explicitly (``textures``); by default a grasp-object OBJ of
     ``services.sim.object_assets`` (nominal or an episode's marker print) gets its
     marker atlas. A source body that appears, disappears or shows another visual
     (the object rebuilt for an episode's print, issue 13; PyBullet reuses freed body
     ids, so ids alone do not tell) is re-mirrored at the next frame. Its old mirror
     bodies are *parked* out of every view (``EGL_PARKING``) and reused when the same
     visual comes back, never removed: with the plugin, a mesh first loaded after a
     ``removeBody`` renders without its texture, and rebuilding the mirror with
     ``resetSimulation`` reloads the textures, which the plugin never frees (+1.3 MB
     per rebuild); measured with pybullet 3.2.7.
  2. The plugin renders into a fixed 1024 x 768 pbuffer and *nearest-neighbour
     resamples* larger requests (1024 rows from 768: a 0.33 px mean shift and
     +-0.375 px jitter in v). It is therefore asked for tiles of at most 1024 x 768
     pixels, each with its own principal point, which it returns unresampled.
  3. The EGL config has a 16-bit depth buffer. With near = 0.02 m the depth step at
     0.9 m is ~0.6 mm, larger than the 0.1 mm lift of the marker quads over the
     object's top face (``object_assets.LIFT``): the markers z-fight (the "textures
     rendered white" of the first probe). The frame is rendered in two depth passes
     that are composited per pixel: ``[near, z_a]`` for what lies in front of the
     textured bodies (fingertips at ~0.12 m) and ``[z_a, far]`` for the textured
     bodies and everything behind, where z_a is just in front of their bounding
     boxes; the step at 1 m is then ~0.02 mm.

  4. Unloading the plugin from one client changes what the other mirrors of the same
     process draw (7399 of 65536 pixels of a 256^2 frame, measured): a process keeps
     one mirror in use (the sim's world, or the render worker's,
     ``services.sim.render_worker``) and closes it last.

  Lighting differs slightly from the TinyRenderer's (the plugin uses its own shading
  model; ambient/diffuse coefficients are ignored), the background is light
  grey-blue; the markers stay black on white.

Pixel convention: ``models.camera.opengl_projection_matrix`` with ``renderer="tiny"``
resp. ``"opengl"``; tests/test_sim_camera.py checks that rendered marker corners
land within 1 px of their projection (3.1)-(3.5) for both backends.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import math
import os
import sys
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import pybullet as pb
from scipy.spatial.transform import Rotation

from models.camera import opengl_projection_matrix, project, pybullet_view_matrix
from models.params import CameraIntrinsics

CAMERA_NEAR, CAMERA_FAR = 0.02, 5.0  # [m] clipping distances of the renderer
Backend = Literal["tiny", "egl"]
BACKENDS: tuple[str, ...] = ("tiny", "egl")
# Light: mostly ambient so that the markers keep a high contrast at any tilt.
LIGHT = {"lightDirection": [0.3, 0.2, 1.0], "lightAmbientCoeff": 0.6,
         "lightDiffuseCoeff": 0.4, "lightSpecularCoeff": 0.0}
EGL_MAX_TILE = (1024, 768)  # [px] (width, height) of the EGL plugin's pbuffer
EGL_DEPTH_SPLIT_MARGIN = 0.01  # [m] split plane in front of the textured bodies' boxes
EGL_APT_PACKAGES = ("libegl1", "libgl1-mesa-dri", "libegl-mesa0")
EGL_PARKING = (0.0, 0.0, -1000.0)  # [m] where the mirror keeps the bodies it no longer shows


def paint_over_points(image: np.ndarray, points_camera: np.ndarray,
                      intrinsics: CameraIntrinsics, colour: tuple[int, int, int] = (128, 128, 128),
                      margin_px: int = 4) -> bool:
    """Fill the bounding box of the projected points with a flat colour, in place.

    ``points_camera`` (N, 3) [m] in the OpenCV camera frame, e.g. the corners of the
    object's boxes (its markers lie inside them). The box grows by ``margin_px``
    [px] and is clipped to the image. A point behind the camera makes the projection
    unbounded: then the whole image is painted. Returns True when any pixel was painted.
    """
    px = project(np.asarray(points_camera, dtype=float).reshape(-1, 3), intrinsics)
    h, w = image.shape[:2]
    if not np.all(np.isfinite(px)):
        image[...] = colour
        return True
    u0, v0 = np.floor(px.min(axis=0)).astype(int) - margin_px
    u1, v1 = np.ceil(px.max(axis=0)).astype(int) + margin_px
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1 + 1, w), min(v1 + 1, h)
    if u0 >= u1 or v0 >= v1:
        return False
    image[v0:v1, u0:u1] = colour
    return True


class RendererUnavailableError(RuntimeError):
    """The requested rendering backend cannot run on this machine."""


def render_bgr(client: int, transform_camera_to_base: np.ndarray,
               intrinsics: CameraIntrinsics) -> np.ndarray:
    """BGR image (H, W, 3) uint8 seen from H_0^c (OpenCV camera axes), TinyRenderer.

    A pixel (u, v) of the result shows the point that projects to (u, v) by (3.1)-(3.5)
    with ``intrinsics``.
    """
    view = pybullet_view_matrix(transform_camera_to_base)
    proj = opengl_projection_matrix(intrinsics, CAMERA_NEAR, CAMERA_FAR)
    _, _, rgba, _, _ = pb.getCameraImage(
        intrinsics.width, intrinsics.height, viewMatrix=view, projectionMatrix=proj,
        renderer=pb.ER_TINY_RENDERER, flags=pb.ER_NO_SEGMENTATION_MASK, shadow=0,
        physicsClientId=client, **LIGHT)
    img = np.asarray(rgba, dtype=np.uint8).reshape(intrinsics.height, intrinsics.width, 4)
    return np.ascontiguousarray(img[:, :, 2::-1])


class Renderer:
    """Camera renderer for one physics client with a selectable backend.

    ``Renderer(client).render_bgr(H_0^c, K)`` equals the module-level
    :func:`render_bgr`; ``Renderer(client, "egl")`` renders through the EGL plugin
    (see the module docstring) and raises :class:`RendererUnavailableError` if the
    plugin cannot be loaded. ``textures`` maps body ids of ``client`` to texture image
    files (EGL only, see above).
    """

    def __init__(self, client: int, backend: Backend = "tiny",
                 textures: Mapping[int, str | Path] | None = None) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.client = client
        self.backend: Backend = backend
        self._egl: EglMirror | None = None
        if backend == "egl":
            self._egl = EglMirror(textures)
            self._egl._refresh(LiveScene(client))

    def render_bgr(self, transform_camera_to_base: np.ndarray,
                   intrinsics: CameraIntrinsics) -> np.ndarray:
        """BGR image (H, W, 3) uint8 seen from H_0^c with the pinhole model (3.1)-(3.5)."""
        if self._egl is None:
            return render_bgr(self.client, transform_camera_to_base, intrinsics)
        return self._egl.render_bgr(LiveScene(self.client), transform_camera_to_base,
                                    intrinsics)

    def close(self) -> None:
        """Release the EGL mirror client (no-op for ``"tiny"``)."""
        if self._egl is not None:
            self._egl.close()
            self._egl = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------ EGL
@contextlib.contextmanager
def _quiet_stdout() -> Iterator[None]:
    """Silence the plugin's C-level prints (GL strings) on file descriptor 1."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _matrix(position, quat_xyzw) -> np.ndarray:
    H = np.eye(4)
    H[:3, :3] = Rotation.from_quat(quat_xyzw).as_matrix()
    H[:3, 3] = position
    return H


def _source_visuals(client: int) -> dict[int, tuple]:
    """Body id -> its visual shape data (``getVisualShapeData``), every body of ``client``
    (~0.2 ms for the cell)."""
    out = {}
    for k in range(pb.getNumBodies(physicsClientId=client)):
        body = pb.getBodyUniqueId(k, physicsClientId=client)
        out[body] = tuple(pb.getVisualShapeData(body, physicsClientId=client))
    return out


class LiveScene:
    """What the EGL mirror reads of a physics client, read from the client itself."""

    def __init__(self, client: int) -> None:
        self.client = client

    def visuals(self) -> dict[int, tuple]:
        """Body id -> its visual shape rows (``getVisualShapeData``)."""
        return _source_visuals(self.client)

    def base_inertial(self, body: int) -> np.ndarray:
        """H of the body's base COM frame in its link frame (``getDynamicsInfo``)."""
        return _matrix(*pb.getDynamicsInfo(body, -1, physicsClientId=self.client)[3:5])

    def link_pose(self, body: int, link: int) -> tuple[tuple, tuple]:
        """(position, quaternion xyzw) of a link's frame; link -1: the base's COM frame."""
        if link == -1:
            return pb.getBasePositionAndOrientation(body, physicsClientId=self.client)
        state = pb.getLinkState(body, link, computeForwardKinematics=True,
                                physicsClientId=self.client)
        return state[4], state[5]

    def aabb(self, body: int) -> tuple[tuple, tuple]:
        """(low, high) corners [m] of the body base's bounding box."""
        return pb.getAABB(body, -1, physicsClientId=self.client)


@dataclass(frozen=True)
class SceneSnapshot:
    """A physics client's visual scene at one instant, as plain picklable data: what a
    render worker in another process needs to draw the frame (issue 15). Rendering a
    snapshot gives the same pixels as rendering the live client it was taken from."""

    visual_rows: dict[int, tuple]  # body -> getVisualShapeData rows
    base_inertials: dict[int, np.ndarray]  # body -> H of the base COM in the link frame
    poses: dict[tuple[int, int], tuple[tuple, tuple]]  # (body, link) -> (pos, quat xyzw)
    aabbs: dict[int, tuple[tuple, tuple]]  # body -> base bounding box

    @classmethod
    def capture(cls, client: int) -> SceneSnapshot:
        """The snapshot of ``client`` now (~1 ms for the cell)."""
        live = LiveScene(client)
        rows = live.visuals()
        links = {(body, shape[1]) for body, shapes in rows.items() for shape in shapes}
        return cls(visual_rows=rows,
                   base_inertials={b: live.base_inertial(b) for b in rows},
                   poses={key: live.link_pose(*key) for key in sorted(links)},
                   aabbs={b: live.aabb(b) for b in rows})

    def visuals(self) -> dict[int, tuple]:
        return self.visual_rows

    def base_inertial(self, body: int) -> np.ndarray:
        return self.base_inertials[body]

    def link_pose(self, body: int, link: int) -> tuple[tuple, tuple]:
        return self.poses[(body, link)]

    def aabb(self, body: int) -> tuple[tuple, tuple]:
        return self.aabbs[body]


Scene = LiveScene | SceneSnapshot


def _default_texture(shapes: tuple) -> Path | None:
    """The marker atlas of a body whose visual is a grasp-object OBJ (nominal or an
    episode's print, ``object_assets.texture_for_mesh``), else None."""
    from services.sim.object_assets import texture_for_mesh

    for shape in shapes:
        texture = texture_for_mesh(shape[4].decode()) if shape[4] else None
        if texture is not None:
            return texture
    return None


def _tiles(size: int, max_size: int) -> list[tuple[int, int]]:
    """(offset, length) of ceil(size / max_size) near-equal tiles covering [0, size)."""
    n = max(1, math.ceil(size / max_size))
    edges = [round(i * size / n) for i in range(n + 1)]
    return [(a, b - a) for a, b in zip(edges[:-1], edges[1:], strict=True)]


class EglMirror:
    """A visual-only copy of a physics client's scene, rendered by the EGL plugin.

    It follows a :data:`Scene`: the live client (:class:`LiveScene`) or a snapshot of
    it taken in another process (:class:`SceneSnapshot`); both give the same pixels.
    """

    def __init__(self, textures: Mapping[int, str | Path] | None = None) -> None:
        spec = importlib.util.find_spec("eglRenderer")
        if spec is None or spec.origin is None:
            raise RendererUnavailableError("this pybullet build has no eglRenderer module")
        self.client = pb.connect(pb.DIRECT)
        with _quiet_stdout():
            self.plugin = pb.loadPlugin(spec.origin, "_eglRendererPlugin",
                                        physicsClientId=self.client)
        if self.plugin < 0:
            pb.disconnect(physicsClientId=self.client)
            raise RendererUnavailableError(
                "PyBullet could not load the EGL renderer plugin; install the Debian "
                f"packages {' '.join(EGL_APT_PACKAGES)}")
        self._textures = dict(textures) if textures is not None else None
        self._visuals: dict[int, tuple] = {}  # source body -> its visual data, as mirrored
        # source body -> (pool key, [(link, mirror body)]); parked mirrors by pool key
        self._mirrors: dict[int, tuple[tuple, list[tuple[int, int]]]] = {}
        self._parked: dict[tuple, list[list[tuple[int, int]]]] = {}
        self._base_inertial: dict[int, np.ndarray] = {}  # source body: COM -> link frame
        self._loaded: dict[bytes, int] = {}  # texture file digest -> mirror texture id
        self.focus_bodies: list[int] = []  # the textured source bodies
        self._first_frame = True

    def _texture_of(self, body: int, shapes: tuple) -> Path | None:
        if self._textures is not None:
            texture = self._textures.get(body)
            return None if texture is None else Path(texture)
        return _default_texture(shapes)

    def _refresh(self, scene: Scene) -> None:
        """Follow the source's bodies (module docstring, item 1): park the mirrors of
        bodies that are gone or show another visual, mirror new ones (a parked set with
        the same visual and texture if there is one)."""
        visuals = scene.visuals()
        if visuals == self._visuals:
            return
        for body in [b for b in self._mirrors if visuals.get(b) != self._visuals[b]]:
            key, items = self._mirrors.pop(body)
            for _, mirror in items:
                pb.resetBasePositionAndOrientation(mirror, EGL_PARKING, [0.0, 0.0, 0.0, 1.0],
                                                   physicsClientId=self.client)
            self._parked.setdefault(key, []).append(items)
            self._base_inertial.pop(body, None)
        for body, shapes in visuals.items():
            if body not in self._mirrors:
                self._mirror(scene, body, shapes)
        self._visuals = visuals
        self.focus_bodies = sorted(b for b in self._mirrors
                                   if self._texture_of(b, visuals[b]) is not None)

    def _mirror(self, scene: Scene, body: int, shapes: tuple) -> None:
        """The mirror bodies of source ``body``: one visual-only body per visual shape."""
        texture = self._texture_of(body, shapes)
        key = (tuple(shape[1:8] for shape in shapes), None if texture is None else str(texture))
        pool = self._parked.get(key)
        items = pool.pop() if pool else [self._mirror_shape(shape, texture) for shape in shapes]
        self._mirrors[body] = (key, items)
        if any(link == -1 for link, _ in items):
            self._base_inertial[body] = np.linalg.inv(scene.base_inertial(body))

    def _mirror_shape(self, shape: tuple, texture: Path | None) -> tuple[int, int]:
        """(link, mirror body) of one visual shape (``getVisualShapeData`` row)."""
        c = self.client
        _, link, gtype, dims, fname, pos, orn, rgba = shape[:8]
        kw: dict = {"shapeType": gtype, "rgbaColor": rgba, "visualFramePosition": pos,
                    "visualFrameOrientation": orn, "physicsClientId": c}
        if gtype == pb.GEOM_BOX:
            kw["halfExtents"] = [d / 2 for d in dims]
        elif gtype == pb.GEOM_SPHERE:
            kw["radius"] = dims[0]
        elif gtype in (pb.GEOM_CYLINDER, pb.GEOM_CAPSULE):
            kw["length"], kw["radius"] = dims[0], dims[1]
        elif gtype == pb.GEOM_MESH:
            kw["fileName"], kw["meshScale"] = fname.decode(), list(dims)
        else:
            raise RendererUnavailableError(
                f"EGL mirror: unsupported visual geometry type {gtype}")
        visual = pb.createVisualShape(**kw)
        mirror = pb.createMultiBody(baseMass=0.0, baseVisualShapeIndex=visual,
                                    physicsClientId=c)
        if texture is not None:
            # one texture per content: every print folder holds the same atlas, and a
            # loaded texture is never freed
            digest = hashlib.sha1(texture.read_bytes()).digest()
            if digest not in self._loaded:
                self._loaded[digest] = pb.loadTexture(str(texture), physicsClientId=c)
            pb.changeVisualShape(mirror, -1, textureUniqueId=self._loaded[digest],
                                 rgbaColor=rgba, physicsClientId=c)
        return link, mirror

    def _sync(self, scene: Scene) -> None:
        """Copy the link frames of the scene onto the mirror bodies."""
        self._refresh(scene)
        for body, (_, items) in self._mirrors.items():
            for link, mirror in items:
                pos, orn = scene.link_pose(body, link)
                if link == -1:
                    H = _matrix(pos, orn) @ self._base_inertial[body]  # COM -> link frame
                    pos, orn = H[:3, 3], Rotation.from_matrix(H[:3, :3]).as_quat()
                pb.resetBasePositionAndOrientation(mirror, list(pos), list(orn),
                                                   physicsClientId=self.client)

    def _split_depth(self, scene: Scene, transform_camera_to_base: np.ndarray) -> float | None:
        """z_a [m]: just in front of the textured bodies' boxes, or None (one pass)."""
        zmin = math.inf
        H_cb = np.linalg.inv(transform_camera_to_base)
        for body in self.focus_bodies:
            lo, hi = scene.aabb(body)
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                for z in (lo[2], hi[2])])
            zmin = min(zmin, float((corners @ H_cb[:3, :3].T + H_cb[:3, 3])[:, 2].min()))
        z_a = zmin - EGL_DEPTH_SPLIT_MARGIN
        return z_a if CAMERA_NEAR < z_a < CAMERA_FAR else None

    def _render_pass(self, view: list[float], intrinsics: CameraIntrinsics, near: float,
                     far: float) -> tuple[np.ndarray, np.ndarray]:
        """(RGBA (H, W, 4), depth buffer (H, W)) of one depth range, tile by tile."""
        K = intrinsics
        rgba = np.empty((K.height, K.width, 4), dtype=np.uint8)
        depth = np.empty((K.height, K.width), dtype=np.float32)
        for y0, h in _tiles(K.height, EGL_MAX_TILE[1]):
            for x0, w in _tiles(K.width, EGL_MAX_TILE[0]):
                tile = replace(K, cx=K.cx - x0, cy=K.cy - y0, width=w, height=h)
                proj = opengl_projection_matrix(tile, near, far, renderer="opengl")
                with _quiet_stdout() if self._first_frame else contextlib.nullcontext():
                    _, _, px, zb, _ = pb.getCameraImage(
                        w, h, viewMatrix=view, projectionMatrix=proj,
                        renderer=pb.ER_BULLET_HARDWARE_OPENGL,
                        flags=pb.ER_NO_SEGMENTATION_MASK, shadow=0,
                        physicsClientId=self.client, **LIGHT)
                rgba[y0:y0 + h, x0:x0 + w] = np.asarray(px, dtype=np.uint8).reshape(h, w, 4)
                depth[y0:y0 + h, x0:x0 + w] = np.asarray(zb, dtype=np.float32).reshape(h, w)
        return rgba, depth

    def render_bgr(self, scene: Scene, transform_camera_to_base: np.ndarray,
                   intrinsics: CameraIntrinsics) -> np.ndarray:
        """BGR image (H, W, 3) uint8 of ``scene`` seen from H_0^c (3.1)-(3.5)."""
        self._sync(scene)
        view = pybullet_view_matrix(transform_camera_to_base)
        z_a = self._split_depth(scene, transform_camera_to_base)
        if z_a is None:
            rgba, _ = self._render_pass(view, intrinsics, CAMERA_NEAR, CAMERA_FAR)
        else:
            rgba, _ = self._render_pass(view, intrinsics, z_a, CAMERA_FAR)
            front, depth = self._render_pass(view, intrinsics, CAMERA_NEAR, z_a)
            hit = depth < 1.0  # something in front of z_a covers the pixel
            rgba[hit] = front[hit]
        self._first_frame = False
        return np.ascontiguousarray(rgba[:, :, 2::-1])

    def close(self) -> None:
        """Unload the plugin and disconnect the mirror client."""
        with _quiet_stdout():
            pb.unloadPlugin(self.plugin, physicsClientId=self.client)
            pb.disconnect(physicsClientId=self.client)
