"""`vlaconf-teleop`: flag errors, an unreachable robot, and, slow, a station in line mode with the
simulated device answering an alert of a real `vlaconf-deploy --telemetry --leader remote` run."""

from __future__ import annotations

import os
import queue
import re
import select
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from vlaconf.supervisor.config import default_config_path
from vlaconf.teleop.station_cli import default_station_name, main
from vlaconf.tests.runtime.zenoh_net import Sessions, free_port, wait_for
from vlaconf.tests.teleop.station_rig import make_rig


@pytest.mark.parametrize(("argv", "message"), [
    (["--device", "gello"], "--device gello needs --port and --calibration"),
    (["--device", "sim", "--port", "/dev/ttyUSB0"], "--port and --calibration are for --device gello"),
    (["--device", "sim", "--station", "desk/1"], "station name 'desk/1'"),
    (["--device", "sim", "--robot", "fr3*"], "robot name 'fr3*'"),
    (["--device", "sim", "--tls", "ca.pem", "c.pem", "k.pem"], "--tls CA ca.pem: no such file"),
    (["--device", "gello", "--port", "/dev/null", "--calibration", "nope.yaml"], "--calibration nope.yaml"),
    (["--device", "sim", "--connect", "bogus"], "--connect"),
    (["--device", "sim", "--no-tty", "--reply-timeout", "0"], "--reply-timeout > 0"),
])
def test_bad_flags_exit_2_naming_the_flag(argv: list[str], message: str, tmp_path: Path,
                                          monkeypatch: pytest.MonkeyPatch,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    args = argv if "--no-tty" in argv or "--device" not in argv[:2] else [*argv, "--no-tty"]
    assert main(args) == 2
    assert message in capsys.readouterr().err


def test_a_tty_is_needed_without_no_tty(monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(sys, "stdin", open(os.devnull))  # noqa: SIM115 (pytest closes it with the patch)
    assert main(["--device", "sim"]) == 2
    assert "use --no-tty" in capsys.readouterr().err


def test_no_robot_listening_exits_1(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    assert main(["--device", "sim", "--no-tty", "--connect", endpoint, "--connect-wait", "0.5"]) == 1
    err = capsys.readouterr().err
    assert "waiting for the robot" in err and f"error: cannot reach {endpoint}: Unable to connect" in err
    assert "orchestrator.rs" not in err  # zenoh's source location is not for the operator


def test_default_station_name_is_a_key_chunk() -> None:
    assert re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", default_station_name())


def test_tty_mode_takes_single_key_presses_and_quit_releases(tmp_path: Path) -> None:
    pool = Sessions()
    try:
        rig = make_rig(pool)
        rig.stream_state()
        master, slave = os.openpty()
        station = subprocess.Popen(
            [sys.executable, "-m", "vlaconf.teleop.station_cli", "--device", "sim", "--connect", rig.endpoint,
             "--station", "desk-t"], stdin=slave, stdout=slave, stderr=subprocess.PIPE,
            env={**os.environ, "COLUMNS": "120", "LINES": "60", "TERM": "xterm"})
        os.close(slave)
        screen = bytearray()

        def drain() -> None:
            while select.select([master], [], [], 0.05)[0]:
                try:
                    screen.extend(os.read(master, 65536))
                except OSError:
                    return

        try:
            wait_for(lambda: (drain(), b"VLAConf operator station" in screen)[1], timeout_s=30,
                     what="the live view")
            wait_for(lambda: (drain(), b"online" in screen)[1], what="the robot in the view")
            os.write(master, b"\x1b[AC")  # an arrow key (ignored), then C: take control unasked
            wait_for(lambda: (drain(), rig.control.arbiter.holder == "desk-t")[1], what="the claim")
            wait_for(lambda: rig.leader.claimed, what="the stream")
            os.write(master, b"q")
            wait_for(lambda: (drain(), station.poll() is not None)[1], what="the station to quit")
            assert station.returncode == 0
            assert rig.control.arbiter.released  # quitting released the claim
        finally:
            if station.poll() is None:
                station.kill()
            station.wait(timeout=10)
            os.close(master)
    finally:
        pool.close()


class Lines:
    """A subprocess's stdout lines, read on a thread; `wait` for a line matching a pattern."""

    def __init__(self, proc: subprocess.Popen[str]):
        self.proc, self.seen = proc, []
        self._q: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._q.put(line.rstrip("\n"))

    def wait(self, pattern: str, timeout_s: float = 60.0) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=0.1)
            except queue.Empty:
                continue
            self.seen.append(line)
            if (m := re.search(pattern, line)) is not None:
                return m
        raise AssertionError(f"no line matching {pattern!r} in {timeout_s} s; got:\n" + "\n".join(self.seen))

    def send(self, key: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(key + "\n")
        self.proc.stdin.flush()


@pytest.mark.slow
def test_station_answers_an_alert_and_the_episode_records_the_handoff(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # The session help budget counts ALERT steps: over a one-episode session the default 20 %
    # closes the alert at step 38, 0.5 s after it opens, before a station on the wall clock can
    # answer. The full budget leaves the alert its 10 s timeout.
    sup = yaml.safe_load(default_config_path().read_text())
    sup["trigger"]["session_help_budget"] = 1.0
    (tmp_path / "supervisor.yaml").write_text(yaml.safe_dump(sup))
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    # The station starts first: it retries until the robot listens.
    station = subprocess.Popen(
        [sys.executable, "-m", "vlaconf.teleop.station_cli", "--device", "sim", "--no-tty",
         "--connect", endpoint, "--station", "desk-1", "--connect-wait", "120"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1, env=env)
    # --realtime: lockstep runs the 11 s episode in about 0.4 s of wall time, faster than any
    # station on the wall clock can claim.
    robot = subprocess.Popen(
        [sys.executable, "-m", "vlaconf.runtime.cli", "--task", "cup_on_table", "--episodes", "1", "--assist",
         "--trigger-script", "30-40", "--telemetry", "--leader", "remote", "--zenoh-listen", endpoint,
         "--realtime", "--supervisor-config", str(tmp_path / "supervisor.yaml"), "-v"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    lines = Lines(station)
    try:
        lines.wait(r"^alert fr3 raised \S+ step 30 ", timeout_s=120)
        lines.send("c")
        lines.wait(r"^claim fr3: ok: granted \(holder desk-1\)")
        lines.wait(r"^state fr3 engaging -> teleop")
        for key in ("7", "+", "+", "+"):  # turn the wrist a little while in control
            lines.send(key)
        lines.wait(r"^sim jog joint 7 -> \+0\.06 rad")
        time.sleep(0.5)
        lines.send("0")  # the nudges back to zero: the hand-back starts where the policy left off
        time.sleep(0.5)  # in all, about 15 control steps in control (the robot runs on the wall clock)
        lines.send("r")  # hand back (or the 4-chunk budget already did)
        lines.wait(r"^stopped streaming to fr3: control is back with the robot")
        end = lines.wait(r"^episode fr3 0 end success \S+ steps \d+ handoffs (\d+) teleop_steps (\d+)")
        out, err = robot.communicate(timeout=120)
        assert int(end.group(1)) >= 1 and int(end.group(2)) > 0, "\n".join(lines.seen) + out + err
        assert robot.returncode == 0, err
        m = re.search(r"handoffs (\d+) teleop steps (\d+)", out)
        assert m is not None, out
        assert int(m.group(1)) >= 1 and int(m.group(2)) > 0, out
        lines.send("q")
        assert station.wait(timeout=30) == 0
    finally:
        for proc in (station, robot):
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)


def test_a_station_host_needs_no_simulator_policy_or_gello_extra() -> None:
    code = ("import sys, vlaconf.teleop.station_cli; "
            "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))")
    loaded = set(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                                timeout=60).stdout.split())
    heavy = {"torch", "mujoco", "pinocchio", "ruckig", "cv2", "dynamixel_sdk", "serial"}
    assert loaded.isdisjoint(heavy), loaded & heavy
