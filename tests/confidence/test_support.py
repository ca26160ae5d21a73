"""Known-ground-truth behaviour of the trained CFN head (small sizes, a few seconds)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlaconf.confidence.config import HeadConfig, TrainConfig
from vlaconf.confidence.estimator import score_steps
from vlaconf.confidence.metrics import auroc
from vlaconf.confidence.synth import SynthConfig, generate
from vlaconf.confidence.train import StepSamples, train

from .conftest import SMALL, small_head


def test_score_falls_as_inverse_count() -> None:
    """Pattern j seen n_j times: s ~ d / n_j, log-log slope within 0.2 of -1."""
    rng = np.random.default_rng(0)
    counts = [1, 2, 4, 8, 16, 32]
    per_level = 6
    patterns = rng.standard_normal((len(counts) * per_level, 12)).astype(np.float32) * 3
    rows, ids, level = [], [], []
    for j, pat in enumerate(patterns):
        n = counts[j // per_level]
        rows += [pat] * n
        ids += [f"p{j}-r{r}" for r in range(n)]
        level.append(n)
    x = np.stack(rows)
    samples = StepSamples(visual=x[:, :8], language=x[:, 8:10], proprio=x[:, 10:],
                          steps=np.ones(len(x), np.int64), episode_ids=ids)
    head = HeadConfig(visual_dim=8, language_dim=2, proprio_dim=2, mix_hidden=128,
                      feature_dim=64, proj_dim=64, head_hidden=128, use_step=False)
    ck = train(samples, head, TrainConfig(steps=1500, batch_size=len(x), lr=3e-3,
                                          weight_decay=0.0), progress=False)
    s = score_steps(ck, patterns[:, :8], patterns[:, 8:10], patterns[:, 10:],
                    np.ones(len(patterns), np.int64))
    mean_s = [s[i * per_level:(i + 1) * per_level].mean() for i in range(len(counts))]
    slope = np.polyfit(np.log(counts), np.log(mean_s), 1)[0]
    assert abs(slope + 1.0) < 0.2, (slope, mean_s)
    assert mean_s[0] == pytest.approx(64.0, rel=0.35)  # one sample: s = ||c||^2 = d


def _episode_risk(ck, episodes, t_max: int) -> np.ndarray:
    return np.array([score_steps(ck, e.visual, e.language, e.proprio, e.steps)[:t_max].max()
                     for e in episodes])


def test_phase_failures_need_the_step(demos, trained) -> None:
    """Stall: every frame is a healthy early frame; only its step says it is late."""
    eps, _ = generate(SynthConfig(episodes=80, failure_rate=0.5, stall_share=1.0, seed=5, **SMALL))
    fail = np.array([not e.success for e in eps])
    t_min = min(e.length for e in eps)
    step = auroc(_episode_risk(trained["vlaconf"], eps, t_min), fail)
    nostep = auroc(_episode_risk(trained["nostep"], eps, t_min), fail)
    assert step >= 0.8, step
    assert nostep <= 0.6, nostep


def test_step_and_prior_detect_stall_and_drift(rollouts, trained) -> None:
    eps, kinds = rollouts
    kinds_a = np.array(kinds)
    fail = np.array([not e.success for e in eps])
    t_min = min(e.length for e in eps)
    risk = {k: _episode_risk(ck, eps, t_min) for k, ck in trained.items()}
    for kind in ("stall", "drift"):
        keep = (kinds_a == kind) | ~fail
        assert auroc(risk["vlaconf"][keep], fail[keep]) > 0.75, kind
    # the prior is what makes unseen inputs score high (FACTS.md)
    assert auroc(risk["vlaconf"], fail) > auroc(risk["noprior"], fail) + 0.05


def test_training_is_seeded(demos) -> None:
    from vlaconf.confidence.episodes import step_samples

    samples = step_samples(demos[:6])
    cfg = TrainConfig(steps=30, seed=3)
    a = train(samples, small_head(), cfg, progress=False)
    b = train(samples, small_head(), cfg, progress=False)
    for (ka, va), (kb, vb) in zip(a.net.state_dict().items(), b.net.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb)


def test_off_support_starts_are_seen_pre_execution(trained) -> None:
    eps, kinds = generate(SynthConfig(episodes=80, failure_rate=0.4, stall_share=0.0,
                                      start_share=1.0, seed=6, **SMALL))
    assert set(kinds) == {"", "start"}
    fail = np.array([not e.success for e in eps])
    s1 = np.array([score_steps(trained["vlaconf"], e.visual[:1], e.language[:1], e.proprio[:1],
                               e.steps[:1])[0] for e in eps])
    assert auroc(s1, fail) > 0.9
