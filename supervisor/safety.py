"""The safety filter: every joint target the arm is sent is checked here, whatever its source.

Rules (predicate -> response, declared in `configs/supervisor/default.yaml`):
- non_finite: NaN/inf or a wrong shape;
- position: outside [q_min + margin, q_max - margin];
- jump, velocity, acceleration: the step from the previous sent target (or the
  measured state after a hold) moves a joint more than `jump_max_rad`, or implies
  |dq| > dq_max * factor or |ddq| > ddq_max * factor at the control period;
- gripper: closure outside [0, 1];
- self_collision, workspace, table: at `swept_points` configurations on the straight
  joint-space path from the previous target to the new one (the last is the target),
  any enabled hull pair collides, or a link's box corner leaves the workspace box or
  comes below table_z + table_margin;
- manipulability: sqrt(det(J J^T)) of the TCP Jacobian at the target below the floor.

Clampable rules are projected per joint in that order (position last, so limits
win); any other response stops the chain: reject_and_hold sends a hold (the driver
brakes to rest; the gripper keeps its state), safe_stop does the same and latches
until the next episode. Each rule's first violation in an episode is logged with its
commanded, filtered and sent values; every violation is counted.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol, TypeVar

import numpy as np

from vlaconf.drivers.description import RobotDescription
from vlaconf.supervisor.collision import ArmGeometry, Bounds, FloatArray, load_disabled_pairs
from vlaconf.supervisor.config import SafetyConfig, default_config_path

log = logging.getLogger(__name__)
_SEVERITY = {"clamp": 0, "reject_and_hold": 1, "safe_stop": 2}
_EPS = 1e-12


@dataclass(frozen=True)
class Violation:
    rule: str
    response: str
    detail: str


@dataclass(frozen=True)
class FilterResult:
    """q: the target to send [rad] or None (hold); action: pass, clamp, hold or safe_stop."""

    q: FloatArray | None
    gripper: float | None
    action: str
    violations: tuple[Violation, ...] = ()


@dataclass(frozen=True)
class SafetyEvent:
    """A rule's first violation in an episode. Arrays as lists [rad]; None = nothing sent."""

    step: int
    rule: str
    response: str
    detail: str
    commanded: list[float] | None
    filtered: list[float] | None
    sent: list[float] | None


@dataclass
class _EpisodeLog:
    counts: dict[str, int] = field(default_factory=dict)
    events: list[SafetyEvent] = field(default_factory=list)


class SafetyFilter:
    """Stateful per episode: it remembers the last sent target to judge the next step."""

    def __init__(self, robot: RobotDescription, config: SafetyConfig, *, period_s: float,
                 config_dir: Path | None = None):
        if robot.name not in config.disabled_pairs:
            raise ValueError(f"supervisor config has no disabled_pairs entry for robot {robot.name!r}")
        base = config_dir if config_dir is not None else default_config_path().parent
        ws = config.workspace
        bounds = Bounds(box_min=(ws.box_min[0], ws.box_min[1], ws.box_min[2]),
                        box_max=(ws.box_max[0], ws.box_max[1], ws.box_max[2]),
                        floor_z=ws.table_z + ws.table_margin,
                        contact_links=frozenset(ws.contact_links.get(robot.name, [])),
                        contact_floor_z=ws.table_z - ws.contact_depth)
        disabled = load_disabled_pairs(config.disabled_pairs[robot.name], robot, base)
        self.geometry = ArmGeometry(robot, disabled, bounds)
        self.config, self.dt = config, period_s
        lim, m = robot.limits, config.position_margin_rad
        self._q_lo, self._q_hi = lim.q_min + m, lim.q_max - m
        self._v_max = lim.dq_max * config.dynamics_factor
        self._a_max = lim.ddq_max * config.dynamics_factor
        # Step boxes [rad per control period]: jump and velocity are fixed, acceleration moves with v_prev.
        self._step_hi = np.minimum(config.jump_max_rad, self._v_max * period_s)
        self._step_lo = -self._step_hi
        self._a_dt2 = self._a_max * period_s * period_s
        self._fractions = np.arange(1, config.swept_points + 1) / config.swept_points
        self._ref_q: FloatArray | None = None
        self._ref_v = np.zeros(7)
        self.safe_stopped = False
        self.log = _EpisodeLog()

    def reset(self) -> None:
        """New episode: forget the previous target, the latch and the episode's log."""
        self._ref_q, self.safe_stopped, self.log = None, False, _EpisodeLog()

    # --- the check -----------------------------------------------------------------

    def check(self, q: FloatArray | None, gripper: float | None, *, measured_q: FloatArray,
              measured_dq: FloatArray, step: int) -> FilterResult:
        """Filter one command. measured_q, measured_dq: (7,) the arm's state this cycle [rad, rad/s]."""
        grip, grip_viol = self._gripper(gripper)
        if self.safe_stopped:
            return FilterResult(q=None, gripper=None, action="safe_stop")
        if q is None:  # a hold: the next target is judged from where the arm is
            self._ref_q = None
            return self._finish(q, FilterResult(q=None, gripper=grip, action="pass",
                                                violations=tuple(grip_viol)), step)
        arr = np.asarray(q, dtype=np.float64)
        if arr.shape != (7,) or not np.all(np.isfinite(arr)):
            return self._respond(q, None, [*grip_viol, self._viol("non_finite", f"target {arr.tolist()}")],
                                 grip, step)
        ref_q = self._ref_q if self._ref_q is not None else np.asarray(measured_q, dtype=np.float64)
        ref_v = self._ref_v if self._ref_q is not None else np.asarray(measured_dq, dtype=np.float64)
        target, viols = self._clamp(arr, ref_q, ref_v)
        viols = [*grip_viol, *viols]
        if not any(v.response != "clamp" for v in viols):
            viols += self._geometric(ref_q, target)
        return self._respond(arr, target, viols, grip, step, ref_q=ref_q)

    def _viol(self, rule: str, detail: str) -> Violation:
        return Violation(rule=rule, response=getattr(self.config.rules, rule).response, detail=detail)

    def _gripper(self, g: float | None) -> tuple[float | None, list[Violation]]:
        if g is None:
            return None, []
        if not np.isfinite(g):
            return None, [self._viol("gripper", f"closure {g}")]  # no change beats a guess
        if 0.0 <= g <= 1.0:
            return float(g), []
        return float(np.clip(g, 0.0, 1.0)), [self._viol("gripper", f"closure {g:.4f} outside [0, 1]")]

    def _clamp(self, q: FloatArray, ref_q: FloatArray, ref_v: FloatArray) -> tuple[FloatArray, list[Violation]]:
        """Project the step onto the jump, velocity and acceleration boxes, then the position box."""
        viols: list[Violation] = []
        delta = q - ref_q
        # Fast path (the usual case): inside the intersection of the three step boxes.
        pred = ref_v * self.dt
        lo = np.maximum(self._step_lo, pred - self._a_dt2)
        hi = np.minimum(self._step_hi, pred + self._a_dt2)
        target = q
        if (delta < lo).any() or (delta > hi).any():  # slow path: find which rule, clip in order
            delta = self._clip_step(delta, ref_v, viols)
            target = ref_q + delta
        if not ((target < self._q_lo).any() or (target > self._q_hi).any()):
            return target, viols
        inside = np.clip(target, self._q_lo, self._q_hi)
        if np.any(np.abs(inside - target) > _EPS):
            j = int(np.argmax(np.abs(inside - target)))
            viols.append(self._viol("position", f"joint {j + 1} at {target[j]:.4f} rad, limits with margin "
                                                f"[{self._q_lo[j]:.4f}, {self._q_hi[j]:.4f}]"))
        return inside, viols

    def _clip_step(self, delta: FloatArray, ref_v: FloatArray, viols: list[Violation]) -> FloatArray:
        """Clip the step to the jump, velocity and acceleration boxes in turn, noting each that bit."""
        dt, c = self.dt, self.config
        boxes = (
            ("jump", -c.jump_max_rad, c.jump_max_rad),
            ("velocity", -self._v_max * dt, self._v_max * dt),
            ("acceleration", (ref_v - self._a_max * dt) * dt, (ref_v + self._a_max * dt) * dt),
        )
        for rule, lo, hi in boxes:
            lo7 = np.broadcast_to(lo, 7)
            hi7 = np.maximum(lo7, hi)  # an empty acceleration box (v_prev beyond v_max): brake hardest
            clipped = np.clip(delta, lo7, hi7)
            if np.any(np.abs(clipped - delta) > _EPS):
                j = int(np.argmax(np.abs(clipped - delta)))
                viols.append(self._viol(rule, f"joint {j + 1} step {delta[j]:+.4f} rad, "
                                              f"allowed [{lo7[j]:+.4f}, {hi7[j]:+.4f}]"))
                delta = clipped
        return delta

    def _geometric(self, ref_q: FloatArray, target: FloatArray) -> list[Violation]:
        """Self-collision, workspace and table along the swept path, manipulability at the target."""
        geo = self.geometry
        hit = geo.first_contact_on_path(ref_q, target, self._fractions)
        if hit is not None:
            return [self._viol(hit[0], f"{hit[1]} / {hit[2]} at {hit[3]:.0%} of the step")]
        w = geo.manipulability(target)
        if w < self.config.manipulability_min:
            return [self._viol("manipulability", f"{w:.4f} < {self.config.manipulability_min}")]
        return []

    def _respond(self, commanded: FloatArray | None, target: FloatArray | None, viols: list[Violation],
                 grip: float | None, step: int, *, ref_q: FloatArray | None = None) -> FilterResult:
        worst = max((_SEVERITY[v.response] for v in viols), default=-1)
        if worst >= 1:  # not sent: the arm brakes to rest, the next step is judged from there
            self._ref_q = None
            self.safe_stopped = worst == 2
            res = FilterResult(q=None, gripper=None, action="safe_stop" if worst == 2 else "hold",
                               violations=tuple(viols))
            return self._finish(commanded, res, step, filtered=target)
        assert target is not None and ref_q is not None
        v_new = (target - ref_q) / self.dt
        self._ref_q, self._ref_v = target, v_new
        res = FilterResult(q=target, gripper=grip, action="clamp" if viols else "pass", violations=tuple(viols))
        return self._finish(commanded, res, step, filtered=target)

    def _finish(self, commanded: FloatArray | None, res: FilterResult, step: int,
                filtered: FloatArray | None = None) -> FilterResult:
        for v in res.violations:
            self.log.counts[v.rule] = self.log.counts.get(v.rule, 0) + 1
            if self.log.counts[v.rule] > 1:
                continue
            event = SafetyEvent(step=step, rule=v.rule, response=v.response, detail=v.detail,
                                commanded=_as_list(commanded), filtered=_as_list(filtered),
                                sent=_as_list(res.q))
            self.log.events.append(event)
            log.warning("safety %s (%s) at step %d: %s; commanded %s filtered %s sent %s", v.rule,
                        v.response, step, v.detail, event.commanded, event.filtered, event.sent)
        return res

    def report(self) -> dict[str, object]:
        """For the episode record: violation counts per rule, first events, whether it safe-stopped."""
        return {"safety_counts": dict(self.log.counts), "safe_stopped": self.safe_stopped,
                "safety_events": [e.__dict__.copy() for e in self.log.events]}


def _as_list(a: FloatArray | None) -> list[float] | None:
    return None if a is None else [round(float(x), 6) for x in np.asarray(a).ravel()]


class CommandLike(Protocol):
    """The fields of the runtime's `Command` the filter reads (a frozen dataclass)."""

    __dataclass_fields__: ClassVar[dict[str, Any]]

    @property
    def q(self) -> FloatArray | None: ...

    @property
    def gripper(self) -> float | None: ...

    @property
    def source(self) -> str: ...


class ObservationLike(Protocol):
    @property
    def q(self) -> FloatArray: ...

    @property
    def dq(self) -> FloatArray: ...

    @property
    def step(self) -> int: ...


C = TypeVar("C", bound=CommandLike)


class SafetyFilterHook:
    """A `LoopHook` (duck-typed) that replaces every command by its filtered version.

    Put it last among the hooks so it sees what would be sent, whatever the source.
    A held or safe-stopped command comes back with q=None, gripper=None, source="hold".
    """

    def __init__(self, safety: SafetyFilter):
        self.filter = safety
        self.episodes: list[dict[str, object]] = []  # one report per finished episode

    def on_episode_start(self, spec: object) -> None:
        self.filter.reset()

    def on_chunk(self, output: object, obs: object) -> None:
        return None  # chunks are checked row by row as they are sent

    def on_step(self, obs: ObservationLike, proposed: C) -> C:
        res = self.filter.check(proposed.q, proposed.gripper, measured_q=obs.q, measured_dq=obs.dq,
                                step=obs.step)
        if res.action in ("pass", "clamp"):
            return dataclasses.replace(proposed, q=res.q, gripper=res.gripper)
        return dataclasses.replace(proposed, q=None, gripper=None, source="hold")

    def on_episode_end(self, result: object) -> None:
        report = self.filter.report()
        self.episodes.append(report)
        notes = getattr(result, "notes", None)
        if isinstance(notes, dict):
            notes.update(report)
        if report["safety_counts"]:
            log.info("episode safety summary: %s", report["safety_counts"])
