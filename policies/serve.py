"""Serve any project `Policy` over openpi's websocket protocol (`vlaconf-policy serve`).

What a client sees, as from openpi's `WebsocketPolicyServer`:
- on connect, one binary msgpack metadata map (`PolicyServer.metadata`);
- then, per binary request (an observation map, `openpi_mapping`), one binary reply with
  "actions" (H, 8) absolute joint targets [rad] and closure, the policy's features under
  "vlaconf/features" (when it has a backbone), "policy_timing" {"infer_ms": Policy.infer
  alone} and "server_timing" {"infer_ms": request decoded to reply built, inference lock
  wait included; "prev_total_ms": the previous request's handling and send};
- a request that cannot be served gets one text frame naming the problem and the
  connection is closed (1007 for a bad request, 1011 for a policy failure), as openpi does;
- `GET /healthz` answers 200 "OK".

Each connection gets its own `Policy` from the factory (its episode state: instruction,
seed), reset on the connection's first request, on a new prompt and when the request's
extras say `new_episode`. Inference runs on a worker thread, one at a time across all
connections (the model is shared), so the event loop keeps answering health checks and
pings. Shutdown (SIGINT/SIGTERM, or `stop`) stops accepting, lets the inference in flight
finish, closes every connection with 1001 and returns.
"""

from __future__ import annotations

import asyncio
import http
import logging
import signal
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.frames import CloseCode
from websockets.http11 import Request, Response

from .base import Observation, Policy, PolicyOutput
from .openpi_mapping import GripperConvention, OpenPIKeys, features_to_wire, from_request
from .openpi_wire import RequestError, packb, unpackb

log = logging.getLogger(__name__)
# Two 1280x720 RGB frames are 5.5 MB; anything far past that is not an observation.
MAX_REQUEST_BYTES = 64 * 2**20
PROTOCOL = "vlaconf-openpi/1"


@dataclass(frozen=True, kw_only=True)
class ServeConfig:
    """host: bind address (127.0.0.1 = this machine only; 0.0.0.0 to serve a lab network);
    port: 0 = any free port; image_mode/image_size: what the client should send (advertised
    in the metadata; None = not advertised, the client must be configured)."""

    host: str = "127.0.0.1"
    port: int = 8000  # openpi's default
    keys: OpenPIKeys = field(default_factory=OpenPIKeys)
    gripper: GripperConvention = field(default_factory=GripperConvention)
    image_mode: str | None = None
    image_size: tuple[int, int] | None = None


def _timed_infer(policy: Policy, obs: Observation) -> tuple[PolicyOutput, float]:
    t0 = time.perf_counter()
    out = policy.infer(obs)
    return out, time.perf_counter() - t0


def _health(connection: ServerConnection, request: Request) -> Response | None:
    if request.path == "/healthz":
        return connection.respond(http.HTTPStatus.OK, "OK\n")
    return None  # everything else goes on to the websocket handshake


class PolicyServer:
    """make_policy: a fresh Policy per connection (called once at construction too, so a bad
    checkpoint fails before the port opens)."""

    def __init__(self, make_policy: Callable[[], Policy], cfg: ServeConfig | None = None):
        self.cfg = cfg or ServeConfig()
        self._make = make_policy
        md = make_policy().metadata
        self.metadata: dict[str, Any] = {
            "protocol": PROTOCOL, "policy": md.name, "action_space": "joint_position",
            "action_dim": 8, "chunk": md.chunk, "control_hz": md.control_hz,
            "uses_images": md.uses_images, "features_key": self.cfg.keys.features,
            "observation_keys": {"images": dict(self.cfg.keys.images),
                                 "joint_position": self.cfg.keys.joint_position,
                                 "gripper_position": self.cfg.keys.gripper_position,
                                 "prompt": self.cfg.keys.prompt}}
        if self.cfg.image_mode is not None and self.cfg.image_size is not None:
            self.metadata |= {"image_mode": self.cfg.image_mode,
                              "image_size": list(self.cfg.image_size)}
        self._lock: asyncio.Lock | None = None

    async def run(self, stop: asyncio.Event, ready: Callable[[int], None] | None = None) -> None:
        """Serve until `stop` is set; `ready(port)` once the socket listens."""
        self._lock = asyncio.Lock()
        async with serve(self._handle, self.cfg.host, self.cfg.port, process_request=_health,
                         compression=None, max_size=MAX_REQUEST_BYTES) as server:
            port = int(next(iter(server.sockets)).getsockname()[1])
            log.info("serving %s on ws://%s:%d", self.metadata["policy"], self.cfg.host, port)
            if ready is not None:
                ready(port)
            await stop.wait()
        # Leaving `serve` closed the listener and every connection (1001) and waited for the
        # handlers, each of which first finished its inference in flight.

    async def _handle(self, ws: ServerConnection) -> None:
        policy = self._make()
        t_open = time.monotonic()
        await ws.send(packb(self.metadata))
        n, prompt, prev_total = 0, None, None
        try:
            while True:
                raw = await ws.recv()
                t0 = time.monotonic()
                reply, prompt = await self._serve_one(policy, raw, n, prompt, t0 - t_open)
                reply["server_timing"] = {"infer_ms": (time.monotonic() - t0) * 1e3}
                if prev_total is not None:
                    reply["server_timing"]["prev_total_ms"] = prev_total * 1e3
                await ws.send(packb(reply))
                prev_total, n = time.monotonic() - t0, n + 1
        except ConnectionClosed:
            return
        except RequestError as exc:
            await _refuse(ws, f"bad request: {exc}", CloseCode.INVALID_DATA)
        except Exception as exc:
            log.warning("policy failed on %s: %s", ws.remote_address, exc)
            await _refuse(ws, traceback.format_exc(), CloseCode.INTERNAL_ERROR)

    async def _serve_one(self, policy: Policy, raw: str | bytes, n: int, prompt: str | None,
                         t: float) -> tuple[dict[str, Any], str]:
        if isinstance(raw, str):
            raise RequestError("expected a binary msgpack frame, got a text frame")
        try:
            req = unpackb(raw)
        except ValueError as exc:
            raise RequestError(str(exc)) from exc
        obs, extra = from_request(req, self.cfg.keys, self.cfg.gripper, step=n, timestamp=t)
        if n == 0 or obs.instruction != prompt or bool(extra.get("new_episode", False)):
            seed = extra.get("seed", 0)
            policy.reset(instruction=obs.instruction, seed=int(seed) if isinstance(seed, int) else 0)
        assert self._lock is not None  # set by run()
        async with self._lock:
            out, infer_s = await asyncio.to_thread(_timed_infer, policy, obs)
        reply: dict[str, Any] = {self.cfg.keys.actions: out.actions,
                                 "policy_timing": {"infer_ms": infer_s * 1e3}}
        if not out.features.is_empty:
            reply[self.cfg.keys.features] = features_to_wire(out.features)
        return reply, obs.instruction


async def _refuse(ws: ServerConnection, text: str, code: CloseCode) -> None:
    """openpi's error path: the message as a text frame, then close."""
    try:
        await ws.send(text)
        await ws.close(code=code, reason="error message in the previous frame")
    except ConnectionClosed:
        pass


class ServerThread:
    """A `PolicyServer` on its own thread and event loop (tests, or a process that serves
    beside other work). `start()` returns the bound port; `stop()` shuts down cleanly."""

    def __init__(self, server: PolicyServer):
        self.server = server
        self.port: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="policy-server", daemon=True)

    def _main(self) -> None:
        async def body() -> None:
            self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
            await self.server.run(self._stop, ready=self._on_ready)
        try:
            asyncio.run(body())
        except BaseException as exc:  # reported by start(); the thread ends either way
            self._error = exc
            self._ready.set()

    def _on_ready(self, port: int) -> None:
        self.port = port
        self._ready.set()

    def start(self, timeout_s: float = 10.0) -> int:
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError(f"policy server did not start within {timeout_s} s")
        if self._error is not None or self.port is None:
            raise RuntimeError(f"policy server failed to start: {self._error}") from self._error
        return self.port

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout_s)

    def __enter__(self) -> ServerThread:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def serve_forever(server: PolicyServer) -> None:
    """Block until SIGINT or SIGTERM, then shut down cleanly (main thread only)."""
    async def body() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await server.run(stop, ready=lambda port: print(
            f"serving {server.metadata['policy']} on ws://{server.cfg.host}:{port} "
            f"(health: http://{server.cfg.host}:{port}/healthz)", flush=True))
    asyncio.run(body())


def serve_checkpoint(path: Path, *, host: str, port: int, flow_steps: int,
                     threads: int | None) -> None:
    """`vlaconf-policy serve --policy CKPT`: the built-in VLA; clients are told to send frames
    area-resized to the size the demos were recorded at (its training path)."""
    import torch

    from .builtin_vla import BuiltinVLA
    from .vla_checkpoint import load

    ckpt = load(path)
    if threads is not None:
        torch.set_num_threads(threads)
    cfg = ServeConfig(host=host, port=port, image_mode="area", image_size=ckpt.record_size)
    serve_forever(PolicyServer(lambda: BuiltinVLA(ckpt, flow_steps=flow_steps), cfg))
