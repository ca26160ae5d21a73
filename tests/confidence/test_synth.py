"""The synthetic generator's controls do what they say."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.confidence.synth import SynthConfig, generate


def test_controls() -> None:
    eps, kinds = generate(SynthConfig(episodes=400, tasks=3, task_weights=(6, 3, 1),
                                      failure_rate=0.25, stall_share=0.5, start_share=0.2, seed=4))
    tasks = [e.task for e in eps]
    share = [tasks.count(f"task{i}") / 400 for i in range(3)]
    np.testing.assert_allclose(share, [0.6, 0.3, 0.1], atol=0.06)
    fails = [k for k in kinds if k]
    assert abs(len(fails) / 400 - 0.25) < 0.06
    assert abs(fails.count("stall") / len(fails) - 0.5) < 0.15
    for e, k in zip(eps, kinds, strict=True):
        assert e.success == (k == "")
        if e.success:
            assert e.first_success_step == e.length and 40 <= e.length <= 56
        else:
            assert e.first_success_step is None and e.length == int(1.4 * 56)


def test_stall_freezes_and_gripper_phase() -> None:
    eps, kinds = generate(SynthConfig(episodes=40, failure_rate=0.5, stall_share=1.0, noise=0.0,
                                      seed=8))
    for e, k in zip(eps, kinds, strict=True):
        grip = e.proprio[:, -1]
        if k == "stall":  # frozen before the grasp: gripper open to the end, frames repeat
            assert grip[-1] > 0.9
            np.testing.assert_allclose(e.visual[-1], e.visual[-10], atol=1e-6)
        else:
            assert grip[0] > 0.9 and grip[-1] < 0.1


def test_seeded_and_demos() -> None:
    a, _ = generate(SynthConfig(episodes=5, seed=3))
    b, _ = generate(SynthConfig(episodes=5, seed=3))
    assert all(np.array_equal(x.visual, y.visual) for x, y in zip(a, b, strict=True))
    demos, kinds = generate(SynthConfig(episodes=20, failure_rate=0.0))
    assert all(e.success for e in demos) and set(kinds) == {""}
    with pytest.raises(ValueError, match="start_share"):
        SynthConfig(stall_share=0.8, start_share=0.5)
