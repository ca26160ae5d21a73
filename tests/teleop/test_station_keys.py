"""The station key map and line-mode parsing."""

from __future__ import annotations

import pytest

from vlaconf.teleop.station_keys import KEYS, action_of, key_of_line


def test_the_documented_keys() -> None:
    want = {"c": "claim", "C": "take", " ": "pedal", "r": "release", "e": "estop", "u": "resume",
            "n": "next", "\t": "next", "q": "quit", "s": "status", "+": "jog+", "-": "jog-", "0": "zero",
            "g": "gripper", **{str(j): "joint" for j in range(1, 8)}}
    assert {k: a for k, (a, _) in KEYS.items() if k != "="} == want
    assert action_of("x") is None


def test_line_mode_reads_one_key_or_a_name_per_line() -> None:
    assert key_of_line("c\n") == "c" and key_of_line("  C ") == "C"
    assert key_of_line("space\n") == " " and key_of_line("TAB") == "\t"
    assert key_of_line("\n") is None
    with pytest.raises(ValueError, match="'waiting' is not a station key"):
        key_of_line("waiting\n")  # never read as w-a-i-t-i-n-g
    with pytest.raises(ValueError, match="'x' is not a station key"):
        key_of_line("x")
