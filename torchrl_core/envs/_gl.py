"""Choose MuJoCo's OpenGL backend before anything imports mujoco.

MuJoCo reads ``MUJOCO_GL`` once, at import. With no display (servers, CI) the backend that works
everywhere is OSMesa (Debian's ``libosmesa6``); users with a GPU export ``MUJOCO_GL=egl`` first.
"""

from __future__ import annotations

import os
import sys


def _osmesa_defaults() -> None:
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    # llvmpipe renders in the calling thread with LP_NUM_THREADS=0: for 128x128 depth frames that
    # is 25% faster than its thread pool (measured 6.7 vs 8.5 ms), and worker processes then do
    # not oversubscribe the cores. (Lit RGB renders are slower this way; set it to 2 for those.)
    os.environ.setdefault("LP_NUM_THREADS", "0")


if "mujoco" not in sys.modules and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    if os.environ["MUJOCO_GL"] == "osmesa":
        _osmesa_defaults()


def ensure_offscreen_gl() -> None:
    """Switches an already-imported mujoco from GLFW to OSMesa when there is no display.

    Covers the case where mujoco was imported (by torchrl, dm_control, a notebook cell) before
    torchrl_core with ``MUJOCO_GL`` unset: its GLFW default cannot open a context headless.
    """
    if os.environ.get("DISPLAY") or sys.platform != "linux":
        return
    from mujoco import gl_context

    backend = getattr(gl_context, "_MUJOCO_GL", None)
    if backend == "osmesa":
        _osmesa_defaults()  # before the first context is made, which is when llvmpipe reads it
    if backend not in ("", "glfw"):
        return  # the user chose a backend explicitly: respect it
    _osmesa_defaults()
    try:
        from mujoco.osmesa import GLContext
    except Exception:  # OSMesa missing or PyOpenGL bound to another platform: keep the default
        return
    gl_context.GLContext = GLContext
    gl_context._MUJOCO_GL = "osmesa"
    os.environ.setdefault("MUJOCO_GL", "osmesa")  # for worker processes
