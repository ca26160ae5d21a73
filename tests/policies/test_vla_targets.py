"""Chunk targets in both action spaces, the normaliser, the batcher and the auxiliary loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vlaconf.policies.base import Observation
from vlaconf.policies.builtin_vla import BuiltinVLA
from vlaconf.policies.vla_checkpoint import VLACheckpoint
from vlaconf.policies.vla_data import DemoSet, commanded_joints
from vlaconf.policies.vla_kinematics import TcpKinematics, kinematics
from vlaconf.policies.vla_model import VLAConfig, VLAModel
from vlaconf.policies.vla_targets import Batcher, ChunkSpace, Normaliser
from vlaconf.policies.vla_vocab import Vocab
from vlaconf.tests.policies.test_vla_model import TINY

INSTRUCTION = "put the cup on the black area of the table"
TCP = VLAConfig(**{**TINY.to_json(), "stem_channels": (8, 16), "action_space": "tcp_delta",
                   "aux_points": 1})


@pytest.fixture(scope="module")
def kin() -> TcpKinematics:
    return kinematics("fr3")


def line_demos(kin: TcpKinematics, n: int = 40) -> DemoSet:
    """Two 20-step episodes of a descending TCP line, commanded one step ahead; the cup's key
    point moves with the image's bright pixel."""
    p0, r0 = kin.ik.fk(kin.ik.rest)
    q, qs = kin.ik.rest, []
    for s in np.linspace(0.0, 1.0, n + 1):
        q = kin.ik.solve(q, p0 + s * np.array([0.05, 0.0, -0.08]), r0)
        qs.append(q)
    qa = np.array(qs, np.float32)
    grip = (np.arange(n) % 20 > 12).astype(np.float32)[:, None]
    # The measured arm trails its command by one step, as a tracking servo does.
    state = np.concatenate([qa[np.maximum(np.arange(n) - 1, 0)], np.full((n, 1), 0.08, np.float32)],
                           axis=1)
    action = np.concatenate([qa[1:], grip], axis=1)
    rng = np.random.default_rng(0)
    frames = np.zeros((n, 16, 16, 3), np.uint8)
    env = np.full((n, 12), np.nan, np.float32)
    for i in range(n):
        x, y = rng.integers(0, 16, 2)
        frames[i, y, x] = 255
        env[i, :3] = [0.4 + 0.01 * x, 0.01 * y, 0.045]
    return DemoSet(frames=frames, state=state, action=action,
                   episode_end=np.repeat([n // 2, n], n // 2).astype(np.int64),
                   instruction=np.zeros(n, np.int64), instructions=[INSTRUCTION],
                   tasks=["cup_on_table"] * 2, env=env, robot="fr3",
                   commanded=commanded_joints(state, action))


def test_tcp_targets_round_trip_to_the_demo_joints(kin: TcpKinematics) -> None:
    d = line_demos(kin)
    space = ChunkSpace(d, 16, kin)
    norm = Normaliser.fit(d, 16, space=space)
    assert norm.state_mean.shape == (20,) and norm.action_mean.shape == (16, 7)
    assert (norm.state_std[8:] >= 1e-2).all()  # the floor on the barely varying TCP features
    b = Batcher(d, norm, Vocab.from_texts([INSTRUCTION]), horizon=16, max_words=6, shift=0,
                space=space, aux_points=1)
    out = b.batch(np.arange(len(d)), None)
    assert out["state"].shape == (40, 20) and out["actions"].shape == (40, 16, 7)
    assert out["env"].shape == (40, 3) and torch.isfinite(out["env"]).all()
    target = norm.denorm_actions(out["actions"].numpy())
    for i in (0, 7, 19, 25):
        assert d.commanded is not None
        joints = kin.to_joints(d.commanded[i], target[i])
        ref = d.action[space.chunk_idx[i]]
        assert np.abs(joints[:, :7] - ref[:, :7]).max() < 5e-3
        np.testing.assert_allclose(joints[:, 7], ref[:, 7], atol=1e-5)


def test_env_normalisation_keeps_missing_points_missing(kin: TcpKinematics) -> None:
    d = line_demos(kin)
    norm = Normaliser.fit(d, 16, space=ChunkSpace(d, 16, kin))
    assert norm.env_mean is not None and norm.env_std is not None
    assert (norm.env_std[3:] == 1.0).all() and (norm.env_mean[3:] == 0.0).all()
    e = norm.norm_env(d.env if d.env is not None else np.zeros(0, np.float32))
    assert np.isnan(e[:, 3:]).all() and abs(float(e[:, 0].mean())) < 1e-4
    back = Normaliser.from_json(norm.to_json(), 16, state_dim=20, action_dim=7)
    np.testing.assert_array_equal(back.env_std, norm.env_std)


def test_the_auxiliary_loss_learns_where_the_point_is(kin: TcpKinematics) -> None:
    torch.manual_seed(0)
    d = line_demos(kin)
    space = ChunkSpace(d, 16, kin)
    norm = Normaliser.fit(d, 16, space=space)
    b = Batcher(d, norm, Vocab.from_texts([INSTRUCTION]), horizon=16, max_words=6, shift=0,
                space=space, aux_points=1).batch(np.arange(len(d)), None)
    m = VLAModel(TCP)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-2)

    @torch.no_grad()
    def aux() -> float:
        assert m.aux_head is not None
        xy = m.trunk(b["image"], b["words"], b["word_mask"], b["state"]).keypoint_xy
        assert xy is not None
        return float(((m.aux_head(xy) - b["env"]) ** 2).mean())

    first = aux()
    for _ in range(60):
        loss = m.loss(b["image"], b["words"], b["word_mask"], b["state"], b["actions"],
                      b["action_valid"], flow_samples=2, env=b["env"])
        opt.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
    assert aux() < 0.5 * first


def test_a_tcp_checkpoint_acts_in_joint_space(kin: TcpKinematics) -> None:
    torch.manual_seed(0)
    d = line_demos(kin)
    norm = Normaliser.fit(d, 16, space=ChunkSpace(d, 16, kin))
    ck = VLACheckpoint(model=VLAModel(TCP).eval(), vocab=Vocab.from_texts([INSTRUCTION]),
                       norm=norm, camera="observation.images.scene", record_size=(320, 180),
                       control_hz=15.0, robot="fr3")
    policy = BuiltinVLA(ck, flow_steps=3)
    policy.reset(instruction=INSTRUCTION, seed=0)
    q = d.state[0, :7].astype(np.float64)
    obs = Observation(q=q, dq=np.zeros(7), gripper_width=0.08, gripper_command=0.0,
                      instruction=INSTRUCTION, step=0, timestamp=0.0,
                      images={"scene": np.zeros((180, 320, 3), np.uint8)})
    out = policy.infer(obs)
    assert out.actions.shape == (16, 8) and np.isfinite(out.actions).all()
    assert (out.actions >= norm.action_low - 1e-9).all() and (out.actions <= norm.action_high + 1e-9).all()
    # An untrained head predicts TCP motions of the demos' scale: joints stay near the arm.
    assert np.abs(out.actions[:, :7] - q).max() < 0.6


def test_the_base_is_the_target_in_force_unless_there_was_none() -> None:
    state = np.zeros((4, 8), np.float32)
    action = np.zeros((4, 8), np.float32)
    action[0, :7] = 0.05
    action[1, :7] = np.nan  # a hold: nothing was in force at step 2
    action[2, :7] = 0.5  # further than MAX_START_GAP from where the arm is at step 3
    base = commanded_joints(state, action)
    np.testing.assert_array_equal(base[0], 0.0)  # first step: the measured joints
    np.testing.assert_allclose(base[1], 0.05)
    np.testing.assert_array_equal(base[2], 0.0)
    np.testing.assert_array_equal(base[3], 0.0)
