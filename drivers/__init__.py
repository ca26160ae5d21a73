"""Device protocols and drivers.

The MuJoCo drivers render offscreen; EGL is the backend that works headless here
and must be chosen before `mujoco` is first imported, which may happen in this
package before `vlaconf.sim` is loaded.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
