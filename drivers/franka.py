"""Franka arm and hand over `franky-control` (libfranka's network protocol).

`FrankaArm` streams absolute joint targets at the control rate as pre-empting
asynchronous `JointMotion`s: each `command(q)` replaces the motion in flight, and
franky's Ruckig planner, inside libfranka's 1 kHz loop, interpolates to the new
target from the current commanded state within the robot's limits scaled by the
configured relative dynamics factor. Python never runs at 1 kHz.

Errors. libfranka reports a reflex or control error (e.g.
`joint_motion_generator_velocity_discontinuity`, a collision reflex) as a
`ControlException` from the motion thread, and a lost connection as a
`NetworkException`; franky surfaces them at the next `poll_motion()`. The arm
then enters a *fault*: the robot has already stopped itself, `fault` names the
error (the libfranka error flags by name where the robot state has them, else
the exception's type and message), every `command` raises `ArmFaultError`, and
`hold()` sends nothing. Only an explicit `recover()` (the operator's decision)
calls `recover_from_errors()` (reconnecting if the connection was lost) and
clears the fault. Nothing recovers by itself.

Holding is a `JointStopMotion`: the arm decelerates to rest within its limits.
The watchdog holds, and counts a trip, when no target arrives within
`command_timeout` [s] while streaming.

franky calls take 0.1–0.8 ms over loopback (measured against franky-sim; see
docs/hardware.md), so they run on the event loop thread rather than hopping to an
executor; a lock serialises them with the watchdog thread.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import math
import threading
import time
from typing import Any

import franky
import numpy as np

from vlaconf.drivers.base import ArmState, DriverError, FloatArray, GripperState, InvalidCommandError
from vlaconf.drivers.description import JointLimits
from vlaconf.drivers.mujoco_arm import check_target

log = logging.getLogger(__name__)

# The 41 libfranka error flags, in `franky.Errors` order (its pickled state is this tuple).
ERROR_FLAGS: tuple[str, ...] = tuple(
    name for name in dir(franky.Errors)
    if not name.startswith("_") and isinstance(getattr(franky.Errors, name), property)
)


class ArmFaultError(DriverError):
    """The arm is in a fault (reflex, control or network error); only `recover()` clears it."""

    def __init__(self, fault: str):
        self.fault = fault
        super().__init__(f"franka arm fault: {fault}; call recover() once the cause is cleared")


def error_names(errors: Any) -> list[str]:
    """libfranka's names of the error flags set in a `franky.Errors` (its own `str`, a JSON list).

    Falls back to franky's attribute names (which differ for one flag) if that text is not a list.
    """
    try:
        names = json.loads(str(errors))
        if isinstance(names, list) and all(isinstance(n, str) for n in names):
            return names
    except ValueError:
        pass
    return [name for name in ERROR_FLAGS if bool(getattr(errors, name, False))]


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _realtime_config(realtime: str) -> Any:
    if realtime == "enforce":
        return franky.RealtimeConfig.Enforce
    if realtime == "ignore":
        return franky.RealtimeConfig.Ignore
    raise ValueError(f"realtime must be 'enforce' or 'ignore', got {realtime!r}")


def connect_robot(host: str, *, realtime: str = "enforce") -> Any:
    """A `franky.Robot` at `host`, or a `DriverError` saying why not."""
    try:
        return franky.Robot(host, realtime_config=_realtime_config(realtime))
    except franky.RealtimeException as exc:
        raise DriverError(
            f"franka at {host}: {exc} (libfranka needs a real-time kernel; "
            "realtime='ignore' only for simulators)") from exc
    except Exception as exc:  # franky.NetworkException, IncompatibleVersionException, ...
        raise DriverError(
            f"cannot connect to the Franka at {host}: {type(exc).__name__}: {exc} "
            "(is the robot on, FCI enabled in Desk, the brakes open, and the host reachable?)"
        ) from exc


class FrankaArm:
    """`Arm` on a Franka (FR3 or Panda) through franky."""

    def __init__(self, host: str, limits: JointLimits, *, dynamics_factor: float,
                 command_timeout: float = 0.2, realtime: str = "enforce",
                 watchdog_period: float = 0.01):
        if not 0.0 < dynamics_factor <= 1.0:
            raise ValueError(f"dynamics_factor must be in (0, 1], got {dynamics_factor}")
        self.host = host
        self._limits = limits
        self.dynamics_factor = dynamics_factor
        self.command_timeout = command_timeout
        self._realtime = realtime
        self._lock = threading.RLock()
        self._robot: Any = connect_robot(host, realtime=realtime)
        self._configure()
        self._fault: str | None = None
        self._streaming = False
        self._last_cmd = 0.0
        self._watchdog_trips = 0
        self.commands_sent = 0
        self._stop = threading.Event()
        self._watchdog = threading.Thread(target=self._watch, args=(watchdog_period,),
                                          name="franka-watchdog", daemon=True)
        self._watchdog.start()

    def _configure(self) -> None:
        self._robot.relative_dynamics_factor = self.dynamics_factor

    # --- Arm protocol -------------------------------------------------------------

    @property
    def limits(self) -> JointLimits:
        return self._limits

    @property
    def watchdog_trips(self) -> int:
        return self._watchdog_trips

    @property
    def fault(self) -> str | None:
        """The error that stopped the arm (None when healthy)."""
        return self._fault

    async def state(self) -> ArmState:
        with self._lock:
            try:
                js = self._robot.current_joint_state
            except Exception as exc:
                self._set_fault(f"{type(exc).__name__}: {exc}")
                raise DriverError(f"franka at {self.host}: cannot read the joint state: {exc}") from exc
            return ArmState(q=np.array(js.position, dtype=np.float64),
                            dq=np.array(js.velocity, dtype=np.float64), timestamp=time.monotonic())

    async def command(self, q_target: FloatArray) -> None:
        target = check_target(q_target, self._limits)
        with self._lock:
            self._poll()
            if self._fault is not None:
                raise ArmFaultError(self._fault)
            motion = franky.JointMotion(franky.JointState(target), return_when_finished=False)
            try:
                self._robot.move(motion, asynchronous=True)
            except Exception as exc:  # franky refused the motion (type change, reuse, ...)
                self._set_fault(f"{type(exc).__name__}: {exc}")
                raise ArmFaultError(self._fault or "") from exc
            self._streaming = True
            self._last_cmd = time.monotonic()
            self.commands_sent += 1

    async def hold(self) -> None:
        with self._lock:
            self._poll()
            self._hold()

    # --- beyond the protocol --------------------------------------------------------

    async def recover(self) -> None:
        """The operator's explicit recovery: libfranka's error recovery, reconnecting if needed."""
        with self._lock:
            try:
                ok = bool(self._robot.recover_from_errors())
            except Exception as exc:  # the connection died with the fault: start a new one
                log.warning("franka at %s: recover_from_errors failed (%s); reconnecting", self.host, exc)
                self._robot = connect_robot(self.host, realtime=self._realtime)
                self._configure()
                ok = bool(self._robot.recover_from_errors())
            if not ok:
                raise DriverError(f"franka at {self.host}: automatic error recovery failed "
                                  f"(still in fault: {self._fault})")
            log.warning("franka at %s: recovered from %s", self.host, self._fault)
            self._fault = None
            self._streaming = False

    def close(self) -> None:
        self._stop.set()
        self._watchdog.join(timeout=1.0)
        with self._lock:
            if self._fault is None and self._streaming:
                with contextlib.suppress(Exception):
                    self._robot.stop()
            self._streaming = False
            self._robot = None  # drop the connection now, not whenever the GC gets to it

    # --- internals ----------------------------------------------------------------

    def _hold(self) -> None:
        """Decelerate to rest; nothing to send when already holding or in a fault."""
        if self._fault is not None or not self._streaming:
            return
        self._streaming = False
        try:
            self._robot.move(franky.JointStopMotion(), asynchronous=True)
        except Exception as exc:
            self._set_fault(f"{type(exc).__name__}: {exc}")

    def _poll(self) -> None:
        """Surface an error raised in franky's motion thread as a fault."""
        if self._fault is not None:
            return
        try:
            self._robot.poll_motion()
        except Exception as exc:
            self._set_fault(self._describe(exc))

    def _describe(self, exc: Exception) -> str:
        names: list[str] = []
        with contextlib.suppress(Exception):
            names = error_names(self._robot.state.last_motion_errors)
        text = f"{type(exc).__name__}: {exc}"
        return f"{', '.join(names)} ({text})" if names else text

    def _set_fault(self, fault: str) -> None:
        if self._fault is None:
            log.error("franka at %s stopped: %s", self.host, fault)
            self._fault = fault
        self._streaming = False

    def _watch(self, period: float) -> None:
        while not self._stop.wait(period):
            with self._lock:
                if self._streaming and time.monotonic() - self._last_cmd > self.command_timeout:
                    self._watchdog_trips += 1
                    self._hold()


class FrankaGripper:
    """`Gripper` on a Franka Hand through franky.

    Closure is binary on the hand: a closure of at least `close_threshold` starts
    a grasp (`grasp(grasp_width, speed, force, epsilon_inner, epsilon_outer)`, so
    the hand squeezes whatever it closes on within that width window), anything
    below starts a move to fully open. A command is sent only when the binary
    decision changes; both run asynchronously (the hand takes about a second).

    While a hand command is in flight its connection is busy: reading the width
    then crashes franky 2.0 (a segfault, reproduced against franky-sim), and a
    second connection is refused by franky-sim's hand server. So `state()` reads
    the width only between commands and otherwise returns the last reading, with
    that reading's timestamp (so its age is visible).
    """

    def __init__(self, host: str, *, max_width: float, speed: float, force: float,
                 grasp_width: float = 0.02, epsilon_inner: float = 0.02,
                 epsilon_outer: float = 0.06, close_threshold: float = 0.5):
        self.host = host
        self.max_width = max_width
        self.speed = speed
        self.force = force
        self.grasp_width = grasp_width
        self.epsilon_inner = epsilon_inner
        self.epsilon_outer = epsilon_outer
        self.close_threshold = close_threshold
        self._lock = threading.Lock()
        try:
            self._gripper = franky.Gripper(host)
        except Exception as exc:
            raise DriverError(f"cannot connect to the Franka Hand at {host}: "
                              f"{type(exc).__name__}: {exc}") from exc
        self._closure = 0.0
        self._closed: bool | None = None
        self._future: Any = None
        self.commands_sent = 0
        self.grasped: bool | None = None  # result of the last finished grasp
        self._width = self._read_width()
        self._width_time = time.monotonic()

    def _read_width(self) -> float:
        try:
            return float(self._gripper.width)
        except Exception as exc:
            raise DriverError(f"franka hand at {self.host}: cannot read its width: {exc}") from exc

    def _idle(self) -> bool:
        """True when no hand command is in flight (and collects the finished one's result)."""
        if self._future is None:
            return True
        try:
            done = bool(self._future.wait(0))
        except Exception as exc:
            self._future = None
            raise DriverError(f"franka hand at {self.host}: {type(exc).__name__}: {exc}") from exc
        if done:
            result = bool(self._future.get())
            if self._closed:
                self.grasped = result
            self._future = None
        return done

    async def state(self) -> GripperState:
        with self._lock:
            if self._idle():
                self._width, self._width_time = self._read_width(), time.monotonic()
            return GripperState(width=self._width, command=self._closure, timestamp=self._width_time)

    async def command(self, closure: float) -> None:
        value = float(closure)
        if not math.isfinite(value):
            raise InvalidCommandError(f"gripper: non-finite closure {closure!r}")
        with self._lock:
            self._closure = float(np.clip(value, 0.0, 1.0))
            close = self._closure >= self.close_threshold
            if close == self._closed:
                return
            if not self._idle():
                # The hand runs one command at a time: stop the one in flight first.
                with contextlib.suppress(Exception):
                    self._gripper.stop()
                with contextlib.suppress(Exception):
                    self._future.wait(2.0)
                self._future = None
            try:
                if close:
                    self._future = self._gripper.grasp_async(
                        self.grasp_width, self.speed, self.force,
                        epsilon_inner=self.epsilon_inner, epsilon_outer=self.epsilon_outer)
                else:
                    self._future = self._gripper.move_async(self.max_width, self.speed)
            except Exception as exc:
                raise DriverError(f"franka hand at {self.host}: {type(exc).__name__}: {exc}") from exc
            self._closed = close
            self.commands_sent += 1

    def close(self) -> None:
        """Let a hand command in flight finish (at most 3 s), then drop the connection now.

        franky's asynchronous hand commands run on their own thread; leaving one in
        flight (or its future) to interpreter teardown can crash the process on exit.
        It does not call `stop()`: against franky-sim that can block for good.
        """
        with self._lock:
            if self._future is not None:
                with contextlib.suppress(Exception):
                    self._future.wait(3.0)
                self._future = None
            self._gripper = None

    def wait(self, timeout: float) -> bool:
        """Block until the hand command in flight finishes (True) or `timeout` [s] passes."""
        with self._lock:
            if self._future is not None:
                self._future.wait(timeout)
            return self._idle()
