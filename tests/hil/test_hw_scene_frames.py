"""The HIL server's camera frames show the duck's cooker where it is and the towel at all.

Both were missing from every recorded frame once (docs/policy_runs.md): the cooker is a mocap
body, which a render copy of `qpos` alone drew at its default pose, and the towel a flex,
which `mj_kinematics` alone leaves under the table. In-process, `tests/drivers/
test_mujoco_camera.py` checks the same; here the frames come over zenoh from the server
(franky-sim with the task scene grafted by `sim/hil_scene.py`), through `ZenohCamera`.
"""

from __future__ import annotations

import asyncio
import random
import socket
import time
from collections.abc import Callable, Iterator

import mujoco
import numpy as np
import pytest
import zenoh

from vlaconf.drivers.base import StaleFrameError
from vlaconf.drivers.description import load_robot
from vlaconf.drivers.zenoh_camera import ZenohCamera
from vlaconf.sim.hil_protocol import SCENE_CAMERA, sim_key, zenoh_config
from vlaconf.sim.hil_server import HilServer
from vlaconf.sim.task_config import load_task

pytestmark = pytest.mark.hil


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _next_frame(cam: ZenohCamera, after: int, timeout: float = 30.0) -> tuple[int, np.ndarray]:
    """The first frame with index above `after`: rendered after a change made before the call
    once `after` is at least one past the frame seen then (one may be in the renderer)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            f = asyncio.run(cam.latest(max_age=5.0))
            if f.index > after:
                return f.index, f.rgb.astype(np.int16)
        except StaleFrameError:
            pass
        time.sleep(0.05)
    raise AssertionError(f"no camera frame after index {after} in {timeout} s "
                         f"(received {cam.received}, malformed {cam.malformed})")


@pytest.fixture
def serve() -> Iterator[Callable[[str], tuple[HilServer, ZenohCamera]]]:
    started: list[tuple[HilServer, zenoh.Session, ZenohCamera]] = []

    def start(task: str) -> tuple[HilServer, ZenohCamera]:
        endpoint = f"tcp/127.0.0.1:{_free_port()}"
        host = f"127.{random.randint(60, 250)}.{random.randint(0, 255)}.{random.randint(1, 254)}"
        server = HilServer(host=host, task=load_task(task), zenoh_cfg=zenoh_config(listen=[endpoint]),
                           camera_fps=5.0, initial_q=load_robot("fr3").home.tolist(), seed=3)
        server.start()
        session = zenoh.open(zenoh_config(connect=[endpoint]))
        cam = ZenohCamera(session, sim_key(server.robot, "camera", SCENE_CAMERA), name=SCENE_CAMERA)
        cam.start()
        started.append((server, session, cam))
        return server, cam

    yield start
    for server, session, cam in started:
        cam.stop()
        session.close()
        server.stop()


def _changed(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of pixels whose colour moved by more than 30 of 255 in some channel."""
    return float((np.abs(a - b).max(axis=-1) > 30).mean())


def test_the_towel_is_in_the_hil_frame(serve: Callable[[str], tuple[HilServer, ZenohCamera]]) -> None:
    server, cam = serve("fold_towel")
    index, with_towel = _next_frame(cam, -1)
    flex = mujoco.mj_name2id(server.model, mujoco.mjtObj.mjOBJ_FLEX, "towel_cloth")
    assert flex >= 0, "the HIL scene has no towel flex"
    server.model.flex_rgba[flex, 3] = 0.0  # the same scene with the towel not drawn
    _, without = _next_frame(cam, index + 1)
    assert _changed(with_towel, without) > 0.01, "the towel is not in the HIL server's frame"


def test_the_cooker_is_drawn_where_it_is(serve: Callable[[str], tuple[HilServer, ZenohCamera]]) -> None:
    server, cam = serve("duck_into_cooker")
    index, before = _next_frame(cam, -1)
    body = mujoco.mj_name2id(server.model, mujoco.mjtObj.mjOBJ_BODY, "cooker")
    mocap = int(server.model.body_mocapid[body])
    assert mocap >= 0, "the cooker is no mocap body here"
    server.data.mocap_pos[mocap, 1] += 0.10  # 10 cm along the table
    _, after = _next_frame(cam, index + 1)
    assert _changed(before, after) > 0.01, "moving the cooker did not move it in the HIL frame"

