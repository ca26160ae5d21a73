"""The handoff state machine: an explicit (state, event) -> state table, with engage and chunk logic.

AUTONOMOUS: the policy drives. ALERT: confidence fell, the operator is alerted, the
policy still drives. ENGAGING: the operator claimed; the follower converges to the
leader (refused while any joint is more than `engage_max_rad` away, at most
`converge_rad_per_step` per step once within). TELEOP: the leader drives, for at most
K chunks. RETURNING: a Ruckig transition back to the policy. SAFE_STOP: braked to
rest; only an operator reset leaves it.

Every cell of `TABLE` is written out, staying put included, so a reader sees what each
event does in each state and a test checks every cell.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np

from vlaconf.supervisor.collision import FloatArray
from vlaconf.supervisor.config import HandoffConfig


class State(StrEnum):
    AUTONOMOUS = "autonomous"
    ALERT = "alert"
    ENGAGING = "engaging"
    TELEOP = "teleop"
    RETURNING = "returning"
    SAFE_STOP = "safe_stop"


class Event(StrEnum):
    LOW_CONFIDENCE = "low_confidence"  # the trigger fired (p_t < tau, budget left)
    CONFIDENT = "confident"  # a reading at or above tau
    CLAIM = "claim"  # the operator takes the alert
    RELEASE = "release"  # the operator hands back
    ALIGNED = "aligned"  # follower within aligned_rad of the leader
    CHUNK_BUDGET_USED = "chunk_budget_used"  # K teleop chunks done
    HELP_BUDGET_EXHAUSTED = "help_budget_exhausted"
    TIMEOUT = "timeout"  # the current state's timeout ran out
    RETURNED = "returned"  # the transition back to the policy finished
    SAFETY_VIOLATION = "safety_violation"  # a safe_stop-level rule fired
    LEADER_STALE = "leader_stale"  # leader reading older than leader_stale_s
    ESTOP = "estop"
    RESET = "reset"  # an operator clears a safe stop


S, E = State, Event
_STOP = {E.SAFETY_VIOLATION: S.SAFE_STOP, E.ESTOP: S.SAFE_STOP}

TABLE: dict[State, dict[Event, State]] = {
    S.AUTONOMOUS: {E.LOW_CONFIDENCE: S.ALERT, E.CLAIM: S.ENGAGING, **_STOP},
    S.ALERT: {E.CLAIM: S.ENGAGING, E.CONFIDENT: S.AUTONOMOUS, E.TIMEOUT: S.AUTONOMOUS,
              E.HELP_BUDGET_EXHAUSTED: S.AUTONOMOUS, **_STOP},
    # Giving up, a dead leader or no alignment in time: hand back through a transition.
    S.ENGAGING: {E.ALIGNED: S.TELEOP, E.RELEASE: S.RETURNING, E.LEADER_STALE: S.RETURNING,
                 E.TIMEOUT: S.RETURNING, **_STOP},
    # Nobody is in control when the leader goes stale mid-teleop: stop, do not guess.
    S.TELEOP: {E.CHUNK_BUDGET_USED: S.RETURNING, E.RELEASE: S.RETURNING, E.LEADER_STALE: S.SAFE_STOP,
               **_STOP},
    S.RETURNING: {E.RETURNED: S.AUTONOMOUS, E.TIMEOUT: S.SAFE_STOP, **_STOP},
    S.SAFE_STOP: {E.RESET: S.AUTONOMOUS},
}
# Every other (state, event) leaves the state unchanged; written out so the table is total.
for _state in State:
    for _event in Event:
        TABLE[_state].setdefault(_event, _state)


class Handoff:
    """One robot's handoff state, with the ENGAGING convergence and the TELEOP chunk count."""

    def __init__(self, config: HandoffConfig):
        self.config = config
        self.state = State.AUTONOMOUS
        self.history: list[tuple[State, Event, State]] = []  # changes only
        self._teleop_steps = 0

    def fire(self, event: Event) -> State:
        """Apply one event; returns the new state."""
        new = TABLE[self.state][event]
        if new is not self.state:
            self.history.append((self.state, event, new))
            if new is State.TELEOP:
                self._teleop_steps = 0
        self.state = new
        return new

    def engage_target(self, leader_q: FloatArray, follower_q: FloatArray) -> tuple[FloatArray | None, bool]:
        """ENGAGING: (next follower target or None = refuse and hold, aligned).

        leader_q, follower_q: (7,) [rad]; follower_q is the last commanded (or measured) pose.
        """
        c = self.config
        diff = np.asarray(leader_q, dtype=np.float64) - np.asarray(follower_q, dtype=np.float64)
        gap = float(np.max(np.abs(diff)))
        if gap > c.engage_max_rad:
            return None, False
        step = np.clip(diff, -c.converge_rad_per_step, c.converge_rad_per_step)
        target: FloatArray = np.asarray(follower_q, dtype=np.float64) + step
        return target, float(np.max(np.abs(diff - step))) <= c.aligned_rad

    def teleop_step(self) -> bool:
        """Count one TELEOP control step; True once K chunks of `chunk_steps` are used."""
        self._teleop_steps += 1
        return self._teleop_steps >= self.config.teleop_chunks * self.config.chunk_steps

    @property
    def teleop_chunks_used(self) -> int:
        return -(-self._teleop_steps // self.config.chunk_steps)
