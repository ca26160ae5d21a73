"""MuJoCo picks its OpenGL backend when it is first imported; `vlaconf.sim` selects EGL.

Importing it here, before any test module imports `mujoco`, makes offscreen rendering
work whichever module pytest collects first.
"""

from pathlib import Path

import pytest

import vlaconf.sim  # noqa: F401


@pytest.fixture(scope="module")
def demo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three short recorded cup episodes, the second failed (`test_vla_data.write_demos`)."""
    from vlaconf.tests.policies.test_vla_data import write_demos

    root = tmp_path_factory.mktemp("demos")
    write_demos(root)
    return root
