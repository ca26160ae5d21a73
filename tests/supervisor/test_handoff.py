"""The handoff table, cell by cell against a spec written out here, and the engage / chunk rules."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.supervisor.config import HandoffConfig
from vlaconf.supervisor.handoff import TABLE, Event, Handoff, State

# Rows: events; columns: AUTONOMOUS ALERT ENGAGING TELEOP RETURNING SAFE_STOP ("." = stay).
SPEC = """
low_confidence         ALERT      .          .          .          .          .
confident              .          AUTONOMOUS .          .          .          .
claim                  ENGAGING   ENGAGING   .          .          .          .
release                .          .          RETURNING  RETURNING  .          .
aligned                .          .          TELEOP     .          .          .
chunk_budget_used      .          .          .          RETURNING  .          .
help_budget_exhausted  .          AUTONOMOUS .          .          .          .
timeout                .          AUTONOMOUS RETURNING  .          SAFE_STOP  .
returned               .          .          .          .          AUTONOMOUS .
safety_violation       SAFE_STOP  SAFE_STOP  SAFE_STOP  SAFE_STOP  SAFE_STOP  .
leader_stale           .          .          RETURNING  SAFE_STOP  .          .
estop                  SAFE_STOP  SAFE_STOP  SAFE_STOP  SAFE_STOP  SAFE_STOP  .
reset                  .          .          .          .          .          AUTONOMOUS
"""
COLUMNS = [State.AUTONOMOUS, State.ALERT, State.ENGAGING, State.TELEOP, State.RETURNING, State.SAFE_STOP]


def _spec() -> dict[tuple[State, Event], State]:
    out = {}
    for line in SPEC.strip().splitlines():
        name, *cells = line.split()
        for state, cell in zip(COLUMNS, cells, strict=True):
            out[(state, Event(name))] = state if cell == "." else State[cell]
    return out


CELLS = sorted(_spec().items(), key=lambda kv: (kv[0][0].value, kv[0][1].value))


def test_spec_covers_every_cell():
    assert {k for k, _ in CELLS} == {(s, e) for s in State for e in Event}
    assert {(s, e) for s in TABLE for e in TABLE[s]} == {k for k, _ in CELLS}


@pytest.mark.parametrize(("cell", "expected"), CELLS, ids=[f"{s.value}-{e.value}" for (s, e), _ in CELLS])
def test_cell(cell, expected):
    state, event = cell
    h = Handoff(HandoffConfig())
    h.state = state
    assert h.fire(event) is expected
    assert h.history == ([] if expected is state else [(state, event, expected)])


def test_a_full_handoff_cycle():
    h = Handoff(HandoffConfig())
    for ev in (Event.LOW_CONFIDENCE, Event.CLAIM, Event.ALIGNED, Event.CHUNK_BUDGET_USED, Event.RETURNED):
        h.fire(ev)
    assert h.state is State.AUTONOMOUS
    assert [new for _, _, new in h.history] == [State.ALERT, State.ENGAGING, State.TELEOP, State.RETURNING,
                                               State.AUTONOMOUS]


def test_engaging_refuses_beyond_08_rad_and_converges_005_per_step():
    h = Handoff(HandoffConfig())
    follower = np.zeros(7)
    leader = np.zeros(7)
    leader[2] = 0.81
    assert h.engage_target(leader, follower) == (None, False)
    leader[2] = 0.30
    leader[5] = -0.02
    steps, q, aligned = 0, follower, False
    while not aligned:
        target, aligned = h.engage_target(leader, q)
        assert target is not None and np.max(np.abs(target - q)) <= 0.05 + 1e-12
        q, steps = target, steps + 1
    assert steps == 6  # 0.30 rad at 0.05 rad per step
    np.testing.assert_allclose(q, leader, atol=0.02)


def test_teleop_lasts_at_most_k_chunks():
    cfg = HandoffConfig(teleop_chunks=4, chunk_steps=8)
    h = Handoff(cfg)
    h.state = State.ENGAGING
    h.fire(Event.ALIGNED)
    used = [h.teleop_step() for _ in range(32)]
    assert used == [False] * 31 + [True] and h.teleop_chunks_used == 4
    h.fire(Event.CHUNK_BUDGET_USED)
    assert h.state is State.RETURNING
    h.fire(Event.RETURNED)
    h.fire(Event.CLAIM)
    h.fire(Event.ALIGNED)  # a new teleop period starts its own count
    assert not h.teleop_step() and h.teleop_chunks_used == 1
