"""MuJoCo picks its OpenGL backend when it is first imported; `vlaconf.sim` selects EGL.

Importing it here, before any test module imports `mujoco`, makes offscreen rendering
work whichever module pytest collects first.
"""

import vlaconf.sim  # noqa: F401
