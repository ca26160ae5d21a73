"""bench/vla_oracle.py: the head's key-point context is the simulator's truth, where it has one."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vlaconf.policies.builtin_vla import BuiltinVLA
from vlaconf.policies.vla_checkpoint import VLACheckpoint
from vlaconf.policies.vla_model import VLAConfig, VLAModel
from vlaconf.tests.policies.test_vla_context_dropout import CONTEXT
from vlaconf.tests.policies.test_vla_policy import INSTRUCTION, observation, tiny_checkpoint

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from vla_oracle import OraclePoints, PointsOnly, check


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _checkpoint(model_cfg: VLAConfig = CONTEXT) -> VLACheckpoint:
    ck = tiny_checkpoint()
    torch.manual_seed(0)
    norm = dataclasses.replace(ck.norm, env_mean=np.full(12, 0.1, np.float32),
                               env_std=np.full(12, 0.5, np.float32))
    return dataclasses.replace(ck, model=VLAModel(model_cfg).eval(), norm=norm)


def test_the_truth_replaces_the_estimate_where_the_task_has_a_point() -> None:
    policy = OraclePoints(BuiltinVLA(_checkpoint(), flow_steps=2, threads=1))
    policy.reset(instruction=INSTRUCTION, seed=0)
    obs = dataclasses.replace(observation(), sim_state={"cup_pos": np.array([0.6, -0.1, 0.02])})
    own = BuiltinVLA(_checkpoint(), flow_steps=2, threads=1)._trunk(obs)[0].key_points
    out = policy.infer(obs)
    assert out.actions.shape == (16, 8)
    seen = policy.vla._trunk(obs)[0].key_points
    assert own is not None and seen is not None
    # The cup's slot holds (truth - mean) / std; the task's missing second point keeps the head's.
    torch.testing.assert_close(seen[0, :3], torch.tensor([1.0, -0.4, -0.16]))
    torch.testing.assert_close(seen[0, 3:], own[0, 3:])
    assert not torch.allclose(seen[0, :3], own[0, :3])


def test_a_head_without_the_points_is_refused() -> None:
    ck = _checkpoint(dataclasses.replace(CONTEXT, aux_in_context=False))
    with pytest.raises(ValueError, match="aux_in_context"):
        OraclePoints(BuiltinVLA(ck, threads=1))
    with pytest.raises(ValueError, match="aux_in_context"):
        check(ck)
    good = _checkpoint()
    head = good.model.aux_head
    check(good)  # what bench/policy.py runs before the latency bench on the same checkpoint
    assert good.model.aux_head is head
    ck = dataclasses.replace(_checkpoint(), norm=dataclasses.replace(tiny_checkpoint().norm,
                                                                     env_mean=None, env_std=None))
    with pytest.raises(ValueError, match="norm.env_mean"):
        OraclePoints(BuiltinVLA(ck, threads=1))


def test_points_only_zeroes_the_learned_context_and_keeps_the_points_and_proprio() -> None:
    vla = BuiltinVLA(_checkpoint(), flow_steps=2, threads=1)
    model = vla.model
    seen: list[torch.Tensor] = []
    inner = model.velocity

    def spy(x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        seen.append(context.clone())
        return inner(x_t, t, context)

    model.velocity = spy  # type: ignore[method-assign]
    policy = PointsOnly(OraclePoints(vla))
    policy.reset(instruction=INSTRUCTION, seed=0)
    obs = dataclasses.replace(observation(), sim_state={"cup_pos": np.array([0.6, -0.1, 0.02])})
    assert policy.infer(obs).actions.shape == (16, 8)
    kept = 3 * CONTEXT.aux_points + CONTEXT.state_dim
    learned = model.context_dim - kept
    assert seen and all(float(c[:, :learned].abs().max()) == 0.0 for c in seen)
    assert all(float(c[:, learned:].abs().max()) > 0.0 for c in seen)
    torch.testing.assert_close(seen[0][0, learned: learned + 3], torch.tensor([1.0, -0.4, -0.16]))
    with pytest.raises(ValueError, match="--points-only needs .*aux_in_context"):
        PointsOnly(BuiltinVLA(_checkpoint(dataclasses.replace(CONTEXT, aux_in_context=False)),
                              threads=1))
