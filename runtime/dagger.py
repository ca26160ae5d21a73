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
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from vlaconf.policies.base import Observation, Policy, PolicyMetadata, PolicyOutput


@dataclass(frozen=True, kw_only=True)
class JudgedOutput(PolicyOutput):
    """A policy's output plus its disagreement with the expert.

    deviation_rad: the largest joint difference [rad] between the two chunks over the
    rows the loop executes before the next chunk; deviation_m: the largest distance [m]
    between their TCP positions on those rows (None where the judge has no FK);
    gripper_disagrees: whether the two chunks' gripper closures fall on different sides
    of 0.5 on any of those rows."""

    deviation_rad: float = 0.0
    deviation_m: float | None = None
    gripper_disagrees: bool = False


class Kinematics(Protocol):
    """TCP poses of joint rows: q (N, 7) [rad] -> positions (N, 3) [m, world] and rotations
    (N, 3, 3) (`policies.vla_kinematics.TcpKinematics`, Pinocchio FK)."""

    def poses(self, q: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        ...


def chunk_deviation(a: npt.NDArray[Any], b: npt.NDArray[Any], kinematics: Kinematics | None = None
                    ) -> tuple[float, float | None, bool]:
    """Two chunks' rows (n, 8) -> (largest joint difference [rad], largest TCP distance [m]
    or None without `kinematics`, whether their closures fall on different sides of 0.5)."""
    dev = float(np.max(np.abs(a[:, :7] - b[:, :7])))
    grip = bool(np.any((a[:, 7] > 0.5) != (b[:, 7] > 0.5)))
    dist = None
    if kinematics is not None:
        pa, _ = kinematics.poses(a[:, :7])
        pb, _ = kinematics.poses(b[:, :7])
        dist = float(np.max(np.linalg.norm(pa - pb, axis=1)))
    return dev, dist, grip


class JudgedPolicy:
    """`policy`, with `judge` (the task's scripted expert) run on the same observation.
    `kinematics` adds the TCP distance: a joint threshold is coarse at the hand (0.12 rad on
    the shoulder is about 7 cm at 0.6 m reach), a grasp misses by 1 cm."""

    def __init__(self, policy: Policy, judge: Policy, *, rows: int = 8,
                 kinematics: Kinematics | None = None):
        if rows < 1 or rows > policy.metadata.chunk:
            raise ValueError(f"rows {rows} not in 1..{policy.metadata.chunk}")
        self.policy, self.judge, self.rows, self.kinematics = policy, judge, rows, kinematics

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
        dev, dist, grip = chunk_deviation(out.actions[:n], ref[:n], self.kinematics)
        return JudgedOutput(actions=out.actions, features=out.features, deviation_rad=dev,
                            deviation_m=dist, gripper_disagrees=grip)


class ExpertAgreement:
    """`ConfidenceSource` (runtime/assist.py) from `JudgedOutput`s: `p_low` while the newest
    chunk deviates from the expert's by more than `threshold_rad` on any joint, or (with
    `threshold_m`) their TCPs part by more than `threshold_m` metres, or (with `gripper`) it
    opens or closes where the expert does not; no reading otherwise."""

    name = "expert-agreement"

    def __init__(self, threshold_rad: float = 0.15, *, threshold_m: float | None = None,
                 gripper: bool = True, p_low: float = 0.0):
        if threshold_rad <= 0:
            raise ValueError(f"threshold_rad must be > 0, got {threshold_rad}")
        if threshold_m is not None and not threshold_m > 0:
            raise ValueError(f"threshold_m must be > 0, got {threshold_m}")
        self.threshold_rad, self.threshold_m = threshold_rad, threshold_m
        self.gripper, self.p_low = gripper, p_low
        self._low = False

    def reset(self) -> None:
        self._low = False

    def on_chunk(self, output: PolicyOutput) -> None:
        if not isinstance(output, JudgedOutput):
            raise TypeError("ExpertAgreement needs the policy wrapped in JudgedPolicy "
                            "(sim only: the judge reads privileged state)")
        far = False
        if self.threshold_m is not None:
            if output.deviation_m is None:
                raise TypeError("ExpertAgreement(threshold_m=...) needs JudgedPolicy(kinematics=...): "
                                "the judged output has no TCP distance")
            far = output.deviation_m > self.threshold_m
        self._low = far or output.deviation_rad > self.threshold_rad or (
            self.gripper and output.gripper_disagrees)

    def reading(self, obs: Observation) -> float | None:
        return self.p_low if self._low else None
