"""The training step sampler (task-balanced draws against uniform ones) and the precision choice."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.policies import vla_train
from vlaconf.policies.vla_cli import _parser
from vlaconf.policies.vla_data import DemoSet
from vlaconf.policies.vla_schedule import StepSampler
from vlaconf.policies.vla_train import TrainConfig, native_bf16


def demos(lengths: list[int], tasks: list[str]) -> DemoSet:
    n = sum(lengths)
    ends = np.concatenate([np.full(k, e) for k, e in zip(lengths, np.cumsum(lengths),
                                                         strict=True)]).astype(np.int64)
    return DemoSet(frames=np.zeros((n, 4, 4, 3), np.uint8), state=np.zeros((n, 8), np.float32),
                   action=np.zeros((n, 8), np.float32), episode_end=ends,
                   instruction=np.zeros(n, np.int64), instructions=["x"], tasks=tasks)


def test_balanced_draws_give_the_smallest_task_its_share() -> None:
    # cup: 2 episodes, 90 steps; towel: 1 episode, 10 steps, between them.
    d = demos([40, 10, 50], ["cup_on_table", "fold_towel", "cup_on_table"])
    towel = np.arange(40, 50)
    rng = np.random.default_rng(0)
    balanced = StepSampler(d, balanced=True).draw(rng, 20_000)
    uniform = StepSampler(d, balanced=False).draw(rng, 20_000)
    assert abs(np.isin(balanced, towel).mean() - 0.5) < 0.02
    assert abs(np.isin(uniform, towel).mean() - 0.1) < 0.02
    # Every step of every task is reachable, and nothing outside the set is drawn.
    assert set(balanced.tolist()) == set(range(100))


def test_a_correction_share_draws_that_share_of_a_task_from_its_corrections() -> None:
    # cup: 90 plain steps and 10 correction steps; towel: 10 plain steps, no corrections.
    d = demos([40, 50, 10, 10], ["cup_on_table", "cup_on_table", "fold_towel", "cup_on_table"])
    d.corrected = np.arange(110) >= 100
    rng = np.random.default_rng(0)
    for balanced in (True, False):
        draws = StepSampler(d, balanced=balanced, correction_share=0.3).draw(rng, 40_000)
        tasks = d.step_tasks()[draws]
        # balanced: 30 % of the cup's draws (10 of its 100 steps); otherwise of all draws
        pool = draws[tasks == "cup_on_table"] if balanced else draws
        assert abs((pool >= 100).mean() - 0.3) < 0.02
        assert set(draws[tasks == "fold_towel"].tolist()) == set(range(90, 100))
        assert set(draws.tolist()) == set(range(110))
    # Without a share, the draws are those of a sampler that knows nothing of corrections.
    plain = demos([40, 50, 10, 10], ["cup_on_table", "cup_on_table", "fold_towel", "cup_on_table"])
    for balanced in (True, False):
        a = StepSampler(d, balanced=balanced).draw(np.random.default_rng(1), 500)
        b = StepSampler(plain, balanced=balanced).draw(np.random.default_rng(1), 500)
        assert a.tolist() == b.tolist()
    with pytest.raises(ValueError, match="correction_share must be in"):
        TrainConfig(correction_share=1.0)


def test_task_weights_set_each_tasks_share_of_the_draws() -> None:
    d = demos([40, 10, 50, 20], ["cup_on_table", "fold_towel", "cup_on_table", "duck_into_cooker"])
    towel, duck = np.arange(40, 50), np.arange(100, 120)
    s = StepSampler(d, balanced=True, weights=(("cup_on_table", 0.5),))  # the others weigh 1
    assert s.weights == {"cup_on_table": 0.2, "duck_into_cooker": 0.4, "fold_towel": 0.4}
    draws = s.draw(np.random.default_rng(0), 40_000)
    assert abs(np.isin(draws, towel).mean() - 0.4) < 0.02
    assert abs(np.isin(draws, duck).mean() - 0.4) < 0.02
    assert set(draws.tolist()) == set(range(120))
    # No weights: the draws of the sampler before they existed.
    a = StepSampler(d, balanced=True).draw(np.random.default_rng(1), 300)
    b = StepSampler(d, balanced=True, weights=()).draw(np.random.default_rng(1), 300)
    assert a.tolist() == b.tolist() and StepSampler(d, balanced=True).weights == {}
    with pytest.raises(ValueError, match=r"tasks the demos lack: \['cup'\] \(the demos have"):
        StepSampler(d, balanced=True, weights=(("cup", 0.5),))
    with pytest.raises(ValueError, match="need task balance"):
        StepSampler(d, balanced=False, weights=(("fold_towel", 2.0),))
    # The values are the config's to check, on construction (before any demo loads).
    for bad in (0.0, -1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="task_weights must be positive and finite"):
            TrainConfig(task_weights=(("fold_towel", bad),))
    with pytest.raises(ValueError, match="names a task twice"):
        TrainConfig(task_weights=(("fold_towel", 1.0), ("fold_towel", 2.0)))
    with pytest.raises(ValueError, match="task_weights need task_balance"):
        TrainConfig(task_weights=(("fold_towel", 2.0),), task_balance=False)


def test_cli_task_weights_are_refused_before_loading(capsys: pytest.CaptureFixture[str]) -> None:
    from vlaconf.policies.vla_cli import _task_weights, main

    assert _task_weights(["cup_on_table=0.5", "fold_towel=2"]) == (("cup_on_table", 0.5),
                                                                   ("fold_towel", 2.0))
    for bad in ("cup_on_table", "cup_on_table=", "=1", "cup_on_table=x"):
        with pytest.raises(ValueError, match=f"--task-weights '{bad}'"):
            _task_weights([bad])
    # The CLI names it before reading a demo (the directory does not exist).
    for bad, said in (("cup_on_table=0", "task_weights must be positive"),
                      ("cup_on_table=-1", "task_weights must be positive"),
                      ("cup_on_table=inf", "task_weights must be positive"),
                      ("cup_on_table=x", "--task-weights 'cup_on_table=x'")):
        assert main(["train", "--demos", "/nonexistent", "--out", "/tmp/never.safetensors",
                     "--task-weights", bad]) == 2
        err = capsys.readouterr().err
        assert said in err and "nonexistent" not in err, (bad, err)


def test_step_tasks_name_each_steps_episode_task() -> None:
    d = demos([3, 2, 1], ["cup_on_table", "fold_towel", "cup_on_table"])
    assert d.step_tasks().tolist() == ["cup_on_table"] * 3 + ["fold_towel"] * 2 + ["cup_on_table"]


def test_one_task_is_never_balanced() -> None:
    s = StepSampler(demos([30, 20], ["cup_on_table"] * 2), balanced=True)
    assert not s.balanced and s.tasks == ["cup_on_table"]
    assert [len(g) for g in s.groups] == [50]


def test_bf16_follows_the_cpu_unless_asked(monkeypatch: pytest.MonkeyPatch) -> None:
    """Emulated bf16 ran 11x slower than fp32 on an AVX2 CPU: the default asks the CPU, and
    the choice is resolved once so the checkpoint records what ran."""
    assert isinstance(native_bf16(), bool)
    for cpu_has_it in (True, False):
        monkeypatch.setattr(vla_train, "native_bf16", lambda v=cpu_has_it: v)
        assert TrainConfig().bf16 is cpu_has_it
        assert TrainConfig(bf16=True).bf16 is True and TrainConfig(bf16=False).bf16 is False
    base = ["train", "--demos", "d", "--out", "o.safetensors"]
    assert _parser().parse_args(base).bf16 is None
    assert _parser().parse_args([*base, "--bf16"]).bf16 is True
    assert _parser().parse_args([*base, "--no-bf16"]).bf16 is False
    with pytest.raises(SystemExit):  # not both
        _parser().parse_args([*base, "--bf16", "--no-bf16"])
