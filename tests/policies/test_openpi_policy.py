"""`OpenPIPolicy` against real protocol servers on loopback: `vlaconf-policy serve`'s
`PolicyServer`, openpi's own `WebsocketPolicyServer` (the openpi-server package), and small
misbehaving websocket servers for disconnects, timeouts and malformed replies."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Awaitable, Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import torch
from websockets.asyncio.server import ServerConnection, serve

from vlaconf.policies.builtin_vla import BuiltinVLA
from vlaconf.policies.openpi_policy import OpenPIConfig, OpenPIPolicy, check_health
from vlaconf.policies.openpi_wire import (
    MalformedReplyError,
    MissingFeaturesError,
    PolicyConnectionError,
    PolicyServerError,
    PolicyTimeoutError,
    RemotePolicyError,
    ServerMismatchError,
    packb,
    unpackb,
)
from vlaconf.policies.serve import PolicyServer, ServeConfig, ServerThread
from vlaconf.tests.policies.test_vla_policy import INSTRUCTION, observation, tiny_checkpoint

SCENE_ONLY = {"images": {"scene": "observation/exterior_image_1_left"}}
META = {"action_space": "joint_position", "chunk": 16, "image_mode": "area", "image_size": [64, 36]}
Handler = Callable[[ServerConnection], Awaitable[None]]


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _client(port: int, **kw: Any) -> OpenPIPolicy:
    return OpenPIPolicy(OpenPIConfig(port=port, keys=SCENE_ONLY, **kw))


@contextmanager
def builtin_server(port: int = 0) -> Iterator[ServerThread]:
    ck = tiny_checkpoint()
    # Sampled flow noise (scale 1), so the episode seed sent by reset() shapes the chunks.
    srv = PolicyServer(lambda: BuiltinVLA(ck, flow_steps=3, noise_scale=1.0),
                       ServeConfig(port=port, image_mode="area", image_size=(320, 180)))
    with ServerThread(srv) as th:
        yield th


@contextmanager
def scripted_server(handler: Handler) -> Iterator[int]:
    """A websocket server on loopback running `handler` per connection (its own thread)."""
    ready: list[int] = []
    started, stop = threading.Event(), threading.Event()

    async def main() -> None:
        async with serve(handler, "127.0.0.1", 0, compression=None) as server:
            ready.append(next(iter(server.sockets)).getsockname()[1])
            started.set()
            while not stop.is_set():
                await asyncio.sleep(0.02)

    thread = threading.Thread(target=lambda: asyncio.run(main()), daemon=True)
    thread.start()
    assert started.wait(5)
    try:
        yield ready[0]
    finally:
        stop.set()
        thread.join(5)


def replying(reply: Callable[[dict[str, Any]], Any], metadata: dict[str, Any] | None = None
             ) -> Handler:
    """Metadata first, then `reply(request)` per request (bytes/str sent as they are)."""
    async def handler(ws: ServerConnection) -> None:
        await ws.send(packb(META if metadata is None else metadata))
        async for raw in ws:
            out = reply(unpackb(raw))
            await ws.send(out if isinstance(out, bytes | str) else packb(out))
    return handler


def _chunk(value: float, rows: int = 16) -> dict[str, Any]:
    return {"actions": np.full((rows, 8), value), "vlaconf/features": {"visual": np.ones(4, np.float32)}}


def test_chunks_and_features_match_the_local_policy() -> None:
    with builtin_server() as th:
        remote = _client(th.port)
        local = BuiltinVLA(tiny_checkpoint(), flow_steps=3, noise_scale=1.0)
        assert remote.metadata.chunk == 16 and remote.metadata.name == "openpi:builtin-vla"
        for p in (remote, local):
            p.reset(instruction=INSTRUCTION, seed=5)
        for step in range(3):
            obs = observation(seed=step, step=step)
            a, b = remote.infer(obs), local.infer(obs)
            np.testing.assert_allclose(a.actions, b.actions, atol=1e-6)
            assert a.features.visual is not None and b.features.visual is not None
            np.testing.assert_allclose(a.features.visual, b.features.visual, atol=1e-6)
            assert a.features.language_mask is not None and b.features.language_mask is not None
            assert a.features.language_mask.tolist() == b.features.language_mask.tolist()
            assert a.features.layer == b.features.layer == 1
        t = remote.last_timing
        assert t is not None and t.policy_infer_ms is not None and t.server_infer_ms is not None
        assert t.server_prev_total_ms is not None
        assert 0 < t.policy_infer_ms <= t.server_infer_ms <= t.round_trip_ms
        remote.close()


def test_reset_seeds_the_remote_episode() -> None:
    with builtin_server() as th, _client(th.port) as p:
        obs = observation()
        runs = []
        for seed in (7, 7, 8):
            p.reset(instruction=INSTRUCTION, seed=seed)
            runs.append(p.infer(obs).actions)
        np.testing.assert_array_equal(runs[0], runs[1])
        assert not np.array_equal(runs[0], runs[2])


def test_health_check() -> None:
    with builtin_server() as th:
        check_health("127.0.0.1", th.port)
        _client(th.port).health()
    with pytest.raises(PolicyConnectionError, match="healthz"):
        check_health("127.0.0.1", th.port, timeout_s=0.5)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_no_server_is_a_connection_error() -> None:
    with pytest.raises(PolicyConnectionError, match="cannot connect to ws://127.0.0.1"):
        _client(_free_port(), connect_timeout_s=1.0)


def test_server_gone_mid_episode_then_back() -> None:
    with builtin_server() as th:
        port = th.port
        p = _client(port)
        p.reset(instruction=INSTRUCTION, seed=1)
        good = p.infer(observation())
    with pytest.raises(PolicyConnectionError):  # the server closed the connection (1001)
        p.infer(observation())
    with pytest.raises(PolicyConnectionError, match="cannot connect"):
        p.infer(observation())
    with builtin_server(port):  # back on the same port: the next request reconnects
        p.reset(instruction=INSTRUCTION, seed=1)
        np.testing.assert_allclose(p.infer(observation()).actions, good.actions, atol=1e-6)
    p.close()


def test_timeout_drops_the_connection_and_a_late_reply_is_never_used() -> None:
    """The first reply comes late; the next request must get its own reply, not that one."""
    calls: list[int] = []

    def reply(req: dict[str, Any]) -> dict[str, Any]:
        step = int(req["vlaconf/observation"]["step"])
        calls.append(step)
        if step == 1:
            time.sleep(1.2)
        return _chunk(float(step))

    with scripted_server(replying(reply)) as port:
        p = _client(port, first_reply_timeout_s=0.4, reply_timeout_s=1.0)
        with pytest.raises(PolicyTimeoutError, match="no reply from ws://127.0.0.1.* within 0.4 s"):
            p.infer(observation(step=1))
        assert p.last_timing is None
        out = p.infer(observation(step=2))
        assert (out.actions[:, 0] == 2.0).all()
        assert calls == [1, 2]


@pytest.mark.parametrize(("reply", "error", "match"), [
    (lambda r: "Traceback: ValueError: bad prompt", PolicyServerError, "bad prompt"),
    (lambda r: b"\xc1\x00", MalformedReplyError, "not a msgpack-numpy frame"),
    (lambda r: [1, 2, 3], MalformedReplyError, "expected a map, got list"),
    (lambda r: {"vlaconf/features": {"visual": np.ones(4, np.float32)}}, MalformedReplyError,
     "'actions' missing"),
    (lambda r: {**_chunk(0.0), "actions": np.full((16, 8), np.nan)}, MalformedReplyError,
     "non-finite"),
    (lambda r: {**_chunk(0.0), "actions": np.zeros((8, 8))}, MalformedReplyError, "H >= 16"),
    (lambda r: {"actions": np.zeros((16, 8))}, MissingFeaturesError, "server must add"),
])
def test_bad_replies_raise_typed_errors_and_return_nothing(
        reply: Callable[[dict[str, Any]], Any], error: type[Exception], match: str) -> None:
    with scripted_server(replying(reply)) as port, _client(port) as p:
        with pytest.raises(error, match=match):
            p.infer(observation())
        assert issubclass(error, RemotePolicyError) and p.last_timing is None


def test_features_may_be_optional() -> None:
    handler = replying(lambda r: {"actions": np.zeros((16, 8))})
    with scripted_server(handler) as port, _client(port, require_features=False) as p:
        assert p.infer(observation()).features.is_empty


def test_disconnect_while_waiting_for_the_reply() -> None:
    async def handler(ws: ServerConnection) -> None:
        await ws.send(packb(META))
        await ws.recv()
        await ws.close(code=1011, reason="model crashed")

    with (scripted_server(handler) as port, _client(port) as p,
          pytest.raises(PolicyConnectionError, match="close code 1011 'model crashed'")):
        p.infer(observation())


@pytest.mark.parametrize(("metadata", "kw", "match"), [
    ({}, {}, "no 'action_space'.*set action_space"),
    ({**META, "control_hz": 10.0}, {}, "rows are for 10.0 Hz"),
    ({**META, "action_space": "joint_velocity"}, {"action_space": "joint_position"},
     "sends 'joint_velocity' actions"),
    ({**META, "chunk": 8}, {"chunk": 10}, "chunk 10 exceeds the server's 8"),
    ({**META, "features_key": "feats"}, {}, "features under 'feats'"),
    ({**META, "image_size": "large"}, {}, "unusable values"),
])
def test_metadata_mismatch_fails_at_connect(metadata: dict[str, Any], kw: dict[str, Any],
                                            match: str) -> None:
    with (scripted_server(replying(_chunk, metadata)) as port,
          pytest.raises(ServerMismatchError, match=match)):
        _client(port, **kw)


def test_no_metadata_frame() -> None:
    async def handler(ws: ServerConnection) -> None:
        await ws.close()

    with (scripted_server(handler) as port,
          pytest.raises(PolicyConnectionError, match="before the metadata frame")):
        _client(port)


def test_upstream_openpi_server_with_droid_velocities() -> None:
    """openpi's own server code (openpi-server: `WebsocketPolicyServer`) with a DROID-shaped
    policy: 15 rows of normalised joint velocities; the client integrates them."""
    upstream = pytest.importorskip("openpi_server")
    seen: list[dict[str, Any]] = []

    class Droid:
        def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
            seen.append(obs)
            if obs["prompt"] == "crash":
                raise RuntimeError("model exploded")
            v = np.zeros((15, 8), np.float32)
            v[:, 0], v[:, 7] = 0.5, 1.0
            return {"actions": v, "vlaconf/features": {"language": np.ones((3, 4), np.float32),
                                                       "language_mask": np.array([1, 1, 0], bool)}}

        def reset(self) -> None:
            pass

    port = _free_port()
    server = upstream.WebsocketPolicyServer(Droid(), host="127.0.0.1", port=port)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    check = OpenPIConfig.droid(port=port)
    for _ in range(100):
        try:
            check_health("127.0.0.1", port, 0.2)
            break
        except PolicyConnectionError:
            time.sleep(0.05)
    obs = observation()
    obs = replace(obs, images={**obs.images, "wrist": obs.images["scene"][:480, :640]})
    with OpenPIPolicy(check) as p:
        assert p.metadata.chunk == 10 and p.server_metadata == {}
        out = p.infer(obs)
        assert seen[0]["observation/exterior_image_1_left"].shape == (224, 224, 3)
        assert seen[0]["prompt"] == INSTRUCTION
        np.testing.assert_allclose(out.actions[:, 0], obs.q[0] + 0.1 * np.arange(1, 11))
        assert (out.actions[:, 7] == 1.0).all() and out.actions.shape == (10, 8)
        assert out.features.language_mask is not None and out.features.language_mask.sum() == 2
        assert p.last_timing is not None and p.last_timing.server_infer_ms is not None
        with pytest.raises(PolicyServerError, match="model exploded"):
            p.infer(replace(obs, instruction="crash"))
        assert p.infer(obs).actions.shape == (10, 8)  # reconnected


class _Taps:
    """A LoopHook that keeps the features the loop hands on with each chunk."""

    def __init__(self) -> None:
        self.taps: list[Any] = []
        self.commands: list[Any] = []

    def on_episode_start(self, spec: Any) -> None:
        pass

    def on_chunk(self, output: Any, obs: Any) -> None:
        self.taps.append(output.features)

    def on_step(self, obs: Any, proposed: Any) -> Any:
        self.commands.append(proposed)
        return proposed

    def on_episode_end(self, result: Any) -> None:
        pass


class _Dying:
    """A project policy that works for `good` calls, then fails (a crashing model)."""

    def __init__(self, inner: BuiltinVLA, good: int) -> None:
        self.inner, self.good = inner, good

    @property
    def metadata(self) -> Any:
        return self.inner.metadata

    def reset(self, *, instruction: str, seed: int) -> None:
        self.inner.reset(instruction=instruction, seed=seed)

    def infer(self, obs: Any) -> Any:
        self.good -= 1
        if self.good < 0:
            raise RuntimeError("CUDA error: an illegal memory access")
        return self.inner.infer(obs)


@pytest.mark.slow
@pytest.mark.parametrize("good", [None, 2])
def test_remote_policy_in_a_lockstep_episode(good: int | None) -> None:
    """The control loop runs the remote built-in VLA in the sim; features reach the hooks.
    With a server whose policy fails on its third chunk, that reply is dropped and counted,
    and the loop goes on with the next one."""
    from vlaconf.drivers.description import load_robot
    from vlaconf.runtime.config import LoopConfig
    from vlaconf.runtime.episode import EpisodeSpec
    from vlaconf.runtime.loop import ControlLoop
    from vlaconf.runtime.sim_stack import build_sim_stack
    from vlaconf.sim.task_config import load_task

    ck = tiny_checkpoint()
    robot, task = load_robot("fr3"), load_task("cup_on_table")
    home = np.asarray(robot.home, np.float32)
    ck.norm.action_low[:7], ck.norm.action_high[:7] = home - 0.05, home + 0.05

    def make() -> Any:
        inner = BuiltinVLA(ck, flow_steps=3)
        return inner if good is None else _Dying(inner, good)

    cfg = LoopConfig()
    stack = build_sim_stack(robot, task, cfg, realtime=False)
    hook = _Taps()
    srv = PolicyServer(make, ServeConfig(port=0, image_mode="area", image_size=(320, 180)))
    with ServerThread(srv) as th, _client(th.port) as policy:
        loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras,
                           policy=policy, clock=stack.clock, env=stack.env, config=cfg, hooks=[hook])
        try:
            spec = EpisodeSpec(index=0, seed=0, task=task.name, instruction=task.instruction,
                               start_pose=robot.home, time_limit_s=2.0)
            result = asyncio.run(loop.run_episode(spec))
        finally:
            loop.close()
            stack.close()
    if good is None:
        assert result.reason == "time_limit" and len(hook.taps) >= 3
        assert all(t.visual is not None and t.visual.shape == (4, 32) for t in hook.taps)
    else:
        # The server's error reply is dropped (nothing of it runs), the client reconnects to
        # a fresh server-side policy on the next request, and the episode goes on.
        assert result.stats.policy_errors >= 1 and result.reason == "time_limit"
        assert len(hook.taps) >= 2
