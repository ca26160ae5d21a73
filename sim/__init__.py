"""MuJoCo scenes, tasks and the simulated world.

Offscreen rendering needs an OpenGL backend before `mujoco` is imported; EGL
(Mesa llvmpipe on CPU-only machines) is the one that works headless here, so it
is the default unless the user chose another.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
