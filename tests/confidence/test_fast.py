"""The numpy batch-1 fast path against the torch network, to 1e-5."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlaconf.confidence.config import HeadConfig
from vlaconf.confidence.fast import FastScorer
from vlaconf.confidence.model import VLAConfNet, step_index


def _net(cfg: HeadConfig, seed: int = 0) -> VLAConfNet:
    torch.manual_seed(seed)
    net = VLAConfNet(cfg)
    # perturb every parameter so LayerNorm affines, embeddings and biases are non-trivial
    with torch.no_grad():
        for p in net.head.parameters():
            p.add_(0.2 * torch.randn_like(p))
    d = cfg.input_dim
    net.set_input_stats(0.3 * torch.randn(d), 0.5 + torch.rand(d))
    n = 256
    net.set_prior_stats(torch.randn(n, cfg.visual_dim), torch.randn(n, cfg.language_dim),
                        torch.randn(n, cfg.proprio_dim), torch.randint(1, 300, (n,)))
    return net.eval()


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"use_prior": False},
        {"use_step": False},
        {"use_step": False, "use_prior": False},
        {"visual_dim": 0, "language_dim": 0},
        {"mix_hidden": 48, "proj_dim": 24, "head_hidden": 40, "step_horizon": 16},
    ],
)
def test_fast_path_matches_torch(kw: dict[str, object]) -> None:
    base: dict[str, object] = {"visual_dim": 24, "language_dim": 12, "proprio_dim": 8}
    base.update(kw)
    cfg = HeadConfig(**base)  # type: ignore[arg-type]
    net = _net(cfg)
    fast = FastScorer(net)
    b = 64
    vis, lang = 2 * torch.randn(b, cfg.visual_dim), 2 * torch.randn(b, cfg.language_dim)
    prop = 2 * torch.randn(b, cfg.proprio_dim)
    steps = torch.randint(1, 400, (b,))  # beyond K: clipped in both paths
    steps[0], steps[1] = 1, cfg.step_horizon
    with torch.no_grad():
        ref_v = net.coin(vis, lang, prop, steps).numpy()
        ref_s = net(vis, lang, prop, steps).numpy()
    for i in range(b):
        vl = torch.cat([vis[i], lang[i]]).numpy()
        v = fast.coin(vl, prop[i].numpy(), int(steps[i]))
        np.testing.assert_allclose(v, ref_v[i], rtol=1e-5, atol=1e-5)
        assert fast.score(vl, prop[i].numpy(), int(steps[i])) == pytest.approx(ref_s[i], rel=1e-5)


def test_step_index_clips() -> None:
    k = step_index(torch.tensor([-3, 0, 1, 2, 256, 257, 10_000]), 256)
    assert k.tolist() == [0, 0, 0, 1, 255, 255, 255]


def test_step_conditioning_changes_the_score() -> None:
    net = _net(HeadConfig(visual_dim=8, language_dim=4, proprio_dim=8))
    fast = FastScorer(net)
    vl, x = np.ones(12, np.float32), np.ones(8, np.float32)
    assert fast.score(vl, x, 1) != pytest.approx(fast.score(vl, x, 200), rel=1e-3)
    assert fast.score(vl, x, 256) == fast.score(vl, x, 999)  # clip(k-1, 0, K-1)
