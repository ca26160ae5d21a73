"""`BuiltinVLA` as a `Policy`: action chunks, the FeatureTap from the same pass, seeding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from vlaconf.confidence.tap import FeatureTap
from vlaconf.policies.base import Observation, Policy
from vlaconf.policies.builtin_vla import BuiltinVLA
from vlaconf.policies.vla_checkpoint import VLACheckpoint, save
from vlaconf.policies.vla_data import DemoSet
from vlaconf.policies.vla_model import VLAModel
from vlaconf.policies.vla_targets import Normaliser
from vlaconf.policies.vla_vocab import Vocab
from vlaconf.tests.policies.test_vla_model import TINY

INSTRUCTION = "put the cup on the black area of the table"


def synthetic_demos(n: int = 40, seed: int = 0) -> DemoSet:
    """Two 20-step episodes of smooth joint motion, gripper closing halfway."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n, dtype=np.float32)[:, None]
    q = (0.3 * np.sin(3 * t + np.arange(7)) + rng.normal(0, 0.01, (n, 7))).astype(np.float32)
    state = np.concatenate([q, np.full((n, 1), 0.08, np.float32)], axis=1)
    action = np.concatenate([q + 0.02, (t > 0.5).astype(np.float32)], axis=1)
    return DemoSet(frames=rng.integers(0, 255, (n, 32, 32, 3), dtype=np.uint8), state=state,
                   action=action, episode_end=np.repeat([n // 2, n], n // 2).astype(np.int64),
                   instruction=np.zeros(n, np.int64), instructions=[INSTRUCTION],
                   tasks=["cup_on_table", "cup_on_table"])


def tiny_checkpoint(seed: int = 0) -> VLACheckpoint:
    torch.manual_seed(seed)
    demos = synthetic_demos()
    vocab = Vocab.from_texts([INSTRUCTION])
    return VLACheckpoint(model=VLAModel(TINY).eval(), vocab=vocab,
                         norm=Normaliser.fit(demos, TINY.chunk), camera="observation.images.scene",
                         record_size=(320, 180), control_hz=15.0, train={"seed": seed})


def observation(seed: int = 0, step: int = 0) -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(q=np.linspace(-0.2, 0.2, 7), dq=np.zeros(7), gripper_width=0.08,
                       gripper_command=0.0, instruction=INSTRUCTION, step=step, timestamp=0.0,
                       images={"scene": rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8)})


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def test_infer_returns_a_bounded_chunk_and_the_tap() -> None:
    ck = tiny_checkpoint()
    policy = BuiltinVLA(ck, flow_steps=4)
    assert isinstance(policy, Policy)
    md = policy.metadata
    assert (md.chunk, md.control_hz, md.uses_images) == (16, 15.0, True)
    policy.reset(instruction=INSTRUCTION, seed=0)
    out = policy.infer(observation())
    assert out.actions.shape == (16, 8) and np.isfinite(out.actions).all()
    assert (out.actions >= ck.norm.action_low - 1e-9).all()
    assert (out.actions <= ck.norm.action_high + 1e-9).all()
    assert ((out.actions[:, 7] >= 0) & (out.actions[:, 7] <= 1)).all()
    tap = out.features
    assert isinstance(tap, FeatureTap) and not tap.is_empty and tap.layer == TINY.tap_layer
    assert tap.visual is not None and tap.visual.shape == (4, 32) and tap.visual.dtype == np.float32
    assert tap.language is not None and tap.language.shape == (TINY.max_words, 32)
    n_words = len(INSTRUCTION.split())
    assert tap.language_mask is not None
    assert tap.language_mask.tolist() == [True] * min(n_words, 6) + [False] * (6 - min(n_words, 6))


def test_tap_comes_from_the_one_trunk_pass() -> None:
    ck = tiny_checkpoint()
    policy = BuiltinVLA(ck, flow_steps=5)
    policy.reset(instruction="put the cup", seed=0)
    trunk_calls: list[torch.Tensor] = []
    head_calls: list[int] = []
    tapped = ck.model.layers[TINY.tap_layer - 1]
    h1 = tapped.register_forward_hook(lambda _m, _i, o: trunk_calls.append(o.clone()))
    h2 = ck.model.head.register_forward_hook(lambda _m, _i, _o: head_calls.append(1))
    try:
        out = policy.infer(observation())
    finally:
        h1.remove()
        h2.remove()
    assert len(trunk_calls) == 1  # no extra forward pass for the features
    assert len(head_calls) == 5  # one head call per Euler step
    assert out.features.visual is not None and out.features.language is not None
    np.testing.assert_array_equal(out.features.visual, trunk_calls[0][0, :4].numpy())
    np.testing.assert_array_equal(out.features.language, trunk_calls[0][0, 4:10].numpy())
    assert out.features.language_mask is not None
    assert out.features.language_mask.tolist() == [True] * 3 + [False] * 3


def test_same_seed_same_chunk_other_seed_other_chunk() -> None:
    policy = BuiltinVLA(tiny_checkpoint(), flow_steps=3, noise_scale=1.0)  # sampled, as trained
    obs = observation()
    policy.reset(instruction=INSTRUCTION, seed=7)
    a = [policy.infer(obs).actions for _ in range(2)]
    policy.reset(instruction=INSTRUCTION, seed=7)
    b = [policy.infer(obs).actions for _ in range(2)]
    policy.reset(instruction=INSTRUCTION, seed=8)
    c = policy.infer(obs).actions
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c)


def test_joint_columns_follow_the_observed_state() -> None:
    """Joint targets are state + delta: shifting q shifts the chunk (inside the clip range)."""
    policy = BuiltinVLA(tiny_checkpoint(), flow_steps=3)
    ck = policy.ckpt
    obs = observation()
    state = obs.state
    policy.reset(instruction=INSTRUCTION, seed=1)
    normed = np.zeros((16, 8), np.float32)
    a = ck.norm.absolute(normed, state)
    b = ck.norm.absolute(normed, state + np.float32(0.01))
    inside = (a[:, :7] > ck.norm.action_low[:7] + 0.02) & (a[:, :7] < ck.norm.action_high[:7] - 0.02)
    assert inside.any()
    np.testing.assert_allclose((b - a)[:, :7][inside], 0.01, atol=1e-6)


def test_missing_camera_is_named() -> None:
    policy = BuiltinVLA(tiny_checkpoint())
    obs = Observation(q=np.zeros(7), dq=np.zeros(7), gripper_width=0.0, gripper_command=0.0,
                      instruction="x", step=0, timestamp=0.0)
    with pytest.raises(ValueError, match="'scene'"):
        policy.infer(obs)


def test_loads_from_a_file(tmp_path: Path) -> None:
    ck = tiny_checkpoint()
    save(ck, tmp_path / "m.safetensors")
    a, b = BuiltinVLA(ck, flow_steps=2), BuiltinVLA(tmp_path / "m.safetensors", flow_steps=2)
    obs = observation(3)
    for p in (a, b):
        p.reset(instruction=INSTRUCTION, seed=2)
    np.testing.assert_allclose(a.infer(obs).actions, b.infer(obs).actions, atol=1e-6)


def test_gripper_is_sent_open_or_closed_unless_asked_for_the_sample() -> None:
    ck = tiny_checkpoint()
    sampled = BuiltinVLA(ck, flow_steps=4, gripper_threshold=None)
    binary = BuiltinVLA(ck, flow_steps=4)
    for p in (sampled, binary):
        p.reset(instruction=INSTRUCTION, seed=3)
    raw = sampled.infer(observation()).actions
    out = binary.infer(observation()).actions
    assert set(np.unique(out[:, 7])) <= {0.0, 1.0}
    np.testing.assert_array_equal(out[:, 7], (raw[:, 7] > 0.5).astype(float))
    np.testing.assert_array_equal(out[:, :7], raw[:, :7])
    assert len(np.unique(raw[:, 7])) > 2  # the untrained sample is not already binary
    with pytest.raises(ValueError, match="gripper_threshold"):
        BuiltinVLA(ck, gripper_threshold=1.0)  # would never close the hand


def test_zero_noise_gives_one_chunk_per_observation() -> None:
    ck = tiny_checkpoint()
    a, b = BuiltinVLA(ck, flow_steps=4, noise_scale=0.0), BuiltinVLA(ck, flow_steps=4, noise_scale=0.0)
    a.reset(instruction=INSTRUCTION, seed=1)
    b.reset(instruction=INSTRUCTION, seed=2)
    np.testing.assert_array_equal(a.infer(observation()).actions, b.infer(observation()).actions)
    assert BuiltinVLA(ck).noise_scale == 0.0  # the default (docs/policy.md)
    noisy = BuiltinVLA(ck, flow_steps=4, gripper_threshold=None, noise_scale=1.0)
    noisy.reset(instruction=INSTRUCTION, seed=1)
    plain = BuiltinVLA(ck, flow_steps=4, gripper_threshold=None, noise_scale=0.0)
    plain.reset(instruction=INSTRUCTION, seed=1)
    assert not np.allclose(noisy.infer(observation()).actions, plain.infer(observation()).actions)
    with pytest.raises(ValueError, match="noise_scale"):
        BuiltinVLA(ck, noise_scale=1.5)


def test_gripper_levels_send_the_nearest_closure() -> None:
    ck = tiny_checkpoint()
    sampled = BuiltinVLA(ck, flow_steps=4, gripper_threshold=None)
    levels = BuiltinVLA(ck, flow_steps=4, gripper_levels=(1.0, 0.0, 0.2))
    for p in (sampled, levels):
        p.reset(instruction=INSTRUCTION, seed=3)
    raw = sampled.infer(observation()).actions
    out = levels.infer(observation()).actions
    want = np.array([min((0.0, 0.2, 1.0), key=lambda v: abs(v - c)) for c in raw[:, 7]])
    np.testing.assert_array_equal(out[:, 7], want)
    np.testing.assert_array_equal(out[:, :7], raw[:, :7])
    assert (want == 0.2).any()  # the untrained sample reaches the middle level
    # (0, 1) is the threshold rule at 0.5.
    binary = BuiltinVLA(ck, flow_steps=4, gripper_levels=(0.0, 1.0))
    binary.reset(instruction=INSTRUCTION, seed=3)
    np.testing.assert_array_equal(binary.infer(observation()).actions[:, 7],
                                  (raw[:, 7] > 0.5).astype(float))
    for bad in ((0.5,), (0.0, 1.2), (-0.1, 1.0)):
        with pytest.raises(ValueError, match="gripper_levels must be two or more closures"):
            BuiltinVLA(ck, gripper_levels=bad)


def test_recorded_gripper_levels_are_the_default() -> None:
    ck = tiny_checkpoint()
    ck.train["gripper_levels"] = [0.0, 0.2, 1.0]
    raw = BuiltinVLA(ck, flow_steps=4, gripper_threshold=None)  # as sampled, levels or not
    rec = BuiltinVLA(ck, flow_steps=4)
    assert raw.gripper_levels is None and list(rec.gripper_levels) == [0.0, 0.2, 1.0]
    ck.train["gripper_levels"] = [1.0]  # a demo set that never opened: the threshold rule
    assert BuiltinVLA(ck).gripper_levels is None
    ck.train["gripper_levels"] = [0.0, 1.5]
    with pytest.raises(ValueError, match="field 'train.gripper_levels': gripper_levels must be"):
        BuiltinVLA(ck)


TOWEL = "fold the towel in half"


def test_closure_levels_are_recorded_per_instruction() -> None:
    demos = synthetic_demos()
    demos.action[30:32, 7] = 0.2  # rows of the second instruction approach at 0.2
    demos.instruction[25:35] = 1
    demos.instructions.append(TOWEL)
    assert demos.closure_levels() == [0.0, 0.2, 1.0]
    assert demos.closure_levels_by_instruction() == {INSTRUCTION: [0.0, 1.0],
                                                     TOWEL: [0.2, 1.0]}


def test_each_instruction_sends_its_own_recorded_levels() -> None:
    ck = tiny_checkpoint()
    ck.train["gripper_levels"] = [0.0, 0.2, 1.0]
    ck.train["gripper_levels_by_instruction"] = {INSTRUCTION: [0.0, 1.0],
                                                 TOWEL: [0.0, 0.2, 1.0], "never opened": [1.0]}
    policy = BuiltinVLA(ck, flow_steps=4)
    sampled = BuiltinVLA(ck, flow_steps=4, gripper_threshold=None)
    for text, want in ((INSTRUCTION, [0.0, 1.0]), ("  Put the CUP on the black area of the table.",
                       [0.0, 1.0]), (TOWEL, [0.0, 0.2, 1.0]), ("something else", [0.0, 0.2, 1.0]),
                       ("never opened", [0.0, 0.2, 1.0])):
        policy.reset(instruction=text, seed=3)
        assert list(policy.gripper_levels) == want, text
    policy.reset(instruction=INSTRUCTION, seed=3)
    sampled.reset(instruction=INSTRUCTION, seed=3)
    raw = sampled.infer(observation()).actions[:, 7]
    np.testing.assert_array_equal(policy.infer(observation()).actions[:, 7],
                                  (raw > 0.5).astype(float))  # the 0.2 is never sent on the cup
    given = BuiltinVLA(ck, flow_steps=4, gripper_levels=(0.0, 0.2, 1.0))  # given ones win
    given.reset(instruction=INSTRUCTION, seed=3)
    assert list(given.gripper_levels) == [0.0, 0.2, 1.0]
    ck.train["gripper_levels_by_instruction"] = {TOWEL: [0.0, 2.0]}
    with pytest.raises(ValueError, match=r"'train.gripper_levels_by_instruction' \['fold the"):
        BuiltinVLA(ck)


def test_demos_record_the_closures_they_command() -> None:
    demos = synthetic_demos()
    demos.action[:, 7] = np.where(np.arange(len(demos)) % 3 == 0, 0.2, 1.0)
    demos.action[0, 7] = 0.55  # one row in many: not a level
    assert demos.closure_levels(min_share=0.05) == [0.2, 1.0]
