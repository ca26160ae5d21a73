"""Expert agreement as a handoff trigger (sim only): corrective data for DAgger rounds.

NOT a confidence estimate. In simulation the scripted expert of the task can say, from
the same observation, where it would go; `JudgedPolicy` runs it beside the policy on
every inference and attaches how far the two chunks disagree. `ExpertAgreement` turns
a disagreement above `threshold_rad` into a low reading, so the assisted loop hands
over to the simulated teleoperator (the same expert on a leader arm) for at most K
chunks. The recorded `intervention` rows of such rollouts are the expert's commands
from states the policy itself reached: HG-DAgger's corrective data, which
`vlaconf-policy train --corrections DIR` trains on. Readings are recorded with source
"expert-agreement", never passed off as an estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vlaconf.policies.base import Observation, Policy, PolicyMetadata, PolicyOutput


@dataclass(frozen=True, kw_only=True)
class JudgedOutput(PolicyOutput):
    """A policy's output plus its disagreement with the expert.

    deviation_rad: the largest joint difference [rad] between the two chunks over the
    rows the loop executes before the next chunk; gripper_disagrees: whether the two
    chunks' gripper closures fall on different sides of 0.5 on any of those rows."""

    deviation_rad: float = 0.0
    gripper_disagrees: bool = False


class JudgedPolicy:
    """`policy`, with `judge` (the task's scripted expert) run on the same observation."""

    def __init__(self, policy: Policy, judge: Policy, *, rows: int = 8):
        if rows < 1 or rows > policy.metadata.chunk:
            raise ValueError(f"rows {rows} not in 1..{policy.metadata.chunk}")
        self.policy, self.judge, self.rows = policy, judge, rows

    @property
    def metadata(self) -> PolicyMetadata:
        return self.policy.metadata

    def reset(self, *, instruction: str, seed: int) -> None:
        self.policy.reset(instruction=instruction, seed=seed)
        self.judge.reset(instruction=instruction, seed=seed)

    def infer(self, obs: Observation) -> JudgedOutput:
        out = self.policy.infer(obs)
        ref = self.judge.infer(obs).actions
        n = min(self.rows, len(out.actions), len(ref))
        a, b = out.actions[:n], ref[:n]
        dev = float(np.max(np.abs(a[:, :7] - b[:, :7])))
        grip = bool(np.any((a[:, 7] > 0.5) != (b[:, 7] > 0.5)))
        return JudgedOutput(actions=out.actions, features=out.features, deviation_rad=dev,
                            gripper_disagrees=grip)


class ExpertAgreement:
    """`ConfidenceSource` (runtime/assist.py) from `JudgedOutput`s: `p_low` while the newest
    chunk deviates from the expert's by more than `threshold_rad` on any joint (or, with
    `gripper`, opens or closes where the expert does not), no reading otherwise."""

    name = "expert-agreement"

    def __init__(self, threshold_rad: float = 0.15, *, gripper: bool = True, p_low: float = 0.0):
        if threshold_rad <= 0:
            raise ValueError(f"threshold_rad must be > 0, got {threshold_rad}")
        self.threshold_rad, self.gripper, self.p_low = threshold_rad, gripper, p_low
        self._low = False

    def reset(self) -> None:
        self._low = False

    def on_chunk(self, output: PolicyOutput) -> None:
        if not isinstance(output, JudgedOutput):
            raise TypeError("ExpertAgreement needs the policy wrapped in JudgedPolicy "
                            "(sim only: the judge reads privileged state)")
        self._low = output.deviation_rad > self.threshold_rad or (
            self.gripper and output.gripper_disagrees)

    def reading(self, obs: Observation) -> float | None:
        return self.p_low if self._low else None
