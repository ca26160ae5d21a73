"""The online API against the offline torch path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlaconf.confidence.calibrate import aggregate, platt_apply
from vlaconf.confidence.checkpoint import Checkpoint
from vlaconf.confidence.config import Calibration, HeadConfig, PlattParams, TrainConfig
from vlaconf.confidence.estimator import Estimator, score_steps
from vlaconf.confidence.model import VLAConfNet
from vlaconf.confidence.tap import FeatureTap


def _checkpoint(aggregate_: str = "max", **kw: object) -> Checkpoint:
    torch.manual_seed(1)
    base: dict[str, object] = {"visual_dim": 10, "language_dim": 6, "proprio_dim": 4}
    base.update(kw)
    net = VLAConfNet(HeadConfig(**base))  # type: ignore[arg-type]
    d = net.cfg
    net.set_prior_stats(torch.randn(64, d.visual_dim), torch.randn(64, d.language_dim),
                        torch.randn(64, d.proprio_dim), torch.arange(1, 65))
    cal = Calibration(pre=PlattParams(a=0.02, b=0.5), online=PlattParams(a=0.01, b=1.0),
                      aggregate=aggregate_)  # type: ignore[arg-type]
    return Checkpoint(net=net.eval(), train=TrainConfig(), calibration=cal)


@pytest.mark.parametrize("how", ["max", "mean"])
def test_online_readings_equal_offline_path(how: str) -> None:
    ck = _checkpoint(how)
    est = Estimator(ck)
    rng = np.random.default_rng(0)
    t, nv, nl = 30, 7, 5
    vis_tok = rng.standard_normal((t, nv, 10)).astype(np.float32)
    lang_tok = rng.standard_normal((t, nl, 6)).astype(np.float32)
    vmask = rng.random((t, nv)) < 0.7
    vmask[:, 0] = True
    prop = rng.standard_normal((t, 4)).astype(np.float32)
    readings = [
        est.update(FeatureTap(visual=vis_tok[k], visual_mask=vmask[k], language=lang_tok[k]),
                   prop[k], k + 1)
        for k in range(t)
    ]
    pooled_v = (vis_tok * vmask[..., None]).sum(1) / vmask.sum(1, keepdims=True)
    pooled_l = lang_tok.mean(1)
    s = score_steps(ck, pooled_v.astype(np.float32), pooled_l.astype(np.float32), prop,
                    np.arange(1, t + 1))
    np.testing.assert_allclose([r.score for r in readings], s, rtol=1e-5)
    np.testing.assert_allclose([r.u_max for r in readings], aggregate(s, "max"), rtol=1e-5)
    np.testing.assert_allclose([r.u_mean for r in readings], aggregate(s, "mean"), rtol=1e-5)
    online = ck.calibration.online
    assert online is not None
    p_ref = platt_apply(online, aggregate(s, how))
    np.testing.assert_allclose([r.p_success for r in readings], p_ref, rtol=1e-5)
    assert readings[0].p_pre_execution is not None
    assert all(r.p_pre_execution is None for r in readings[1:])


def test_reset_and_step_order() -> None:
    est = Estimator(_checkpoint())
    tap = FeatureTap(visual=np.ones(10, np.float32), language=np.ones(6, np.float32))
    x = np.zeros(4, np.float32)
    first = est.update(tap, x, 1)
    est.update(tap, x, 3)
    with pytest.raises(ValueError, match="reset"):
        est.update(tap, x, 3)
    est.reset()
    again = est.update(tap, x, 1)
    assert again == first


def test_tap_shape_errors_name_the_stream() -> None:
    est = Estimator(_checkpoint())
    x = np.zeros(4, np.float32)
    with pytest.raises(ValueError, match="FeatureTap.visual is empty"):
        est.update(FeatureTap.empty(), x, 1)
    with pytest.raises(ValueError, match="FeatureTap.language has width 5"):
        est.update(FeatureTap(visual=np.ones(10, np.float32), language=np.ones(5, np.float32)), x, 1)
    with pytest.raises(ValueError, match="proprio"):
        est.update(FeatureTap(visual=np.ones(10, np.float32), language=np.ones(6, np.float32)),
                   np.zeros(3), 1)


def test_proprio_only_estimator_accepts_empty_tap() -> None:
    est = Estimator(_checkpoint(visual_dim=0, language_dim=0))
    r = est.update(FeatureTap.empty(), np.ones(4, np.float32), 1)
    assert np.isfinite(r.score) and 0.0 < (r.p_success or 0.0) < 1.0


def test_uncalibrated_estimator_gives_no_probability() -> None:
    ck = _checkpoint()
    est = Estimator(Checkpoint(net=ck.net, train=ck.train, calibration=Calibration()))
    r = est.update(FeatureTap(visual=np.ones(10, np.float32), language=np.ones(6, np.float32)),
                   np.zeros(4, np.float32), 1)
    assert r.p_success is None and r.p_pre_execution is None
