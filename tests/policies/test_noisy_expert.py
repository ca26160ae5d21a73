"""`NoisyExpert`: the scripted expert plus a seeded Ornstein-Uhlenbeck joint offset, with the
key-point feature tap the estimator reads."""

from __future__ import annotations

import numpy as np
import pytest

from vlaconf.drivers.description import load_robot
from vlaconf.policies.base import Observation
from vlaconf.policies.experts import build_expert, expert_tasks
from vlaconf.policies.noisy_expert import ExpertNoise, NoisyExpert, OUPath
from vlaconf.runtime.features import TapDims, tap_dims
from vlaconf.sim.key_points import SIZE
from vlaconf.sim.task_config import load_task
from vlaconf.sim.world import SimWorld


@pytest.fixture(scope="module")
def cup_world() -> tuple[SimWorld, object]:
    robot = load_robot("fr3")
    world = SimWorld(robot.sim_asset(), load_task("cup_on_table"))
    world.reset(3)
    return world, robot


def make(world: SimWorld, robot: object, std: float) -> NoisyExpert:
    expert = build_expert(world, robot.build_pinocchio(), robot.tcp_frame)  # type: ignore[attr-defined]
    return NoisyExpert(expert, task="cup_on_table", tasks=expert_tasks(), noise=ExpertNoise(std_rad=std))


def observe(world: SimWorld, robot: object, step: int) -> Observation:
    q = np.asarray(robot.home, dtype=np.float64)  # type: ignore[attr-defined]
    return Observation(q=q, dq=np.zeros(7), gripper_width=0.08, gripper_command=0.0,
                       instruction="put the cup on the black area of the table", step=step,
                       timestamp=step / 15, sim_state=world.privileged_state())


def test_zero_noise_is_the_expert_and_the_tap_is_the_key_points(cup_world) -> None:
    world, robot = cup_world
    noisy, clean = make(world, robot, 0.0), make(world, robot, 0.0).expert
    noisy.reset(instruction="", seed=0)
    clean.reset(instruction="", seed=0)
    obs = observe(world, robot, 0)
    out = noisy.infer(obs)
    np.testing.assert_array_equal(out.actions, clean.infer(obs).actions)
    visual, language = out.features.visual, out.features.language
    assert visual is not None and language is not None
    assert visual.shape == (SIZE,) and np.isfinite(visual).all()
    np.testing.assert_allclose(visual[:3], world.privileged_state()["cup_pos"], atol=1e-6)
    assert np.all(visual[3:] == 0)  # cup_on_table has one key point; the rest are padding
    assert language.tolist() == [float(t == "cup_on_table") for t in expert_tasks()]
    assert tap_dims(noisy) == TapDims(visual=SIZE, language=len(expert_tasks()))
    assert noisy.metadata.name.startswith("noisy_") and not noisy.metadata.uses_images


def test_noise_offsets_the_expert_rows_reproducibly_and_overlapping_chunks_agree(cup_world) -> None:
    world, robot = cup_world
    noisy = make(world, robot, 0.01)
    clean = noisy.expert
    noisy.reset(instruction="", seed=7)
    a0 = noisy.infer(observe(world, robot, 0)).actions
    a8 = noisy.infer(observe(world, robot, 8)).actions
    clean.reset(instruction="", seed=7)
    c0 = clean.infer(observe(world, robot, 0)).actions
    c8 = clean.infer(observe(world, robot, 8)).actions
    off0, off8 = a0[:, :7] - c0[:, :7], a8[:, :7] - c8[:, :7]
    assert np.abs(off0).max() > 1e-4  # the noise is there
    np.testing.assert_allclose(off0[8:], off8[:8], atol=1e-12)  # one path, indexed by step
    np.testing.assert_array_equal(a0[:, 7], c0[:, 7])  # the gripper column is the expert's
    again = make(world, robot, 0.01)
    again.reset(instruction="", seed=7)
    np.testing.assert_array_equal(again.infer(observe(world, robot, 0)).actions, a0)
    again.reset(instruction="", seed=8)
    assert not np.array_equal(again.infer(observe(world, robot, 0)).actions, a0)


def test_ou_path_has_the_stationary_std_and_correlation_time() -> None:
    period, tau, std = 1 / 15, 1.0, 0.005
    path = OUPath(7, std, tau, period, seed=0).at(np.arange(20000))
    assert path.std() == pytest.approx(std, rel=0.1)
    lag = round(tau / period)  # one correlation time: autocorrelation exp(-1)
    rho = np.mean([np.corrcoef(path[:-lag, j], path[lag:, j])[0, 1] for j in range(7)])
    assert rho == pytest.approx(np.exp(-1), abs=0.08)


@pytest.mark.parametrize(("std", "tau"), [(-0.01, 1.0), (float("nan"), 1.0), (0.01, 0.0), (0.01, -1.0)])
def test_bad_noise_is_refused_with_the_field_named(std: float, tau: float) -> None:
    with pytest.raises(ValueError, match="ExpertNoise"):
        ExpertNoise(std_rad=std, tau_s=tau)


def test_unknown_task_and_infer_before_reset_are_refused(cup_world) -> None:
    world, robot = cup_world
    with pytest.raises(ValueError, match="not one of"):
        NoisyExpert(make(world, robot, 0.0).expert, task="juggle", tasks=expert_tasks())
    with pytest.raises(RuntimeError, match="before reset"):
        make(world, robot, 0.0).infer(observe(world, robot, 0))
