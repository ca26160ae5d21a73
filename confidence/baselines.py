"""Baselines with the estimator's interface: per-step failure-risk scores.

Every method maps an episode to step scores (T,) where larger means less likely
to succeed; the protocols then aggregate (u_1, running max) and Platt-calibrate
every method the same way on the same calibration split. `fit` sees the
successful demonstrations (the CFN's training data) and the labelled calibration
episodes; only the supervised baselines (priors, logistic regression) use labels.
Feature baselines read the pooled vector [h^v; h^l; x] standardised on the demos.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt
import torch

from .checkpoint import Checkpoint
from .episodes import Episode
from .estimator import score_steps

F64 = npt.NDArray[np.float64]
_BANK = 4096  # demo steps kept by the density baselines (subsampled, seeded)


@dataclass(frozen=True, kw_only=True)
class FitData:
    """What a method may learn from: demos (all successful) and labelled calibration."""

    demos: Sequence[Episode]
    calibration: Sequence[Episode]
    seed: int = 0


class Method(Protocol):
    """name: report label; uses_labels: fit reads calibration outcomes (refit per
    split); needs_demos: fit reads the successful demonstrations."""

    name: str
    uses_labels: bool
    needs_demos: bool

    def fit(self, data: FitData) -> None: ...

    def scores(self, episode: Episode) -> F64: ...


def _stack(episodes: Sequence[Episode], limit: int, seed: int) -> npt.NDArray[np.float64]:
    x = np.concatenate([e.pooled() for e in episodes]).astype(np.float64)
    if len(x) > limit:
        x = x[np.random.default_rng(seed).choice(len(x), limit, replace=False)]
    return x


@dataclass
class _Standardised:
    """Base of the feature baselines: z-scores features with demo statistics."""

    mean: F64 = field(default_factory=lambda: np.zeros(0))
    std: F64 = field(default_factory=lambda: np.ones(0))

    def _bank(self, data: FitData) -> F64:
        x = _stack(data.demos, _BANK, data.seed)
        self.mean, self.std = x.mean(0), np.maximum(x.std(0), 1e-6)
        z: F64 = (x - self.mean) / self.std
        return z

    def _z(self, episode: Episode) -> F64:
        return (episode.pooled().astype(np.float64) - self.mean) / self.std


class SuccessPrior:
    """Constant score: calibration turns it into the calibration split's success rate."""

    name, uses_labels, needs_demos = "success-prior", True, False

    def fit(self, data: FitData) -> None:
        del data

    def scores(self, episode: Episode) -> F64:
        return np.zeros(episode.length)


class TaskPrior:
    """Score -logit(Laplace-smoothed success rate of the episode's task in calibration)."""

    name, uses_labels, needs_demos = "task-prior", True, False

    def __init__(self) -> None:
        self.logit: dict[str, float] = {}
        self.default = 0.0

    def fit(self, data: FitData) -> None:
        def logit(succ: int, n: int) -> float:
            r = (succ + 1) / (n + 2)
            return float(np.log(r / (1 - r)))

        cal = data.calibration
        self.default = logit(sum(e.success for e in cal), len(cal))
        for task in {e.task for e in cal}:
            mine = [e for e in cal if e.task == task]
            self.logit[task] = logit(sum(e.success for e in mine), len(mine))

    def scores(self, episode: Episode) -> F64:
        return np.full(episode.length, -self.logit.get(episode.task, self.default))


class LogisticFeatures(_Standardised):
    """scikit-learn logistic regression on pooled step features, labels = episode outcome."""

    name, uses_labels, needs_demos = "logreg", True, True

    def fit(self, data: FitData) -> None:
        from sklearn.linear_model import LogisticRegression

        self._bank(data)
        x = np.concatenate([self._z(e) for e in data.calibration])
        y = np.concatenate([np.full(e.length, int(e.success)) for e in data.calibration])
        w = np.concatenate([np.full(e.length, 1.0 / e.length) for e in data.calibration])
        self.model = LogisticRegression(C=1.0, max_iter=2000).fit(x, y, sample_weight=w)

    def scores(self, episode: Episode) -> F64:
        return np.asarray(-self.model.decision_function(self._z(episode)), dtype=np.float64)


class Mahalanobis(_Standardised):
    """Squared Mahalanobis distance to the demo steps (Ledoit-Wolf covariance)."""

    name, uses_labels, needs_demos = "mahalanobis", False, True

    def fit(self, data: FitData) -> None:
        from sklearn.covariance import LedoitWolf

        self.cov = LedoitWolf().fit(self._bank(data))

    def scores(self, episode: Episode) -> F64:
        return np.asarray(self.cov.mahalanobis(self._z(episode)), dtype=np.float64)


class PCAKMeans(_Standardised):
    """Distance to the nearest of k clusters of the demo steps in PCA space."""

    name, uses_labels, needs_demos = "pca-kmeans", False, True

    def __init__(self, *, components: int = 16, clusters: int = 16) -> None:
        super().__init__()
        self.components, self.clusters = components, clusters

    def fit(self, data: FitData) -> None:
        from sklearn.cluster import KMeans
        from sklearn.decomposition import PCA

        x = self._bank(data)
        self.pca = PCA(n_components=min(self.components, x.shape[1]), random_state=data.seed).fit(x)
        k = min(self.clusters, len(x))
        self.km = KMeans(n_clusters=k, n_init=4, random_state=data.seed).fit(self.pca.transform(x))

    def scores(self, episode: Episode) -> F64:
        d = self.km.transform(self.pca.transform(self._z(episode)))
        return np.asarray(d.min(axis=1), dtype=np.float64)


class Energy(_Standardised):
    """Energy -T logsumexp(-||x - m||^2 / T) over a bank of demo steps (a KDE log-density)."""

    name, uses_labels, needs_demos = "energy", False, True

    def fit(self, data: FitData) -> None:
        self.bank = self._bank(data)[:1024]
        d2 = _sqdist(self.bank[:256], self.bank)
        d2[d2 <= 0] = np.inf
        self.temperature = float(np.median(d2.min(axis=1)))

    def scores(self, episode: Episode) -> F64:
        z = -_sqdist(self._z(episode), self.bank) / self.temperature
        m = z.max(axis=1, keepdims=True)
        lse = m[:, 0] + np.log(np.exp(z - m).sum(axis=1))
        return np.asarray(-self.temperature * lse, dtype=np.float64)


def _sqdist(a: F64, b: F64) -> F64:
    out: F64 = np.maximum((a * a).sum(1)[:, None] - 2 * a @ b.T + (b * b).sum(1)[None, :], 0.0)
    return out


class DeepSVDD(_Standardised):
    """One-class Deep SVDD (bias-free MLP, fixed centre) on the demo steps."""

    name, uses_labels, needs_demos = "deep-svdd", False, True

    def __init__(self, *, steps: int = 400) -> None:
        super().__init__()
        self.steps = steps

    def fit(self, data: FitData) -> None:
        torch.manual_seed(data.seed)
        x = torch.as_tensor(self._bank(data), dtype=torch.float32)
        d = x.shape[1]
        self.net = torch.nn.Sequential(
            torch.nn.Linear(d, 64, bias=False), torch.nn.ReLU(), torch.nn.Linear(64, 32, bias=False)
        )
        with torch.no_grad():
            c = self.net(x).mean(0)
            c[(c.abs() < 0.01)] = 0.01  # Ruff et al.: keep the centre off zero
        self.centre = c
        opt = torch.optim.Adam(self.net.parameters(), lr=1e-3, weight_decay=1e-5)
        gen = torch.Generator().manual_seed(data.seed)
        for _ in range(self.steps):
            idx = torch.randint(0, len(x), (min(256, len(x)),), generator=gen)
            loss = ((self.net(x[idx]) - c) ** 2).sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

    def scores(self, episode: Episode) -> F64:
        with torch.no_grad():
            z = self.net(torch.as_tensor(self._z(episode), dtype=torch.float32))
            out: F64 = ((z - self.centre) ** 2).sum(1).to(torch.float64).numpy()
            return out


class RandomScore:
    """Uniform noise, fixed per (episode uid, step) by a hash: the chance level."""

    name, uses_labels, needs_demos = "random", False, False

    def fit(self, data: FitData) -> None:
        del data

    def scores(self, episode: Episode) -> F64:
        seed = int.from_bytes(hashlib.blake2b(episode.uid.encode(), digest_size=8).digest(), "little")
        return np.random.default_rng(seed).random(episode.length)


class TimeRule:
    """The fixed-time rule: risk grows with the elapsed step k."""

    name, uses_labels, needs_demos = "time", False, False

    def fit(self, data: FitData) -> None:
        del data

    def scores(self, episode: Episode) -> F64:
        return episode.steps.astype(np.float64)


class CFNScore:
    """A trained VLAConf (or VLAConf-NoStep) checkpoint: s_k per step."""

    uses_labels, needs_demos = False, False

    def __init__(self, checkpoint: Checkpoint, name: str) -> None:
        self.checkpoint, self.name = checkpoint, name

    def fit(self, data: FitData) -> None:
        del data

    def scores(self, episode: Episode) -> F64:
        return score_steps(self.checkpoint, episode.visual, episode.language, episode.proprio,
                           episode.steps)


BASELINES: dict[str, Callable[[], Method]] = {
    "success-prior": SuccessPrior, "task-prior": TaskPrior, "logreg": LogisticFeatures,
    "mahalanobis": Mahalanobis, "deep-svdd": DeepSVDD, "pca-kmeans": PCAKMeans,
    "energy": Energy, "random": RandomScore, "time": TimeRule,
}


def make(names: Sequence[str]) -> list[Method]:
    """Baseline instances by name ('all' = every baseline above)."""
    chosen = list(BASELINES) if list(names) == ["all"] else list(names)
    unknown = [n for n in chosen if n not in BASELINES]
    if unknown:
        raise ValueError(
            f"unknown baseline {unknown[0]!r}; choose from {sorted(BASELINES)} or 'all'"
        )
    return [BASELINES[n]() for n in chosen]
