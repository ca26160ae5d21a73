"""The online API against the offline torch path."""

from __future__ import annotations

import concurrent.futures
import sys
import threading

import numpy as np
import pytest
import torch

from vlaconf.confidence.calibrate import aggregate, platt_apply
from vlaconf.confidence.checkpoint import Checkpoint
from vlaconf.confidence.config import Calibration, HeadConfig, PlattParams, TrainConfig
from vlaconf.confidence.estimator import ConfidenceReading, Estimator, score_steps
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
    p_ref = platt_apply(online, aggregate(s, "max" if how == "max" else "mean"))
    p = np.array([r.p_success for r in readings], dtype=np.float64)
    np.testing.assert_allclose(p, p_ref.tolist(), rtol=1e-5)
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


# --- prepare (once per chunk, inference thread) / update (every step, control thread) ---

HEADS = [{}, {"use_step": False}, {"use_prior": False}, {"use_step": False, "use_prior": False}]
CHUNK = 8  # control steps per action chunk (LoopConfig.execute_steps)


def _perturbed(**kw: object) -> Checkpoint:
    """A checkpoint whose every head parameter is off its init (LN affines, biases, embeddings)."""
    ck = _checkpoint("max", **kw)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in ck.net.head.parameters():
            p.add_(0.2 * torch.randn(p.shape, generator=g))
    d = ck.net.cfg.input_dim
    ck.net.set_input_stats(0.3 * torch.randn(d, generator=g), 0.5 + torch.rand(d, generator=g))
    return ck


def _episode(t: int, seed: int = 0) -> tuple[list[FeatureTap], np.ndarray]:
    """One tap per chunk of CHUNK steps (token states with masks) and per-step proprio (T, 4)."""
    r = np.random.default_rng(seed)
    taps = []
    for _ in range(-(-t // CHUNK)):
        vmask = r.random(7) < 0.7
        vmask[0] = True
        taps.append(FeatureTap(visual=r.standard_normal((7, 10)).astype(np.float32), visual_mask=vmask,
                               language=r.standard_normal((5, 6)).astype(np.float32),
                               language_mask=np.arange(5) < 4))
    return taps, 2 * r.standard_normal((t, 4))  # float64 proprio, as Observation.state


def _offline(ck: Checkpoint, taps: list[FeatureTap], prop: np.ndarray) -> np.ndarray:
    t = len(prop)
    vis = np.stack([tap.visual[tap.visual_mask].mean(0) for tap in taps])  # type: ignore[index]
    lang = np.stack([tap.language[tap.language_mask].mean(0) for tap in taps])  # type: ignore[index]
    k = np.arange(t) // CHUNK
    return score_steps(ck, vis[k].astype(np.float32), lang[k].astype(np.float32),
                       prop.astype(np.float32), np.arange(1, t + 1))


@pytest.mark.parametrize("kw", HEADS)
def test_prepared_and_raw_taps_give_the_same_bits_and_match_torch(kw: dict[str, object]) -> None:
    ck = _perturbed(**kw)
    t = 300  # past K = 256: the step index clips in both paths
    taps, prop = _episode(t)
    prepared_est, raw_est = Estimator(ck), Estimator(ck)
    prepared, raw = [], []
    for i in range(t):
        if i % CHUNK == 0:
            chunk = prepared_est.prepare(taps[i // CHUNK])
        prepared.append(prepared_est.update(chunk, prop[i], i + 1))
        raw.append(raw_est.update(taps[i // CHUNK], prop[i], i + 1))
    assert prepared == raw  # every field, bit for bit
    s = _offline(ck, taps, prop)
    np.testing.assert_allclose([r.score for r in prepared], s, rtol=1e-5)
    online = ck.calibration.online
    assert online is not None
    p = np.array([r.p_success for r in prepared], dtype=np.float64)
    np.testing.assert_allclose(p, platt_apply(online, aggregate(s, "max")).tolist(), rtol=1e-5)


def test_prepared_tap_is_immutable_and_independent_of_the_tap() -> None:
    est = Estimator(_perturbed())
    taps, prop = _episode(1)
    tap = taps[0]
    assert tap.visual is not None and tap.language is not None
    taps_before = FeatureTap(visual=tap.visual.copy(), visual_mask=tap.visual_mask,
                             language=tap.language.copy(), language_mask=tap.language_mask)
    p = est.prepare(tap)
    pooled, mix = p.pooled.copy(), p.mix_vl.copy()
    for arr in (p.pooled, p.mix_vl):
        assert not arr.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 1.0
        with pytest.raises(ValueError):
            arr.flags.writeable = True  # a view of a read-only array, or the array itself: refused
    with pytest.raises(AttributeError):
        p.mix_vl = mix  # type: ignore[misc]
    tap.visual[:] = 9.0  # a policy reusing its buffers for the next forward pass
    np.testing.assert_array_equal(p.pooled, pooled)
    np.testing.assert_array_equal(p.mix_vl, mix)
    assert est.update(p, prop[0], 1) == Estimator(est.checkpoint).update(taps_before, prop[0], 1)


def test_prepare_on_other_threads_while_updating_gives_the_sequential_readings() -> None:
    ck = _perturbed()
    t = 1200
    taps, prop = _episode(t, seed=4)
    seq = Estimator(ck)
    expected = [seq.update(taps[i // CHUNK], prop[i], i + 1) for i in range(t)]
    est = Estimator(ck)
    mixes = [est.prepare(tap).mix_vl for tap in taps]
    stop, wrong = threading.Event(), []

    def hammer() -> None:  # a second thread preparing without pause, checking every result
        n = 0
        while not stop.is_set():
            if not np.array_equal(est.prepare(taps[n % len(taps)]).mix_vl, mixes[n % len(taps)]):
                wrong.append(n)
            n += 1

    switch = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)  # hand the GIL over as often as possible: races show up
    other = threading.Thread(target=hammer)
    other.start()
    try:
        got = []
        for _ in range(3):
            est.reset()
            got.append(_threaded(est, taps, prop, t))
    finally:
        stop.set()
        other.join()
        sys.setswitchinterval(switch)
    assert got == [expected] * 3
    assert wrong == []


def _threaded(est: Estimator, taps: list[FeatureTap], prop: np.ndarray, t: int) -> list[ConfidenceReading]:
    """Readings of an episode with every chunk's tap prepared on a worker thread (as the loop's
    inference thread would) while the previous chunk's steps update on this thread."""
    got = []
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        fut = pool.submit(est.prepare, taps[0])
        for i in range(t):
            if i % CHUNK == 0:
                chunk = fut.result()
                fut = pool.submit(est.prepare, taps[(i // CHUNK + 1) % len(taps)])
            got.append(est.update(chunk, prop[i], i + 1))
        fut.result()
    return got


def test_update_refuses_bad_input_and_keeps_its_state() -> None:
    ck = _perturbed()
    est = Estimator(ck)
    taps, prop = _episode(3)
    p = est.prepare(taps[0])
    other = Estimator(ck).prepare(taps[0])
    first = est.update(p, prop[0], 1)
    with pytest.raises(ValueError, match="another Estimator"):
        est.update(other, prop[1], 2)
    with pytest.raises(ValueError, match=r"proprio has shape \(\)"):
        est.update(p, 0.5, 2)  # a scalar would broadcast: refused
    with pytest.raises(ValueError, match=r"proprio has shape \(5,\)"):
        est.update(p, list(range(5)), 2)
    with pytest.raises(ValueError, match="FeatureTap.language has width 5"):
        est.prepare(FeatureTap(visual=np.ones(10, np.float32), language=np.ones(5, np.float32)))
    second = est.update(p, list(prop[1]), 2)  # a list works too; the prefix is intact
    assert second.u_max == max(first.score, second.score)
    assert second.p_pre_execution is None


def test_nothing_is_carried_across_episodes() -> None:
    est = Estimator(_perturbed())
    taps, prop = _episode(40, seed=5)

    def episode() -> list[ConfidenceReading]:
        est.reset()
        out = []
        for i in range(len(prop)):
            if i % CHUNK == 0:
                chunk = est.prepare(taps[i // CHUNK])
            out.append(est.update(chunk, prop[i], i + 1))
        return out

    a = episode()
    est.update(est.prepare(_episode(1, seed=6)[0][0]), np.full(4, 50.0), 41)  # a wild last step
    assert episode() == a
