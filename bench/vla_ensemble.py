"""A diagnostic: the built-in VLA with temporal ensembling of its chunks' joint targets.

`bench/policy.py --ensemble DECAY` runs episodes with this wrapper, usually with a short
`--execute-steps` (a chunk each 1-2 steps instead of 8). Each inference keeps the chunks
still covering a step ahead, and row i of the chunk it returns (meant for step `obs.step`
+ i) is the weighted mean of every kept chunk's joint target for that step, weights
exp(-DECAY * k) with k = 0 for the oldest (ACT's convention: older predictions count
more, so a new chunk bends the motion instead of replacing it). The closure stays the
newest chunk's (a grasp decision is not averaged). Diagnostic: it asks whether chunks that
disagree from one inference to the next, not any one chunk, cost the precise grasps.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt
from vla_trace import Wrapped  # bench/ is on sys.path wherever this module is imported

from vlaconf.policies.base import Observation, PolicyOutput
from vlaconf.policies.builtin_vla import BuiltinVLA


class Ensembled(Wrapped):
    """`vla` whose returned joint targets average the overlapping chunks (see the module)."""

    def __init__(self, vla: BuiltinVLA, decay: float):
        if decay < 0:
            raise ValueError(f"--ensemble decay must be >= 0, got {decay}")
        self.vla, self.decay = vla, decay
        self.kept: list[tuple[int, npt.NDArray[np.float64]]] = []  # (origin step, chunk)

    def reset(self, *, instruction: str, seed: int) -> None:
        self.kept = []
        self.vla.reset(instruction=instruction, seed=seed)

    def infer(self, obs: Observation) -> PolicyOutput:
        out = self.vla.infer(obs)
        now = obs.step
        self.kept = [(o, a) for o, a in self.kept if now <= o + len(a) - 1 and o < now]
        self.kept.append((now, out.actions))
        rows = out.actions.copy()
        for i in range(len(rows)):
            preds = [a[now + i - o, :7] for o, a in self.kept if now + i - o < len(a)]
            w = np.exp(-self.decay * np.arange(len(preds)))
            rows[i, :7] = np.average(np.asarray(preds), axis=0, weights=w)
        return dataclasses.replace(out, actions=rows)
