"""`MissedGraspExpert`: the aimed copy sees the pending target moved and its rows are sent, the
true copy's rows for the same steps are the labels, and a miss is spent only by a close at its
own target that has opened again (or 2 s after it)."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.policies.base import Observation, PolicyMetadata, PolicyOutput
from vlaconf.policies.missed_grasp import (
    MISS_TARGETS,
    SPEND_AFTER_STEPS,
    MissedGraspExpert,
    MissTarget,
    miss_targets,
)

TARGETS = (MissTarget(key="knob_pos", min_m=0.01, max_m=0.02, rise_min_m=0.015, rise_m=0.025,
                      grasp="knob"),
           MissTarget(key="duck_pos", min_m=0.03, max_m=0.08, grasp="duck"))
KNOB, DUCK = np.array([0.5, 0.1, 0.2]), np.array([0.4, -0.1, 0.02])


class _Stub:
    """A stand-in expert: row k's column 0..2 is the knob it sees, 3..5 the duck, 6 the step
    the row is meant for; the phase and closure are set by the test."""

    metadata = PolicyMetadata(name="stub", chunk=4, control_hz=15.0, uses_images=False)

    def __init__(self) -> None:
        self.phase, self.closure = "reach_knob", 0.0
        self.followed: tuple[int, np.ndarray] | None = None

    def reset(self, *, instruction: str, seed: int) -> None:
        self.followed = None

    def infer(self, obs: Observation) -> PolicyOutput:
        rows = np.zeros((4, 8))
        rows[:, :3], rows[:, 3:6] = obs.sim_state["knob_pos"], obs.sim_state["duck_pos"]
        rows[:, 6] = obs.step + np.arange(4)
        rows[:, 7] = self.closure
        return PolicyOutput(actions=rows)

    def follow(self, step: int, rows: np.ndarray) -> None:
        self.followed = (step, rows.copy())


def obs(step: int, closed: bool = False) -> Observation:
    return Observation(q=np.zeros(7), dq=np.zeros(7), gripper_width=0.08,
                       gripper_command=float(closed), instruction="", step=step,
                       timestamp=step / 15, sim_state={"knob_pos": KNOB.copy(), "duck_pos": DUCK.copy()})


def make(share: float = 1.0, seed: int = 3) -> tuple[MissedGraspExpert, _Stub, _Stub]:
    true, aimed = _Stub(), _Stub()
    m = MissedGraspExpert(true, aimed, targets=TARGETS, share=share)
    m.reset(instruction="", seed=seed)
    return m, true, aimed


def test_the_draw_is_seeded_and_inside_each_targets_ranges() -> None:
    a, _, _ = make(seed=3)
    b, _, _ = make(seed=3)
    c, _, _ = make(seed=4)
    assert [k.key for k, _ in a.pending] == ["knob_pos", "duck_pos"]
    for (_, x), (_, y) in zip(a.pending, b.pending, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.pending[0][1], c.pending[0][1])
    knob, duck = a.pending[0][1], a.pending[1][1]
    assert 0.01 <= np.hypot(*knob[:2]) <= 0.02 and 0.015 <= knob[2] <= 0.025
    assert 0.03 <= np.hypot(*duck[:2]) <= 0.08 and duck[2] == 0.0
    # A share below 1 misses some targets; the draws of those kept are the same offsets.
    kept = [make(share=0.5, seed=s)[0] for s in range(40)]
    counts = {len(m.pending) for m in kept}
    assert counts == {0, 1, 2}


def test_the_aimed_rows_are_sent_and_the_true_rows_label_them() -> None:
    m, true, aimed = make()
    offset = m.pending[0][1]
    sent = m.infer(obs(10)).actions
    np.testing.assert_allclose(sent[:, :3], np.tile(KNOB + offset, (4, 1)))  # aimed: moved knob
    np.testing.assert_allclose(sent[:, 3:6], np.tile(DUCK, (4, 1)))  # one target at a time
    assert true.followed is not None and true.followed[0] == 10
    np.testing.assert_array_equal(true.followed[1], sent)  # the true copy plans from what is sent
    label = m.label_for(12, sent[2])
    np.testing.assert_allclose(label[:3], KNOB)
    assert label[6] == 12
    # A row no kept chunk sent (a hold's NaN row) is its own label.
    nan = np.full(8, np.nan)
    assert np.isnan(m.label_for(12, nan)).all()
    # The newest chunk whose row for the step is the row that ran labels it, not merely the
    # newest chunk: a chunk is installed some steps after its origin.
    aimed.closure, true.closure = 1.0, 0.5
    later = m.infer(obs(11)).actions
    assert m.label_for(12, sent[2])[7] == 0.0  # the chunk of step 10 was still in force
    assert m.label_for(12, later[1])[7] == 0.5


def test_only_a_close_at_the_pending_target_spends_its_miss() -> None:
    m, _, aimed = make()
    aimed.phase = "close_duck"  # closing, but not at the knob: the knob's miss stays
    m.infer(obs(0))
    m.infer(obs(8, closed=True))
    m.infer(obs(16))
    assert m.spent == [] and len(m.pending) == 2
    aimed.phase = "close_knob"
    m.infer(obs(24))
    aimed.phase = "squeeze_knob"
    m.infer(obs(32, closed=True))
    assert m.spent == []  # still closed, and not yet 2 s
    aimed.phase = "open"
    sent = m.infer(obs(40))  # open again: spent before this chunk is planned
    assert m.spent == ["knob_pos"]
    np.testing.assert_allclose(sent.actions[:, :3], np.tile(KNOB, (4, 1)))
    np.testing.assert_allclose(sent.actions[0, 3:6], DUCK + m.pending[0][1])
    # A close at the duck that stays closed is spent after SPEND_AFTER_STEPS.
    aimed.phase = "close_duck"
    m.infer(obs(48))
    m.infer(obs(48 + SPEND_AFTER_STEPS - 1, closed=True))
    assert m.pending
    out = m.infer(obs(48 + SPEND_AFTER_STEPS, closed=True)).actions
    assert m.spent == ["knob_pos", "duck_pos"] and not m.pending
    np.testing.assert_allclose(out[0, :6], np.r_[KNOB, DUCK])  # both copies now agree
    np.testing.assert_array_equal(m.label_for(48 + SPEND_AFTER_STEPS, out[0]), out[0])


def test_refusals_name_what_is_wrong() -> None:
    one = _Stub()
    with pytest.raises(ValueError, match="two expert instances"):
        MissedGraspExpert(one, one, targets=TARGETS, share=1.0)
    with pytest.raises(ValueError, match=r"share must be in \(0, 1\]"):
        MissedGraspExpert(_Stub(), _Stub(), targets=TARGETS, share=0.0)
    class _Unfollowing(_Stub):
        follow = None  # type: ignore[assignment]

    with pytest.raises(TypeError, match="_Unfollowing has no follow"):
        MissedGraspExpert(_Unfollowing(), _Stub(), targets=TARGETS, share=1.0)
    with pytest.raises(ValueError, match="MissTarget knob_pos"):
        MissTarget(key="knob_pos", min_m=0.02, max_m=0.01)
    with pytest.raises(ValueError, match="built for .*fold_towel.*not 'cup_on_table'"):
        miss_targets("cup_on_table")
    assert miss_targets("fold_towel") == MISS_TARGETS["fold_towel"]
    m = MissedGraspExpert(_Stub(), _Stub(), targets=(MissTarget(key="lid", min_m=0, max_m=0),),
                          share=1.0)
    m.reset(instruction="", seed=0)
    with pytest.raises(ValueError, match="no 'lid'"):
        m.infer(obs(0))
