"""Test-session setup: pick MuJoCo's offscreen OpenGL backend before anything imports mujoco."""

from __future__ import annotations

import os

# MuJoCo reads MUJOCO_GL once, at import; the test machines have no display (OSMesa works there).
# An explicit choice (e.g. MUJOCO_GL=egl on a GPU machine) is kept.
os.environ.setdefault("MUJOCO_GL", "osmesa")
if os.environ["MUJOCO_GL"] in ("osmesa", "egl"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
