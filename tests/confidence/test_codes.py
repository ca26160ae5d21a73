"""Hash-derived Rademacher codes: fixed values, stable across processes."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from vlaconf.confidence.codes import rademacher_code, rademacher_codes

PINNED = "0001110100010010011010110110111001011111101111101111111100001001"


def _bits(c: np.ndarray) -> str:
    return "".join("1" if x > 0 else "0" for x in c)


def test_code_is_pinned_and_prefix_consistent() -> None:
    assert _bits(rademacher_code("demo-7", 12, 64)) == PINNED
    assert _bits(rademacher_code("demo-7", 12, 100))[:64] == PINNED
    assert set(np.unique(rademacher_code("x", 1, 64))) <= {-1.0, 1.0}


def test_codes_stable_across_processes() -> None:
    code = (
        "from vlaconf.confidence.codes import rademacher_codes;"
        "c = rademacher_codes(['a', 'b', 'ep/3'], [1, 2, 250], 64);"
        "print(''.join('1' if x > 0 else '0' for x in c.ravel()))"
    )
    runs = {
        subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                       env={"PYTHONHASHSEED": str(seed), "PATH": ""}).stdout.strip()
        for seed in (1, 2)
    }
    here = _bits(rademacher_codes(["a", "b", "ep/3"], [1, 2, 250], 64).ravel())
    assert runs == {here}


def test_codes_differ_and_are_balanced() -> None:
    ids = [f"e{i}" for i in range(200) for _ in range(5)]
    steps = [k for _ in range(200) for k in range(1, 6)]
    c = rademacher_codes(ids, steps, 64)
    assert len({c[i].tobytes() for i in range(len(c))}) == len(c)
    assert abs(float(c.mean())) < 0.02
    # independent entries: off-diagonal correlation between dimensions is small
    corr = np.corrcoef(c.T)
    assert np.abs(corr[~np.eye(64, dtype=bool)]).max() < 0.2
