"""Who gets help, and when: each trigger's help step per test episode, under two protocols.

A trigger is a per-step risk r_t (larger = more likely to fail) of a passive episode; it
fires at the first control step whose running max max(r_1..r_t) reaches a threshold. Every
trigger here is causal (r_t reads only the prefix), so on deterministic lockstep episodes
that step is where the live trigger fires (`rollouts.py`).

- retrospective (the paper's coverage protocol): the threshold is set on the *test*
  episodes' complete passive trajectories so that exactly round(c N) of them fire (ties
  broken by a fixed random order). It uses no outcome but does see the test trajectories.
- online (leak-free): the threshold is fixed on the calibration episodes only, as the
  share of them that would have fired; the test episodes then fire or not, and the help
  rate is whatever it turns out to be.

Risks: the CFN score s_t (VLAConf, VLAConf-NoStep) and the feature baselines' step scores
as `confidence/baselines.py` defines them; Time: r_t = t (a fixed step); Task-Prior: the
task's calibration failure logit, constant; Random: an episode-level uniform score (nested
subsets, as the paper), arriving at a seeded random step in [1, the task's shortest demo
length), so the help time carries no information either.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vlaconf.confidence.episodes import Episode

F64 = npt.NDArray[np.float64]
NO_HELP = -1  # help step of an episode its trigger never fires on


def _unit(text: str) -> float:
    """A uniform [0, 1) number fixed by `text` (blake2b), independent of the process."""
    h = hashlib.blake2b(text.encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") / 2.0**64


@dataclass(frozen=True, kw_only=True)
class Risks:
    """running[i]: (T_i,) running-max risk of episode i (-inf: not armed yet)."""

    running: tuple[F64, ...]

    @property
    def maxima(self) -> F64:
        return np.asarray([r.max() if np.isfinite(r).any() else -np.inf for r in self.running])


def _running(step_risk: F64) -> F64:
    """Running max over the rows a trigger can act on: not row 0 (the supervisor's
    `min_step` is 1) and not the judged last row (the episode ends there)."""
    r = np.array(step_risk, dtype=np.float64)
    r[0] = -np.inf
    r[-1] = -np.inf
    out: F64 = np.maximum.accumulate(r)
    return out


def risks_from_scores(scores: Sequence[F64]) -> Risks:
    return Risks(running=tuple(_running(s) for s in scores))


def random_risks(episodes: Sequence[Episode], horizon: dict[str, int]) -> Risks:
    """Episode-level score u(uid), from a random step in [1, horizon[task]) (-inf before)."""
    out = []
    for e in episodes:
        at = 1 + int(_unit(e.uid + "/step") * max(1, horizon[e.task] - 1))
        r = np.full(e.length, -np.inf)
        r[at:] = _unit(e.uid)  # empty when the episode ended before its step
        out.append(_running(r))
    return Risks(running=tuple(out))


def _order(episodes: Sequence[Episode], maxima: F64) -> npt.NDArray[np.int64]:
    """Episodes by decreasing max risk, ties in a fixed random order (by uid)."""
    tie = np.asarray([_unit(e.uid + "/tie") for e in episodes])
    return np.lexsort((tie, -maxima)).astype(np.int64)


def help_steps_at(risks: Risks, threshold: float, chosen: npt.NDArray[np.bool_]) -> npt.NDArray[np.int64]:
    """First step with running risk >= threshold for the chosen episodes, else NO_HELP."""
    out = np.full(len(risks.running), NO_HELP, dtype=np.int64)
    for i, r in enumerate(risks.running):
        if chosen[i]:
            hit = np.flatnonzero(r >= threshold)
            out[i] = int(hit[0]) if len(hit) else NO_HELP
    return out


def retrospective(risks: Risks, episodes: Sequence[Episode], coverage: float) -> npt.NDArray[np.int64]:
    """Help steps when exactly round(coverage N) test episodes are helped."""
    m = risks.maxima
    k = round(coverage * len(m))
    chosen = np.zeros(len(m), dtype=bool)
    if k == 0:
        return np.full(len(m), NO_HELP, dtype=np.int64)
    order = _order(episodes, m)
    chosen[order[:k]] = True
    chosen &= np.isfinite(m)
    return help_steps_at(risks, float(m[order[k - 1]]), chosen)


def threshold_for(maxima_cal: F64, coverage: float) -> float:
    """Smallest threshold at which at most `coverage` of the calibration episodes fire."""
    m = np.sort(maxima_cal[np.isfinite(maxima_cal)])[::-1]
    k = int(np.floor(coverage * len(maxima_cal) + 1e-9))  # how many may fire
    if k >= len(m):
        return float(m[-1]) if len(m) else np.inf
    # strictly above the (k+1)-th largest: the k largest fire, the rest do not
    return float(np.nextafter(m[k], np.inf))


def online(risks_test: Risks, maxima_cal: F64, coverage: float) -> tuple[npt.NDArray[np.int64], float]:
    """Help steps on the test episodes with the threshold fixed from calibration."""
    thr = threshold_for(maxima_cal, coverage)
    chosen = np.ones(len(risks_test.running), dtype=bool)
    return help_steps_at(risks_test, thr, chosen), thr
