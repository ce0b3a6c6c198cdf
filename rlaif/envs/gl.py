"""Headless OpenGL backend selection for MuJoCo rendering.

MuJoCo picks its GL backend once, when ``mujoco`` is first imported, from the
``MUJOCO_GL`` environment variable (and PyOpenGL from ``PYOPENGL_PLATFORM``).
:func:`select_gl_backend` therefore has to run before that import; every
``rlaif`` module that needs MuJoCo calls :func:`import_mujoco` instead of
importing it at module level.

Resolution order: the ``backend`` argument, then ``RLAIF_GL``, then an existing
``MUJOCO_GL``, then auto-detection: EGL when a GPU device node and ``libEGL``
are present, otherwise OSMesa (software rendering on the CPU).
"""

from __future__ import annotations

import ctypes.util
import glob
import importlib
import os
import sys

__all__ = ["GL_BACKENDS", "GLBackendError", "select_gl_backend", "import_mujoco"]

GL_BACKENDS = ("egl", "osmesa", "glfw")

_FIXES = {
    "osmesa": (
        "OSMesa (software OpenGL) is missing. Install it with:\n"
        "    {sudo}apt-get install -y libosmesa6\n"
        "then run again with MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa (rlaif sets these itself)."
    ),
    "egl": (
        "EGL rendering needs a GPU driver's libEGL (NVIDIA: libegl1 + the driver's EGL vendor file). "
        "On a machine without a GPU use OSMesa instead:\n"
        "    {sudo}apt-get install -y libosmesa6 && export RLAIF_GL=osmesa"
    ),
    "glfw": (
        "GLFW rendering needs a display (X server). On a headless machine use OSMesa:\n"
        "    {sudo}apt-get install -y libosmesa6 && export RLAIF_GL=osmesa"
    ),
}


class GLBackendError(RuntimeError):
    """No working OpenGL backend for MuJoCo; the message says how to fix it."""


def _sudo() -> str:
    return "" if hasattr(os, "geteuid") and os.geteuid() == 0 else "sudo "


def fix_message(backend: str) -> str:
    return _FIXES.get(backend, _FIXES["osmesa"]).format(sudo=_sudo())


def _has_gpu_egl() -> bool:
    has_device = bool(glob.glob("/dev/nvidia[0-9]*")) or bool(glob.glob("/dev/dri/renderD*"))
    return has_device and ctypes.util.find_library("EGL") is not None


def _auto_backend() -> str:
    return "egl" if _has_gpu_egl() else "osmesa"


def _context_backend(mujoco_module) -> str | None:
    """Which backend ``mujoco.gl_context.GLContext`` currently is (``None`` if disabled)."""
    ctx = getattr(mujoco_module.gl_context, "GLContext", None)
    return None if ctx is None else ctx.__module__.rsplit(".", 1)[-1]


def select_gl_backend(backend: str | None = None) -> str:
    """Choose the GL backend and export it for MuJoCo and PyOpenGL.

    ``import rlaif`` calls this once with ``None``, so importing ``rlaif`` before
    ``torchrl.envs`` (which imports mujoco) is enough. If mujoco was already
    imported with another backend, and PyOpenGL is not yet bound to a platform,
    MuJoCo's context class is switched to the chosen backend's.

    Args:
        backend: ``"egl"``, ``"osmesa"``, ``"glfw"`` or ``None``/``"auto"`` to resolve
            from ``RLAIF_GL``, ``MUJOCO_GL`` or the hardware.

    Returns:
        The backend name in force.

    Raises:
        ValueError: for an unknown backend name.
        GLBackendError: if the process is already bound to another backend.
    """
    if backend in (None, "auto"):
        backend = os.environ.get("RLAIF_GL") or os.environ.get("MUJOCO_GL") or _auto_backend()
    backend = backend.lower().strip()
    if backend not in GL_BACKENDS:
        raise ValueError(f"unknown GL backend {backend!r}; choose one of {GL_BACKENDS} or 'auto'")
    platform = os.environ.get("PYOPENGL_PLATFORM")
    if backend in ("egl", "osmesa") and "OpenGL" in sys.modules and platform and platform != backend:
        raise GLBackendError(
            f"PyOpenGL is already bound to PYOPENGL_PLATFORM={platform!r} in this process, so the "
            f"{backend!r} backend cannot be used. Select it before anything imports OpenGL: "
            f"`export RLAIF_GL={backend}` (or MUJOCO_GL={backend} PYOPENGL_PLATFORM={backend})."
        )
    os.environ["MUJOCO_GL"] = backend
    if backend in ("egl", "osmesa"):
        os.environ["PYOPENGL_PLATFORM"] = backend
    mujoco = sys.modules.get("mujoco")
    if mujoco is not None and hasattr(mujoco, "gl_context") and _context_backend(mujoco) != backend:
        try:
            module = importlib.import_module(f"mujoco.{backend}")
        except Exception as exc:
            raise GLBackendError(
                f"MuJoCo could not load the {backend!r} OpenGL backend ({type(exc).__name__}: {exc}).\n"
                + fix_message(backend)
            ) from exc
        mujoco.gl_context.GLContext = module.GLContext
    return backend


_CHECKED: set[str] = set()


def import_mujoco(backend: str | None = None):
    """Select the backend, import ``mujoco`` and check that a GL context can be made.

    Raises:
        GLBackendError: with the exact command that fixes the machine.
    """
    chosen = select_gl_backend(backend)
    try:
        import mujoco
        from mujoco import gl_context
    except Exception as exc:  # the GL bindings fail at import when the library is missing
        raise GLBackendError(
            f"MuJoCo could not load the {chosen!r} OpenGL backend ({type(exc).__name__}: {exc}).\n"
            + fix_message(chosen)
        ) from exc
    if chosen not in _CHECKED:
        try:
            ctx = gl_context.GLContext(1, 1)
            ctx.make_current()
            ctx.free()
        except Exception as exc:
            raise GLBackendError(
                f"MuJoCo could not create a {chosen!r} OpenGL context ({type(exc).__name__}: {exc}).\n"
                + fix_message(chosen)
            ) from exc
        _CHECKED.add(chosen)
    return mujoco
