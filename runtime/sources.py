"""Where the assisted loop's confidence comes from: the `ConfidenceSource` protocol and its
implementations.

- `EstimatorConfidence`: the VLAConf estimator on the policy's features. With the policy
  wrapped in `PreparingPolicy`, each chunk's per-chunk work (`Estimator.prepare`) runs on
  the inference thread and only `Estimator.update` runs on the control thread.
- `ScheduledConfidence`: NOT an estimate; injected low readings in step windows, for tests
  and demos of the scripted policy (which has no features).
- `TappedConfidence`: wraps any source and keeps each step's reading for telemetry.
(`runtime/dagger.py` adds `ExpertAgreement`, the sim-only DAgger trigger.)
"""

from __future__ import annotations

import re
from typing import Protocol

from vlaconf.confidence.estimator import Estimator, PreparedTap
from vlaconf.confidence.tap import FeatureTap
from vlaconf.policies.base import Observation, Policy, PolicyMetadata, PolicyOutput


class ConfidenceSource(Protocol):
    name: str

    def reset(self) -> None: ...

    def on_chunk(self, output: PolicyOutput) -> None: ...

    def reading(self, obs: Observation) -> float | None:
        """This step's calibrated p_success, or None (no reading: never triggers)."""
        ...


class EstimatorConfidence:
    """VLAConf: each chunk's features prepared once (`Estimator.prepare`; on the inference
    thread when the policy is wrapped in `PreparingPolicy`), `Estimator.update` every step."""

    name = "vlaconf"

    def __init__(self, estimator: Estimator):
        self.estimator = estimator
        self._prepared: PreparedTap | None = None  # the installed chunk's (control thread)
        # Set on the inference thread by `prepare`, read in `on_chunk`: one attribute
        # assignment of an immutable pair, so no lock.
        self._ready: tuple[FeatureTap, PreparedTap] | None = None
        self.prepared_off_loop = 0  # chunks whose features were prepared on the inference thread

    def reset(self) -> None:
        self.estimator.reset()
        self._prepared = self._ready = None

    def prepare(self, features: FeatureTap) -> None:
        """Inference thread, right after the forward pass: the chunk's per-chunk work."""
        if not features.is_empty:
            self._ready = (features, self.estimator.prepare(features))

    def on_chunk(self, output: PolicyOutput) -> None:
        f = output.features
        if f.visual is None and f.language is None:
            raise ValueError("the policy emits no features: the VLAConf estimator cannot score it "
                             "(the scripted policy has none; use a feature-tapping policy)")
        ready = self._ready
        if ready is not None and ready[0] is f:
            self._prepared = ready[1]
            self.prepared_off_loop += 1
        else:  # not wrapped (or another tap): prepare here, on the control thread
            self._prepared = self.estimator.prepare(f)

    def reading(self, obs: Observation) -> float | None:
        if self._prepared is None:
            return None
        # obs.step is 0-based; the estimator counts steps from 1 (strictly increasing).
        return self.estimator.update(self._prepared, obs.state, obs.step + 1).p_success


class PreparingPolicy:
    """Policy wrapper: after each `infer` (on the loop's inference thread) hands the chunk's
    features to `EstimatorConfidence.prepare`, so that work stays off the control loop."""

    def __init__(self, inner: Policy, source: EstimatorConfidence):
        self.inner, self.source = inner, source

    @property
    def metadata(self) -> PolicyMetadata:
        return self.inner.metadata

    def reset(self, *, instruction: str, seed: int) -> None:
        self.inner.reset(instruction=instruction, seed=seed)

    def infer(self, obs: Observation) -> PolicyOutput:
        out = self.inner.infer(obs)
        self.source.prepare(out.features)
        return out


class ScheduledConfidence:
    """NOT a confidence estimate: `p_low` inside the given step windows, no reading elsewhere.

    For tests and demos of the assisted loop with a policy that has no features (the
    scripted expert). Windows are inclusive (first, last) control steps, parsed from
    "40-60,200-210". Its readings are recorded with source "schedule".
    """

    name = "schedule"

    def __init__(self, windows: list[tuple[int, int]], p_low: float = 0.0):
        if any(a > b or a < 0 for a, b in windows):
            raise ValueError(f"bad step windows {windows}")
        self.windows, self.p_low = windows, p_low

    @classmethod
    def parse(cls, text: str, p_low: float = 0.0) -> ScheduledConfidence:
        windows = []
        for part in text.split(","):
            m = re.fullmatch(r"\s*(\d+)\s*-\s*(\d+)\s*", part)
            if m is None:
                raise ValueError(f"trigger script {text!r}: expected windows like '40-60,200-210'")
            windows.append((int(m.group(1)), int(m.group(2))))
        return cls(windows, p_low)

    def reset(self) -> None:
        return None

    def on_chunk(self, output: PolicyOutput) -> None:
        return None

    def reading(self, obs: Observation) -> float | None:
        return self.p_low if any(a <= obs.step <= b for a, b in self.windows) else None


class TappedConfidence:
    """A `ConfidenceSource` wrapper that remembers each step's reading for telemetry.

    `AssistHook` reads confidence once per step before the loop's sinks run, so a sink
    asking `reading_at(step)` for the current step gets that step's reading (None when
    the step had none, or for any other step).
    """

    def __init__(self, inner: ConfidenceSource):
        self.inner = inner
        self.name = inner.name
        self._last: tuple[int, float] | None = None

    def reset(self) -> None:
        self._last = None
        self.inner.reset()

    def on_chunk(self, output: PolicyOutput) -> None:
        self.inner.on_chunk(output)

    def reading(self, obs: Observation) -> float | None:
        p = self.inner.reading(obs)
        self._last = None if p is None else (obs.step, float(p))
        return p

    def reading_at(self, step: int) -> float | None:
        last = self._last
        return last[1] if last is not None and last[0] == step else None
