"""Choose MuJoCo's OpenGL backend before anything imports mujoco.

MuJoCo reads ``MUJOCO_GL`` once, at import. With no display (servers, CI) the backend that works
everywhere is OSMesa (Debian's ``libosmesa6``); users with a GPU export ``MUJOCO_GL=egl`` first.
"""

from __future__ import annotations

import os
import sys

if "mujoco" not in sys.modules and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    if os.environ["MUJOCO_GL"] == "osmesa":
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
