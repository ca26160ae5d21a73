"""`MissedGraspExpert`: a task's scripted expert that misses some grasps on purpose and
then recovers, for demos of the retry the plain and noise-injected demos never show.

Why. The built-in VLA's failures are grasps that close a centimetre or more off the knob,
the duck or the towel's corner (docs/policy_runs.md), after which it carries on with the
fingers closed on air. The expert never misses, so no demo shows a hand closed on nothing
opening again and re-approaching, nor a hand low and beside its target rising to go round.

How. Two copies of the expert run side by side on the same observation. The *aimed* copy
sees the current target's position moved by a seeded offset (`MissTarget`): it descends
beside the target, closes on air, finds it holds nothing and opens, as the expert does after
any missed grasp. Its rows are sent. The *true* copy sees the real state, and its rows for
the same control steps are the labels (`label_for`, recorded by `vlaconf-sim collect --miss`
as `action.expert`, as DART demos record theirs). Both copies plan from the chunk actually
sent (the true copy is told it with `Retimed.follow`), so the labels are the expert's
commands from the state the arm is in.

A target's miss is spent when the aimed copy has closed at it (its phase names the target's
grasp) and the commanded gripper, seen at an inference, is open again, or 2 s after that
close (`SPEND_AFTER_STEPS`). The aimed copy then sees the real position of that target and
re-approaches it properly; a retry of one target, or letting go of the knob after the
swing, does not spend the next target's miss. After the last miss the two copies agree.

Frames: world; offsets in m. The per-episode draw is seeded by the episode seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from vlaconf.policies.base import Observation, Policy, PolicyMetadata, PolicyOutput

FloatArray = npt.NDArray[np.float64]
_SALT = 0x6D697373  # keeps the miss draw apart from other users of the episode seed
# Control steps after the aimed copy's close at which its miss is spent even if the gripper
# is still closed: fingers that caught the edge of the knob's ball read as a hold to a copy
# that sees the knob elsewhere, and it would swing at the wrong hinge arc until the time
# limit. 2 s at 15 Hz: a close on air has opened again by then (0.5 s squeeze, then open).
SPEND_AFTER_STEPS = 30


@dataclass(frozen=True, kw_only=True)
class MissTarget:
    """One grasp the aimed copy may miss: `key` is the `Observation.sim_state` entry it sees
    moved (a (3,) position or an (N, 3) vertex array, moved as a whole) by `min_m`..`max_m`
    in a random xy direction plus `rise_min_m`..`rise_m` upwards; `grasp` is the word of the expert's
    closing phase at this target ("close_knob": "knob"; "" for any closing phase)."""

    key: str
    min_m: float
    max_m: float
    rise_m: float = 0.0
    rise_min_m: float = 0.0
    grasp: str = ""

    def __post_init__(self) -> None:
        if not (0.0 <= self.min_m <= self.max_m and 0.0 <= self.rise_min_m <= self.rise_m):
            raise ValueError(f"MissTarget {self.key}: need 0 <= min_m <= max_m and 0 <= "
                             f"rise_min_m <= rise_m, got {self.min_m}, {self.max_m}, "
                             f"{self.rise_min_m}, {self.rise_m}")

    def draw(self, rng: np.random.Generator) -> FloatArray:
        angle = rng.uniform(0.0, 2 * math.pi)
        r = rng.uniform(self.min_m, self.max_m)
        return np.array([r * math.cos(angle), r * math.sin(angle), rng.uniform(self.rise_min_m, self.rise_m)])


# Per task, the grasps in the order the expert makes them. Offsets follow the VLA's measured
# misses (docs/policy_runs.md): the duck 3-10 cm off for most missed grasps, the towel's pinch
# 1-2 cm off its grasp point; the knob 12-19 mm off or 10-14 mm high where the lid stayed
# shut (z1, `bench/duck_grasp.py --point knob`). A knob pinch off sideways blocks on the
# ball's edge or post, which the expert opens from after `DuckExpertConfig.blocked_time`; a
# high one closes on air. The towel's offset is larger than its misses: 1-2 cm in a random
# direction still pinched cloth in 3 of 3 trials; the fingers must land past the corner's
# tip to close on air. The cup has none: its grasp works.
MISS_TARGETS: dict[str, tuple[MissTarget, ...]] = {
    "duck_into_cooker": (MissTarget(key="knob_pos", min_m=0.005, max_m=0.018, rise_m=0.020,
                                    grasp="knob"),
                         MissTarget(key="duck_pos", min_m=0.03, max_m=0.08, grasp="duck")),
    "fold_towel": (MissTarget(key="towel_verts", min_m=0.025, max_m=0.040),),
}


def miss_targets(task: str) -> tuple[MissTarget, ...]:
    """The task's `MissTarget`s; a task without any is refused by name."""
    if task not in MISS_TARGETS:
        raise ValueError(f"missed-grasp demos (--miss) are built for {sorted(MISS_TARGETS)}, "
                         f"not {task!r}")
    return MISS_TARGETS[task]


class MissedGraspExpert:
    """`Policy`: `aimed`'s chunks (missing the drawn targets), labelled by `true`'s."""

    def __init__(self, true: Policy, aimed: Policy, *, targets: tuple[MissTarget, ...],
                 share: float):
        """true, aimed: two instances of the task's expert (never the same object: each keeps
        its own phase); share: probability that each target's first grasp is missed."""
        if true is aimed:
            raise ValueError("MissedGraspExpert needs two expert instances, got one twice")
        if not 0.0 < share <= 1.0:
            raise ValueError(f"MissedGraspExpert share must be in (0, 1], got {share}")
        # Without it the true copy plans from its own unsent path, and its rows are no labels.
        if not callable(getattr(true, "follow", None)):
            raise TypeError(f"MissedGraspExpert's true copy must take the sent chunk "
                            f"(`Retimed.follow`); {type(true).__name__} has no follow()")
        self.true, self.aimed, self.targets, self.share = true, aimed, targets, share
        self.pending: list[tuple[MissTarget, FloatArray]] = []
        self.spent: list[str] = []
        self._armed_at: int | None = None  # step the aimed copy closed at the pending target
        # (origin step, sent rows, true rows) of the latest chunks, newest last.
        self._chunks: list[tuple[int, FloatArray, FloatArray]] = []

    @property
    def metadata(self) -> PolicyMetadata:
        m = self.aimed.metadata
        return PolicyMetadata(name=f"missed_{m.name}", chunk=m.chunk, control_hz=m.control_hz,
                              uses_images=False)

    def reset(self, *, instruction: str, seed: int) -> None:
        self.true.reset(instruction=instruction, seed=seed)
        self.aimed.reset(instruction=instruction, seed=seed)
        rng = np.random.default_rng([_SALT, seed])
        # Draw every target's offset whether or not it is missed, so the share alone decides.
        draws = [(t, t.draw(rng), rng.random() < self.share) for t in self.targets]
        self.pending = [(t, off) for t, off, missed in draws if missed]
        self.spent, self._armed_at, self._chunks = [], None, []

    def infer(self, obs: Observation) -> PolicyOutput:
        if self._armed_at is not None and (obs.gripper_command <= 0.5
                                           or obs.step - self._armed_at >= SPEND_AFTER_STEPS):
            self.spent.append(self.pending.pop(0)[0].key)  # closed at it, and open again
            self._armed_at = None
        true_rows = np.asarray(self.true.infer(obs).actions, dtype=np.float64)
        sent = np.asarray(self.aimed.infer(self._aimed_view(obs)).actions, dtype=np.float64)
        self.true.follow(obs.step, sent)  # type: ignore[attr-defined]  # checked in __init__
        phase = str(getattr(self.aimed, "phase", ""))
        if (self._armed_at is None and self.pending and phase.startswith("close")
                and self.pending[0][0].grasp in phase):
            self._armed_at = obs.step
        n = min(len(sent), len(true_rows))
        self._chunks = [*self._chunks[-3:], (obs.step, sent[:n], true_rows[:n])]
        return PolicyOutput(actions=sent)

    def _aimed_view(self, obs: Observation) -> Observation:
        if not self.pending:
            return obs
        target, offset = self.pending[0]
        if target.key not in obs.sim_state:
            raise ValueError(f"MissedGraspExpert: Observation.sim_state has no {target.key!r} "
                             f"(has {sorted(obs.sim_state)})")
        moved = np.asarray(obs.sim_state[target.key], dtype=np.float64) + offset
        return replace(obs, sim_state={**obs.sim_state, target.key: moved})

    def label_for(self, step: int, due: FloatArray) -> FloatArray:
        """(8,) the true expert's row for control `step` (joints [rad], closure), given `due`,
        the row of a sent chunk that the loop ran then: from the newest kept chunk whose row
        for `step` is `due` (a chunk is installed some steps after its origin,
        `runtime/chunks.py`). `due` itself where no kept chunk sent it (a hold's NaN row)."""
        for origin, sent, true_rows in reversed(self._chunks):
            i = step - origin
            if 0 <= i < len(sent) and np.allclose(sent[i], due, atol=1e-6, equal_nan=False):
                out: FloatArray = true_rows[i].copy()
                return out
        return np.array(due, dtype=np.float64)
