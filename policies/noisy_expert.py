"""`NoisyExpert`: a task's scripted expert with injected joint noise, the stand-in policy for
tasks the built-in VLA does not yet cover (issue #6: "the scripted expert with injected
noise as the policy until then").

Noise. Each joint target row gets an offset from a per-episode Ornstein-Uhlenbeck path in
joint space, indexed by control step (row i of the chunk inferred at step k gets the
path's value at step k + i, so overlapping chunks agree where they overlap). Each joint's
offset has stationary standard deviation `std_rad` and correlation time `tau_s`: a slow
wander of a few millimetres at the hand, like a policy's drift, rather than white jitter
the servo would filter out. The expert stays closed-loop: it replans every chunk from the
target in force, so it corrects what it can see; what it cannot correct is the offset of
the rows it is sending, and a pinch or a place made while the offset is large fails. The
path is seeded by the episode seed, so an episode is reproducible. The gripper column is
the expert's.

Features. A scripted expert has no learned backbone. Its tap exposes what it acts on: the
task's key points from the privileged sim state (`sim.key_points`, 12 floats, missing
points 0) as the pooled "visual" vector, and the task's one-hot as the pooled "language"
vector. The VLAConf estimator then runs on genuine, if privileged, features and genuine
failures; its figures are not the paper's VLA-feature figures, and the docs say so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vlaconf.confidence.tap import FeatureTap
from vlaconf.policies.base import Observation, Policy, PolicyMetadata, PolicyOutput
from vlaconf.sim.key_points import SIZE as KEY_POINT_SIZE
from vlaconf.sim.key_points import environment_state

FloatArray = npt.NDArray[np.float64]
_SALT = 0x6E6F6973  # keeps the noise stream apart from other users of the episode seed


@dataclass(frozen=True, kw_only=True)
class ExpertNoise:
    """The injected noise; std_rad = 0 gives the expert's own chunks (with its features)."""

    # [rad] stationary std of each joint's offset: 0.004 rad is a few mm at the FR3's hand,
    # inside the towel pinch's +-5 mm (FACTS.md) most of the time, so some grasps fail: 64 of
    # 80 towel episodes succeeded at 0.004, 2 of 8 at 0.006 (docs/assist.md).
    std_rad: float = 0.004
    # [s] correlation time: one second drifts across a grasp instead of averaging out in it.
    tau_s: float = 1.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.std_rad) and self.std_rad >= 0):
            raise ValueError(f"ExpertNoise.std_rad must be finite and >= 0, got {self.std_rad}")
        if not (np.isfinite(self.tau_s) and self.tau_s > 0):
            raise ValueError(f"ExpertNoise.tau_s must be finite and > 0, got {self.tau_s}")


class OUPath:
    """An Ornstein-Uhlenbeck path in R^n sampled at a fixed period, grown on demand."""

    def __init__(self, n: int, std: float, tau_s: float, period_s: float, seed: int):
        self._decay = float(np.exp(-period_s / tau_s))
        self._kick = std * float(np.sqrt(1.0 - self._decay ** 2))
        self._rng = np.random.default_rng([_SALT, seed])
        self._path = [self._rng.normal(0.0, std, n)]  # stationary from step 0

    def at(self, steps: npt.NDArray[np.int64]) -> FloatArray:
        """(len(steps), n) offsets at the control steps `steps` (>= 0)."""
        while len(self._path) <= int(steps.max()):
            self._path.append(self._decay * self._path[-1]
                              + self._kick * self._rng.standard_normal(len(self._path[-1])))
        return np.stack([self._path[int(k)] for k in steps])


class NoisyExpert:
    """`Policy`: `expert`'s chunks plus the OU offset, with a key-point `FeatureTap`."""

    def __init__(self, expert: Policy, *, task: str, tasks: tuple[str, ...],
                 noise: ExpertNoise | None = None):
        """expert: the task's scripted expert (already re-timed); task: its name, one of
        `tasks` (the one-hot's order)."""
        if task not in tasks:
            raise ValueError(f"task {task!r} is not one of {tasks}")
        self.expert, self.noise = expert, noise or ExpertNoise()
        self._language = np.zeros(len(tasks), np.float32)
        self._language[tasks.index(task)] = 1.0
        self._path: OUPath | None = None

    @property
    def metadata(self) -> PolicyMetadata:
        m = self.expert.metadata
        return PolicyMetadata(name=f"noisy_{m.name}", chunk=m.chunk, control_hz=m.control_hz,
                              uses_images=False)

    @property
    def tap_widths(self) -> tuple[int, int]:
        """(visual, language) widths of the pooled tap, for the estimator's header check."""
        return KEY_POINT_SIZE, len(self._language)

    def reset(self, *, instruction: str, seed: int) -> None:
        self.expert.reset(instruction=instruction, seed=seed)
        m = self.expert.metadata
        self._path = OUPath(7, self.noise.std_rad, self.noise.tau_s, 1.0 / m.control_hz, seed)

    def infer(self, obs: Observation) -> PolicyOutput:
        if self._path is None:
            raise RuntimeError("NoisyExpert.infer before reset()")
        out = self.expert.infer(obs)
        rows = np.array(out.actions, dtype=np.float64)
        if self.noise.std_rad > 0:
            rows[:, :7] += self._path.at(obs.step + np.arange(len(rows)))
        return PolicyOutput(actions=rows, features=self.features(obs))

    def offset_at(self, step: int) -> FloatArray:
        """(7,) the joint offset [rad] added to the row meant for control `step` (a chunk's row
        i is meant for step origin + i, `runtime/chunks.py`): sent row minus this is the
        expert's own row, the DART training target (`vlaconf-sim collect --noise`)."""
        if self._path is None:
            raise RuntimeError("NoisyExpert.offset_at before reset()")
        offset: FloatArray = self._path.at(np.array([step]))[0]
        return offset

    def features(self, obs: Observation) -> FeatureTap:
        """The pooled tap of `obs`: key points (missing ones 0) and the task's one-hot."""
        visual = np.nan_to_num(environment_state(obs.sim_state), nan=0.0)
        return FeatureTap(visual=visual, language=self._language.copy())
