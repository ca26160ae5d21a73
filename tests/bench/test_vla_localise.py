"""bench/vla_localise.py: the by-hand bins and the context read-out on frames made up here."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from vla_localise import Frames, by_hand, context_probe


def _frames(learned_from_target: bool, n: int = 400) -> Frames:
    rng = np.random.default_rng(0)
    truth = rng.uniform([0.4, 0.1, 0.02], [0.6, 0.3, 0.02], size=(n, 1, 3))
    tcp = truth[:, 0] + rng.uniform(-0.12, 0.12, size=(n, 3))
    rel = truth[:, 0] - tcp
    mix = rng.normal(size=(3, 16))
    learned = rel @ mix if learned_from_target else rng.normal(size=(n, 16))
    pred = truth + np.where(np.linalg.norm(rel[:, :2], axis=1) < 0.03, 0.02, 0.01)[:, None, None]
    return Frames(pred=pred, truth=truth, tasks=np.full(n, "cup_on_table"), xy=np.zeros((n, 4)),
                  tcp=tcp, episode=np.arange(n) // 10, learned=learned)


def _value(line: str, key: str) -> float:
    return float(line.split(f"{key}=")[1].split()[0])


def test_the_read_out_finds_a_context_that_carries_the_point_and_not_one_that_does_not(
        capsys: pytest.CaptureFixture[str]) -> None:
    for carries in (True, False):
        f = _frames(carries)
        context_probe("cup_on_table", f, np.ones(len(f.tasks), bool))
        line = capsys.readouterr().out
        assert line.startswith("localise_context_probe_cup_on_table_cup_cm=")
        err = _value(line, "cup_on_table_cup_cm")
        assert (err < 0.1) if carries else (err > 5.0)  # [cm]; the offsets span +-12 cm
        assert 1.0 <= _value(line, "aux_near_cm") <= 2.0


def test_by_hand_bins_the_error_by_the_hands_distance(capsys: pytest.CaptureFixture[str]) -> None:
    f = _frames(True)
    by_hand("cup_on_table", f.pred, f.truth, f.tcp)
    line = capsys.readouterr().out
    assert _value(line, "0-3cm") == pytest.approx(2 * np.sqrt(3), abs=0.006)  # 2 cm on each axis
    assert _value(line, "6-10cm") == pytest.approx(np.sqrt(3), abs=0.006)
    assert "20-cm=nan (n=0)" in line  # no frame that far in xy
