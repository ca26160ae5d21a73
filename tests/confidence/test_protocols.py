"""Splits, protocol signals and summaries."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.confidence.episodes import Episode
from vlaconf.confidence.protocols import (
    evaluate_protocol,
    progress_step,
    protocol_u,
    shortest_by_task,
    stratified_split,
    summarise,
)


def _ep(uid: str, length: int, success: bool, task: str = "t", fs: int | None = None) -> Episode:
    z = np.zeros((length, 2), np.float32)
    return Episode(uid=uid, task=task, success=success,
                   first_success_step=fs if fs else (length if success else None),
                   visual=z, language=z, proprio=z)


def test_stratified_split() -> None:
    y = [True] * 70 + [False] * 30
    for seed in range(5):
        cal, test = stratified_split(y, fraction=0.1, seed=seed)
        assert len(set(cal) & set(test)) == 0 and len(cal) + len(test) == 100
        assert sum(y[i] for i in cal) == 7 and sum(not y[i] for i in cal) == 3
    a, _ = stratified_split(y, fraction=0.1, seed=0)
    b, _ = stratified_split(y, fraction=0.1, seed=1)
    assert not np.array_equal(a, b)
    cal, _ = stratified_split([True] * 20 + [False] * 2, fraction=0.1, seed=0)
    assert sum(i >= 20 for i in cal) == 1  # a rare class still gets one calibration episode


def test_protocol_signals() -> None:
    eps = [_ep("a", 10, True, fs=6), _ep("b", 20, False), _ep("c", 8, True, task="u")]
    scores = [np.arange(1.0, e.length + 1) for e in eps]
    t_min = shortest_by_task(eps)
    assert t_min == {"t": 10, "u": 8}
    assert progress_step(eps[0]) == 3 and progress_step(eps[1]) == 10
    pre, y = protocol_u(scores, eps, "pre", t_min)
    assert [p.tolist() for p in pre] == [[1.0], [1.0], [1.0]] and y.tolist() == [1, 0, 1]
    mid, _ = protocol_u(scores, eps, "progress50", t_min)
    assert [m.tolist() for m in mid] == [[3.0], [10.0], [4.0]]
    causal, _ = protocol_u(scores, eps, "causal", t_min)
    assert [len(c) for c in causal] == [10, 10, 8]
    with pytest.raises(ValueError, match="protocol"):
        protocol_u(scores, eps, "later", t_min)


def test_evaluate_protocol_separates_a_clear_signal() -> None:
    rng = np.random.default_rng(0)
    eps = [_ep(str(i), 12, bool(i % 3)) for i in range(90)]
    scores = [rng.random(12) + (0.0 if e.success else 2.0) for e in eps]
    cal, test = stratified_split([e.success for e in eps], fraction=0.2, seed=0)
    for proto in ("pre", "progress50", "causal"):
        m, params, p, y = evaluate_protocol(scores, eps, cal, test, proto, shortest_by_task(eps))
        assert m["failure_auroc"] > 0.95 and params.a > 0 and m["brier"] < 0.1
        assert len(p) == len(y)


def test_summarise() -> None:
    s = summarise([1.0, 2.0, 3.0])
    assert s.mean == 2.0
    assert s.high - s.mean == pytest.approx(4.303 * 1.0 / np.sqrt(3), rel=1e-6)
    assert summarise([0.5]).low == 0.5
    assert np.isnan(summarise([float("nan")]).mean)
