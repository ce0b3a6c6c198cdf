"""Offscreen frame rendering for one MuJoCo model, tuned for headless machines.

One :class:`FrameRenderer` per environment owns one ``mujoco.Renderer`` (one GL
context and one ``MjrContext``), reused for every frame. ``mujoco.Renderer``
makes its own context current before each draw, which is what keeps several
live renderers in one process correct; gymnasium's ``rgb_array`` viewer does
not, and with OSMesa it then returns frames of another env's scene
(``tests/test_render.py`` checks ours against a frame rendered alone).
"""

from __future__ import annotations

import atexit
import weakref

from dataclasses import dataclass

import numpy as np

from rlaif.envs.gl import GLBackendError, fix_message, import_mujoco, select_gl_backend

__all__ = ["RenderConfig", "FrameRenderer", "camera_matrix", "project_points"]


def camera_matrix(model, data, camera_id: int, height: int, width: int) -> np.ndarray:
    """The ``3 x 4`` matrix ``P`` that maps a world point ``x`` (metres) to the pixel ``(row, col) = (u / w, v / w)``
    with ``(u, v, w) = P @ [x, 1]`` in the *upright* ``height x width`` frames :class:`FrameRenderer` returns (pixel
    ``(i, j)`` covers ``[i, i + 1) x [j, j + 1)``): MuJoCo's pinhole camera (looking along its -z axis, +y up,
    ``cam_fovy`` the vertical field of view) at its pose in ``data`` (after ``mj_forward``), with the 180-degree
    rotation of cameras rolled upside-down folded in. No GL context is needed. Meta-World's corner cameras are fixed
    in the world and the same in every task, so one matrix per camera and frame size serves every state."""
    rot = np.asarray(data.cam_xmat[camera_id], dtype=np.float64).reshape(3, 3)  # columns: camera x, y, z in world
    pos = np.asarray(data.cam_xpos[camera_id], dtype=np.float64)
    focal = 0.5 * height / np.tan(np.radians(float(model.cam_fovy[camera_id])) / 2)
    # camera frame c = rot.T (x - pos); depth = -c_z; row = h/2 - f c_y / depth; col = w/2 + f c_x / depth
    extrinsic = np.concatenate([rot.T, (-rot.T @ pos)[:, None]], 1)  # 3 x 4: world -> camera frame
    # rotated by 180 degrees (image "up" below the horizon): row -> height - row, col -> width - col
    sign = -1.0 if rot[2, 1] < 0.0 else 1.0
    intrinsic = np.array([[0.0, -sign * focal, -0.5 * height], [sign * focal, 0.0, -0.5 * width], [0.0, 0.0, -1.0]])
    return intrinsic @ extrinsic


def project_points(matrix: np.ndarray, points) -> np.ndarray:
    """``(row, col)`` pixels ``[..., 2]`` of world points ``[..., 3]`` under :func:`camera_matrix`'s ``matrix``;
    points behind the camera are NaN."""
    pts = np.asarray(points, dtype=np.float64)
    uvw = pts @ matrix[:, :3].T + matrix[:, 3]
    w = np.where(uvw[..., 2:] > 1e-9, uvw[..., 2:], np.nan)
    return uvw[..., :2] / w


@dataclass
class RenderConfig:
    """Rendering quality switches.

    ``None`` resolves by backend: on OSMesa (CPU) shadows, reflections and
    multisampling are off, which cuts an 84x84 frame from ~75 ms to ~7 ms on a
    2-core CPU; on EGL/GLFW (GPU) they keep MuJoCo's model defaults.
    """

    shadows: bool | None = None
    """Draw shadows (a second depth pass per light)."""
    reflections: bool | None = None
    """Draw floor/table reflections (re-renders the scene mirrored)."""
    multisamples: int | None = None
    """Offscreen MSAA samples; the Meta-World model asks for 4."""

    def resolved(self, backend: str, model_samples: int) -> "RenderConfig":
        cheap = backend == "osmesa"
        return RenderConfig(
            shadows=(not cheap) if self.shadows is None else bool(self.shadows),
            reflections=(not cheap) if self.reflections is None else bool(self.reflections),
            multisamples=(0 if cheap else model_samples) if self.multisamples is None else int(self.multisamples),
        )


_LIVE: "weakref.WeakSet[FrameRenderer]" = weakref.WeakSet()
"""Renderers not yet closed: closed at interpreter exit, while the GL library is still loaded (otherwise
OSMesa's context finaliser runs after its library was torn down and prints an ignored AttributeError)."""


@atexit.register
def _close_live_renderers() -> None:
    for renderer in list(_LIVE):
        try:
            renderer.close()
        except Exception:  # exiting anyway: a renderer that fails to close must not hide the others
            pass


class FrameRenderer:
    """Renders upright ``uint8 [H, W, 3]`` frames of one model from one camera.

    Args:
        model: the ``mujoco.MjModel``; its offscreen sample count is set here.
        data: the ``mujoco.MjData`` whose state is drawn.
        camera: a camera name of the model.
        height, width: frame size in pixels.

    Keyword Args:
        config: quality switches (:class:`RenderConfig`).
        backend: GL backend (``None`` = auto, see :mod:`rlaif.envs.gl`).

    Upright: MuJoCo draws in the camera's frame, and Meta-World's corner cameras
    are rolled by about 180 degrees, so their raw frames are upside-down. A
    camera whose image "up" axis points below the horizon is rotated by 180
    degrees (a rotation, not a mirror flip, so left and right stay true).
    """

    def __init__(self, model, data, camera: str, height: int, width: int, *, config: RenderConfig | None = None,
                 backend: str | None = None) -> None:
        self.backend = select_gl_backend(backend)
        mujoco = import_mujoco(self.backend)
        self._mujoco = mujoco
        names = [model.camera(i).name for i in range(model.ncam)]
        if camera not in names:
            raise ValueError(f"unknown camera {camera!r}; this model's cameras are {names}")
        max_w, max_h = model.vis.global_.offwidth, model.vis.global_.offheight
        if width > max_w or height > max_h:
            raise ValueError(f"frame size {height}x{width} exceeds the model's offscreen buffer {max_h}x{max_w}")
        self.config = (config or RenderConfig()).resolved(self.backend, int(model.vis.quality.offsamples))
        model.vis.quality.offsamples = self.config.multisamples
        self.camera = camera
        self.camera_id = names.index(camera)
        self.height, self.width = height, width
        self._model, self._data = model, data
        self._renderer = None
        try:
            self._renderer = mujoco.Renderer(model, height, width)
            _LIVE.add(self)
        except Exception as exc:  # mujoco.FatalError when no GL context could be made current
            raise GLBackendError(
                f"MuJoCo could not render with the {self.backend!r} OpenGL backend ({type(exc).__name__}: {exc}).\n"
                + fix_message(self.backend)
            ) from exc
        # Orientation from a scratch MjData: calling mj_forward on the env's own data
        # would change the solver's warm start and so the physics that follows.
        scratch = mujoco.MjData(model)
        mujoco.mj_forward(model, scratch)
        image_up = scratch.cam_xmat[self.camera_id].reshape(3, 3)[:, 1]
        self.rotate180 = bool(image_up[2] < 0.0)

    def render(self) -> np.ndarray:
        """The current state as an upright ``uint8 [H, W, 3]`` array."""
        if self._renderer is None:
            raise RuntimeError("render() called after close()")
        rnd = self._mujoco.mjtRndFlag
        self._renderer.update_scene(self._data, camera=self.camera_id)
        flags = self._renderer.scene.flags
        flags[rnd.mjRND_SHADOW] = self.config.shadows
        flags[rnd.mjRND_REFLECTION] = self.config.reflections
        frame = self._renderer.render()
        if self.rotate180:
            frame = frame[::-1, ::-1]
        return np.ascontiguousarray(frame)

    def segment(self) -> np.ndarray:
        """The current state's segmentation, upright like :meth:`render`: ``int32 [H, W, 2]``, each pixel's
        object id and ``mjtObj`` type (``-1`` where nothing is drawn), from MuJoCo's segmentation pass."""
        if self._renderer is None:
            raise RuntimeError("segment() called after close()")
        self._renderer.enable_segmentation_rendering()
        try:
            self._renderer.update_scene(self._data, camera=self.camera_id)
            seg = self._renderer.render()
        finally:
            self._renderer.disable_segmentation_rendering()
        if self.rotate180:
            seg = seg[::-1, ::-1]
        return np.ascontiguousarray(seg)

    def project(self, points) -> np.ndarray:
        """Where world points ``[..., 3]`` (metres) fall in this renderer's upright frames: ``[..., 2]`` float
        ``(row, col)`` pixel coordinates in the current state (:func:`camera_matrix`, :func:`project_points`);
        points behind the camera are NaN. With the hand's position (the first three numbers of a Meta-World
        observation) this says where the gripper is in a frame."""
        return project_points(camera_matrix(self._model, self._data, self.camera_id, self.height, self.width), points)

    def close(self) -> None:
        """Free this renderer's GL objects in its own context, then the context.

        ``mujoco.Renderer.close`` destroys the GL context first and then frees the
        ``MjrContext`` in whatever context is current: another live renderer's,
        whose framebuffers and textures have the same ids. With OSMesa that
        corrupted the other env's later frames (blank or another scene), e.g.
        whenever an env was garbage-collected after a new one was made.
        """
        renderer = getattr(self, "_renderer", None)
        if renderer is None:
            return
        gl, mjr = getattr(renderer, "_gl_context", None), getattr(renderer, "_mjr_context", None)
        if gl is not None and mjr is not None:
            gl.make_current()
            mjr.free()
            renderer._mjr_context = None
        renderer.close()
        self._renderer = None
        _LIVE.discard(self)

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: the GL library may be gone already
            pass
