"""Shared fixtures: one torch thread, small synthetic sets and trained heads."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlaconf.confidence.config import HeadConfig, TrainConfig
from vlaconf.confidence.episodes import step_samples
from vlaconf.confidence.synth import SynthConfig, generate
from vlaconf.confidence.train import train

torch.set_num_threads(1)

SMALL = {"visual_dim": 16, "language_dim": 8}


def small_head(**kw: object) -> HeadConfig:
    base = {"visual_dim": 16, "language_dim": 8, "proprio_dim": 8, "mix_hidden": 64,
            "feature_dim": 32, "proj_dim": 32, "head_hidden": 64, "cond_hidden": 32}
    base.update(kw)
    return HeadConfig(**base)  # type: ignore[arg-type]


@pytest.fixture(scope="session")
def demos():
    eps, _ = generate(SynthConfig(episodes=48, failure_rate=0.0, seed=1, **SMALL))
    return eps


@pytest.fixture(scope="session")
def rollouts():
    eps, kinds = generate(SynthConfig(episodes=120, failure_rate=0.45, stall_share=0.5, seed=2,
                                      **SMALL))
    return eps, kinds


@pytest.fixture(scope="session")
def trained(demos):
    """VLAConf, VLAConf-NoStep and VLAConf without the prior, on the same demos."""
    samples = step_samples(demos)
    cfg = TrainConfig(steps=1200, seed=0)
    return {
        "vlaconf": train(samples, small_head(), cfg, progress=False),
        "nostep": train(samples, small_head(use_step=False), cfg, progress=False),
        "noprior": train(samples, small_head(use_prior=False), cfg, progress=False),
    }


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)
