"""A simulated teleoperator: a leader arm moved by a scripted expert (sim only).

This is not a human and not a device: it stands in for the operator at the GELLO
station in simulation, so assisted episodes can run unattended. It reacts to the
supervisor's states passed to `notify`:

- `alert`: after `reaction_delay_s` [s] (the operator noticing and reaching for the
  leader) it claims, with the leader arm put where it sees the follower, plus
  `engage_offset_rad` on every joint (a sloppy match; above the engage limit the
  supervisor refuses to engage);
- `engaging`: it holds the leader still while the follower converges;
- `teleop`: the expert, reset and started from the leader's pose, plans chunks the
  way the control loop runs a policy (re-planned every `execute_steps` rows), and
  the leader follows their rows, one per control step; `tremor_rad` adds seeded
  Gaussian noise to each reading (operator skill);
- anything else: it lets go (intent cleared) and waits for the next alert.

The expert reads privileged simulator state from the follower's observation (the
scripted experts can take over from any state). `release_after_steps` makes it hand
back early; `stale_after_steps` freezes the leader's timestamp after that many
teleop steps (a dead leader), both for tests of those paths.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from vlaconf.policies.base import Observation, Policy
from vlaconf.policies.ik import IKError
from vlaconf.teleop.leader import FloatArray, LeaderError, LeaderReading, OperatorIntent, check_fresh


@dataclass(frozen=True, kw_only=True)
class SimLeaderConfig:
    reaction_delay_s: float = 0.5  # [s] from the alert to the claim
    engage_offset_rad: float = 0.0  # [rad] leader minus follower at the claim, every joint
    execute_steps: int = 8  # rows of each expert chunk followed before re-planning
    tremor_rad: float = 0.0  # [rad] std of the noise on each reading
    stale_s: float = 0.5  # [s] a reading older than this is stale (the supervisor's limit)
    release_after_steps: int | None = None  # hand back after this many teleop steps
    stale_after_steps: int | None = None  # stop updating after this many teleop steps
    seed: int = 0


class SimLeader:
    """`Leader` for simulation, driven by `expert` (a scripted `Policy` of the task)."""

    name = "sim"

    def __init__(self, expert: Policy, config: SimLeaderConfig | None = None):
        self.expert = expert
        self.config = config or SimLeaderConfig()
        if self.config.execute_steps > expert.metadata.chunk:
            raise ValueError(f"execute_steps {self.config.execute_steps} exceeds the expert's "
                             f"chunk of {expert.metadata.chunk} rows")
        self._rng = np.random.default_rng(self.config.seed)
        self._intent = OperatorIntent()
        self._obs: Observation | None = None
        self._q: FloatArray | None = None
        self._q_prev: FloatArray | None = None
        self._grip = 0.0
        self._t = 0.0  # [s] sim time of the leader's newest pose
        self._alert_at: float | None = None
        self._driving = False
        self._teleop_steps = 0
        self._plan: tuple[int, FloatArray] | None = None  # (step of row 0, rows (H, 8))
        self.plans = 0  # expert chunks planned (for reports and tests)
        self.expert_failures = 0  # chunks the expert could not plan (IK found no solution)

    # --- Leader protocol ----------------------------------------------------------------

    @property
    def claimed(self) -> bool:
        return self._intent.claimed

    @property
    def released(self) -> bool:
        return self._intent.released

    def read(self) -> LeaderReading:
        if self._q is None or self._obs is None:
            raise LeaderError("simulated leader: no observation yet")
        q = self._q
        if self.config.tremor_rad > 0:
            q = q + self._rng.normal(0.0, self.config.tremor_rad, 7)
        reading = LeaderReading(q=q, gripper=float(np.clip(self._grip, 0.0, 1.0)), timestamp=self._t)
        return check_fresh(self.name, reading, self._obs.timestamp, self.config.stale_s)

    def observe(self, obs: Observation) -> None:
        """Advance the simulated operator to this control step (call before `read`)."""
        c = self.config
        self._obs = obs
        if self._q is None:  # the leader rests where the follower starts
            self._q, self._grip, self._t = obs.q.copy(), float(obs.gripper_command), obs.timestamp
        noticed = self._alert_at is not None and obs.timestamp - self._alert_at >= c.reaction_delay_s - 1e-9
        if noticed and not self._intent.claimed:
            self._q = obs.q + c.engage_offset_rad  # the operator matches the leader by eye
            self._grip, self._t = float(obs.gripper_command), obs.timestamp
            self._intent.claim()
        if not self._driving:
            if self._intent.claimed:
                self._t = obs.timestamp  # held still, but a live reading
            return
        self._teleop_steps += 1
        if c.stale_after_steps is not None and self._teleop_steps > c.stale_after_steps:
            return  # a dead leader: the pose and its timestamp freeze
        if c.release_after_steps is not None and self._teleop_steps >= c.release_after_steps:
            self._intent.release()
        self._follow(obs)

    def notify(self, state: str, step: int) -> None:
        if state == "alert":
            if self._alert_at is None and self._obs is not None:
                self._alert_at = self._obs.timestamp
        elif state == "engaging":
            pass  # hold the leader still while the follower converges
        elif state == "teleop":
            if not self._driving and self._obs is not None:
                self._driving = True
                self._teleop_steps = 0
                self._plan = None
                self.expert.reset(instruction=self._obs.instruction, seed=self.config.seed)
        else:  # control is not (or no longer) with the operator: let go
            self._driving = False
            self._alert_at = None
            self._plan = None
            self._intent.clear()

    def close(self) -> None:
        return None

    # --- the expert moving the leader ---------------------------------------------------

    def _follow(self, obs: Observation) -> None:
        """Move the leader to the expert's row for this step, planning a chunk when due.

        The expert plans from the leader's pose, not the follower's (lagging) measured
        one: the operator's hand is on the leader, and planning from it keeps the
        leader's path continuous across the expert's chunks.
        """
        assert self._q is not None
        step = obs.step
        i = 0 if self._plan is None else step - self._plan[0]
        if self._plan is None or i >= self.config.execute_steps or i >= len(self._plan[1]):
            dq = np.zeros(7) if self._q_prev is None else (self._q - self._q_prev) / self._period()
            view = dataclasses.replace(obs, q=self._q.copy(), dq=dq)
            try:
                rows = np.asarray(self.expert.infer(view).actions, dtype=np.float64)
            except IKError:
                # The operator cannot move the leader where the expert wants it (the arm was
                # left near its reach limit): the leader stops, its reading goes stale, and
                # the supervisor's leader-stale rule ends the handoff; the run goes on.
                self.expert_failures += 1
                self._plan = None
                return
            self._plan, i = (step, rows), 0
            self.plans += 1
        rows = self._plan[1]
        self._q_prev = self._q
        self._q = rows[i, :7].copy()
        self._grip = float(rows[i, 7])
        self._t = obs.timestamp

    def _period(self) -> float:
        return 1.0 / self.expert.metadata.control_hz
