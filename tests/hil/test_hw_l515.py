"""`build_hw_stack(camera_source="l515")` against the HIL server: an L515 that cannot be opened
fails the build with the driver's message before anything moves, and the arm and hand are
released: the next build against the same server connects (with the arm left connected, it
does not)."""

from __future__ import annotations

import pytest

from vlaconf.drivers.base import DriverError
from vlaconf.drivers.description import load_robot
from vlaconf.drivers.l515 import L515Config
from vlaconf.runtime.config import load_loop_config
from vlaconf.runtime.hw_stack import build_hw_stack
from vlaconf.sim.task_config import load_task
from vlaconf.tests.hil.test_hw_episode import hil_server  # noqa: F401  (the fixture)

pytestmark = pytest.mark.hil


def test_missing_l515_fails_the_build_and_releases_the_robot(hil_server: tuple[str, str]) -> None:  # noqa: F811
    host, endpoint = hil_server
    robot, task, loop_cfg = load_robot("fr3"), load_task("cup_on_table"), load_loop_config("default")
    with pytest.raises(DriverError, match="no RealSense camera with serial 'no-such-l515'"):
        build_hw_stack(robot, task, loop_cfg, robot_ip=host, hil=False, camera_source="l515",
                       l515=L515Config(serial="no-such-l515"))
    stack = build_hw_stack(robot, task, loop_cfg, robot_ip=host, hil=True, zenoh_connect=[endpoint])
    try:
        assert [c.name for c in stack.cameras] == ["scene"]
    finally:
        stack.close()
