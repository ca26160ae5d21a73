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


@pytest.mark.parametrize("kw", [{}, {"use_step": False}, {"use_prior": False}])
def test_mix_vl_reads_only_read_only_weights(kw: dict[str, object]) -> None:
    """What `Estimator.prepare` runs on the inference thread touches nothing the per-step path writes."""
    cfg = HeadConfig(visual_dim=24, language_dim=12, proprio_dim=8, **kw)  # type: ignore[arg-type]
    fast = FastScorer(_net(cfg))
    arrays = {k: v for k, v in vars(fast).items() if isinstance(v, np.ndarray)}
    weights = {k: v for k, v in arrays.items() if not k.startswith("_")}
    assert {"s1_wt", "vl_wt", "mx_wt", "pm_wt", "c1_wt", "c2_wt"} <= set(weights)
    for name, w in weights.items():
        assert not w.flags.writeable, name
    for row in fast._rows:
        assert not any(t.flags.writeable for t in row)
    r = np.random.default_rng(1)
    aug = np.ones(fast.vl_dim + 1, np.float32)
    aug[:-1] = r.standard_normal(fast.vl_dim)
    fast.coin_prepared(fast.mix_vl(aug), r.standard_normal(8), 7)  # fill the buffers
    before = {k: v.copy() for k, v in arrays.items()}
    out = np.empty(fast.mix_width, np.float32)
    fresh = fast.mix_vl(aug)
    fast.mix_vl(aug, out)
    np.testing.assert_array_equal(fresh, out)  # the same bits into a given or a fresh array
    for k, v in arrays.items():
        np.testing.assert_array_equal(v, before[k], err_msg=k)


def test_split_first_layer_equals_the_torch_mix_layer() -> None:
    """mix_vl + the per-step part is M_mix's first layer (pre-ReLU) of both branches."""
    cfg = HeadConfig(visual_dim=24, language_dim=12, proprio_dim=8)
    net = _net(cfg)
    fast = FastScorer(net)
    r = np.random.default_rng(2)
    vis, lang, prop = (torch.from_numpy(r.standard_normal((1, n)).astype(np.float32))
                       for n in (24, 12, 8))
    with torch.no_grad():
        x = net.normalise(vis, lang, prop)
        want = [br.mix[0](torch.cat([x[:, :36], br.state(x[:, 36:])], 1))[0].numpy()
                for br in (net.head, net.prior)]
    aug = np.ones(37, np.float32)
    aug[:-1] = torch.cat([vis, lang], 1)[0].numpy()
    fast.coin_prepared(fast.mix_vl(aug), prop[0].numpy(), 1)
    np.testing.assert_allclose(fast._mx, np.concatenate(want), rtol=1e-5, atol=1e-5)
