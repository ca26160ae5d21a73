"""`PolicyServer` / `vlaconf-policy serve`: openpi's protocol as the real openpi-client sees it,
one inference at a time, per-connection episodes, health check and clean shutdown."""

from __future__ import annotations

import http.client
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from vlaconf.policies.base import Observation, PolicyMetadata, PolicyOutput
from vlaconf.policies.builtin_vla import BuiltinVLA
from vlaconf.policies.openpi_policy import OpenPIConfig, OpenPIPolicy
from vlaconf.policies.openpi_wire import PolicyConnectionError, packb, unpackb
from vlaconf.policies.serve import PolicyServer, ServeConfig, ServerThread
from vlaconf.policies.vla_checkpoint import save
from vlaconf.policies.vla_cli import main
from vlaconf.tests.policies.test_vla_policy import INSTRUCTION, tiny_checkpoint

# openpi-client 0.1.2 calls websockets' connect() the pre-17.1 way; that warning is theirs.
pytestmark = pytest.mark.filterwarnings("ignore:connect\\(\\) must be used:DeprecationWarning")

SCENE = "observation/exterior_image_1_left"


def droid_request(prompt: str = INSTRUCTION, **extra: Any) -> dict[str, Any]:
    """What openpi's DROID example sends (no vlaconf extras unless given)."""
    req: dict[str, Any] = {SCENE: np.zeros((180, 320, 3), np.uint8),
                           "observation/joint_position": np.linspace(-0.2, 0.2, 7),
                           "observation/gripper_position": np.array([0.0]), "prompt": prompt}
    if extra:
        req["vlaconf/observation"] = extra
    return req


class Slow:
    """A deterministic project policy: its chunk encodes (seed, calls since reset); infer
    sleeps `delay_s` and records overlapping calls."""

    active = 0
    overlaps = 0
    finished = threading.Event()

    def __init__(self, delay_s: float = 0.0) -> None:
        self.delay_s, self.seed, self.calls = delay_s, -1, 0

    @property
    def metadata(self) -> PolicyMetadata:
        return PolicyMetadata(name="slow", chunk=4, control_hz=15.0, uses_images=False)

    def reset(self, *, instruction: str, seed: int) -> None:
        self.seed, self.calls = seed, 0

    def infer(self, obs: Observation) -> PolicyOutput:
        Slow.active += 1
        Slow.overlaps += Slow.active > 1
        time.sleep(self.delay_s)
        Slow.active -= 1
        self.calls += 1
        a = np.zeros((4, 8))
        a[:, 0], a[:, 1] = self.seed, self.calls
        Slow.finished.set()
        return PolicyOutput(actions=a)


def test_openpi_client_gets_metadata_chunks_features_and_timing() -> None:
    wcp = pytest.importorskip("openpi_client.websocket_client_policy")
    torch.set_num_threads(1)
    ck = tiny_checkpoint()
    server = PolicyServer(lambda: BuiltinVLA(ck, flow_steps=2), ServeConfig(port=0))
    with ServerThread(server) as th:
        client = wcp.WebsocketClientPolicy("127.0.0.1", th.port)
        md = client.get_server_metadata()
        assert md["policy"] == "builtin-vla" and md["chunk"] == 16
        assert md["action_space"] == "joint_position" and md["features_key"] == "vlaconf/features"
        first = client.infer(droid_request())
        assert first["actions"].shape == (16, 8) and np.isfinite(first["actions"]).all()
        feats = first["vlaconf/features"]
        assert feats["visual"].shape == (4, 32) and feats["language"].shape == (6, 32)
        assert feats["language_mask"].dtype == np.bool_ and feats["layer"] == 1
        assert first["policy_timing"]["infer_ms"] > 0 and "prev_total_ms" not in first["server_timing"]
        second = client.infer(droid_request())
        # prev_total_ms: the whole previous request on the server, its inference included
        assert second["server_timing"]["prev_total_ms"] >= first["server_timing"]["infer_ms"]
        assert second["server_timing"]["infer_ms"] >= second["policy_timing"]["infer_ms"]
        with pytest.raises(RuntimeError, match="bad request: request: key 'prompt' missing"):
            client.infer({"observation/joint_position": np.zeros(7),
                          "observation/gripper_position": np.zeros(1)})


def test_bad_request_closes_with_invalid_data() -> None:
    with (ServerThread(PolicyServer(Slow, ServeConfig(port=0))) as th,
          connect(f"ws://127.0.0.1:{th.port}", compression=None) as ws):
        unpackb(ws.recv(timeout=5))
        ws.send("hello")
        text = ws.recv(timeout=5)
        assert isinstance(text, str) and "expected a binary msgpack frame" in text
        with pytest.raises(ConnectionClosed) as closed:  # then the close frame
            ws.recv(timeout=5)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1007


def test_each_connection_is_its_own_episode_and_inference_is_serialised() -> None:
    Slow.overlaps = 0
    with ServerThread(PolicyServer(lambda: Slow(0.05), ServeConfig(port=0))) as th:
        results: dict[int, list[np.ndarray]] = {}

        def run(seed: int) -> None:
            with connect(f"ws://127.0.0.1:{th.port}", compression=None) as ws:
                unpackb(ws.recv(timeout=5))
                got = []
                for step in range(4):
                    ws.send(packb(droid_request(seed=seed, step=step, new_episode=step == 0)))
                    got.append(unpackb(ws.recv(timeout=10))["actions"])
                results[seed] = got

        workers = [threading.Thread(target=run, args=(s,)) for s in (3, 9)]
        for w in workers:
            w.start()
        for w in workers:
            w.join(30)
    assert Slow.overlaps == 0  # one inference at a time across connections
    for seed in (3, 9):  # each connection's policy kept its own seed and call count
        assert [int(a[0, 0]) for a in results[seed]] == [seed] * 4
        assert [int(a[0, 1]) for a in results[seed]] == [1, 2, 3, 4]


def test_new_prompt_or_new_episode_resets_the_policy() -> None:
    with (ServerThread(PolicyServer(Slow, ServeConfig(port=0))) as th,
          connect(f"ws://127.0.0.1:{th.port}", compression=None) as ws):
        unpackb(ws.recv(timeout=5))
        calls = []
        for req in (droid_request(), droid_request(), droid_request("other task"),
                    droid_request("other task", seed=4, new_episode=True)):
            ws.send(packb(req))
            a = unpackb(ws.recv(timeout=5))["actions"]
            calls.append((int(a[0, 0]), int(a[0, 1])))
    assert calls == [(0, 1), (0, 2), (0, 1), (4, 1)]


def test_health_check_answers_while_an_inference_runs() -> None:
    with (ServerThread(PolicyServer(lambda: Slow(1.0), ServeConfig(port=0))) as th,
          connect(f"ws://127.0.0.1:{th.port}", compression=None) as ws):
        unpackb(ws.recv(timeout=5))
        ws.send(packb(droid_request()))
        time.sleep(0.1)
        conn = http.client.HTTPConnection("127.0.0.1", th.port, timeout=0.8)
        conn.request("GET", "/healthz")
        resp = conn.getresponse()
        assert (resp.status, resp.read()) == (200, b"OK\n")
        assert Slow.active == 1  # answered while the inference was still running
        unpackb(ws.recv(timeout=5))


def test_shutdown_finishes_the_inference_in_flight_then_closes() -> None:
    Slow.finished.clear()
    th = ServerThread(PolicyServer(lambda: Slow(0.5), ServeConfig(port=0)))
    port = th.start()
    client = OpenPIPolicy(OpenPIConfig(port=port, action_space="joint_position", chunk=4,
                                       image_mode="none", require_features=False,
                                       keys={"images": {}}))
    errors: list[BaseException] = []

    def call() -> None:
        try:
            client.infer(Observation(q=np.zeros(7), dq=np.zeros(7), gripper_width=0.0,
                                     gripper_command=0.0, instruction="x", step=0, timestamp=0.0))
        except BaseException as exc:
            errors.append(exc)

    worker = threading.Thread(target=call)
    worker.start()
    time.sleep(0.1)
    t0 = time.monotonic()
    th.stop()
    assert Slow.finished.is_set()  # stop() returned after the inference finished
    assert time.monotonic() - t0 < 5
    worker.join(5)
    assert len(errors) == 1 and isinstance(errors[0], PolicyConnectionError)
    assert "1001" in str(errors[0])  # going away
    with pytest.raises(PolicyConnectionError, match="cannot connect"):
        client.infer(Observation(q=np.zeros(7), dq=np.zeros(7), gripper_width=0.0,
                                 gripper_command=0.0, instruction="x", step=0, timestamp=0.0))


def _cli(*args: str, **kw: Any) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "vlaconf.policies.vla_cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, **kw)


def test_cli_refuses_a_bad_checkpoint_and_a_taken_port(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    assert main(["serve", "--policy", str(bad), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "bad.safetensors" in err and "not a safetensors" in err
    save(tiny_checkpoint(), tmp_path / "m.safetensors")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["serve", "--policy", str(tmp_path / "m.safetensors"), "--port", str(port)]) == 2
    assert f"cannot serve on 127.0.0.1:{port}" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_serves_a_checkpoint_and_stops_on_sigterm(tmp_path: Path) -> None:
    save(tiny_checkpoint(), tmp_path / "m.safetensors")
    proc = _cli("serve", "--policy", str(tmp_path / "m.safetensors"), "--port", "0",
                "--threads", "1")
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("serving builtin-vla on ws://127.0.0.1:"), line
        port = int(line.split("ws://127.0.0.1:")[1].split()[0])
        with OpenPIPolicy(OpenPIConfig(port=port, keys={"images": {"scene": SCENE}})) as p:
            from vlaconf.tests.policies.test_vla_policy import observation
            p.reset(instruction=INSTRUCTION, seed=0)
            assert p.infer(observation()).actions.shape == (16, 8)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
