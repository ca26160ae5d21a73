"""The relative read-out (`VLAConfig.relative_points`): key point minus TCP from the context."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from vlaconf.policies import vla_checkpoint as ck
from vlaconf.policies.vla_cli import _model_config, _parser
from vlaconf.policies.vla_kinematics import TcpKinematics, kinematics
from vlaconf.policies.vla_model import RELATIVE_SCALE, VLAConfig, VLAModel
from vlaconf.policies.vla_targets import Batcher, ChunkSpace, Normaliser
from vlaconf.policies.vla_train import TrainConfig, train
from vlaconf.policies.vla_vocab import Vocab
from vlaconf.tests.policies.test_vla_data import write_demos
from vlaconf.tests.policies.test_vla_model import TINY
from vlaconf.tests.policies.test_vla_targets import INSTRUCTION, TCP, line_demos

RELATIVE = replace(TCP, relative_points=True, aux_in_context=True)


@pytest.fixture(scope="module")
def kin() -> TcpKinematics:
    return kinematics("fr3")


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _batcher(kin: TcpKinematics, relative: bool = True) -> Batcher:
    d = line_demos(kin)
    space = ChunkSpace(d, 16, kin)
    return Batcher(d, Normaliser.fit(d, 16, space=space), Vocab.from_texts([INSTRUCTION]),
                   horizon=16, max_words=6, shift=0, space=space, aux_points=1,
                   relative=relative)


def test_targets_are_each_point_minus_the_tcp(kin: TcpKinematics) -> None:
    b = _batcher(kin)
    idx = np.array([0, 7, 33])
    tcp, _ = kin.poses(b.demos.state[idx, :7])
    want = (b.demos.env[idx, :3] - tcp) / RELATIVE_SCALE
    np.testing.assert_allclose(b.batch(idx, None)["relative"].numpy(), want, atol=1e-5)
    assert "relative" not in _batcher(kin, relative=False).batch(idx, None)
    with pytest.raises(ValueError, match="relative targets need the tcp_delta space"):
        d = line_demos(kin)
        Batcher(d, Normaliser.fit(d, 16), Vocab.from_texts([INSTRUCTION]), horizon=16,
                max_words=6, aux_points=1, relative=True)


def test_the_read_out_is_linear_in_the_learned_context_and_trains_the_trunk(
        kin: TcpKinematics) -> None:
    torch.manual_seed(0)
    m = VLAModel(RELATIVE).train()
    b = _batcher(kin).batch(np.arange(8), None)
    out = m.trunk(b["image"], b["words"], b["word_mask"], b["state"])
    rel = m.relative_out(out.context)
    assert rel.shape == (8, 3)
    # Linear in the learned parts alone: the given columns after them do not move it.
    moved = out.context.clone()
    moved[:, m.learned_dim:] += 5.0
    torch.testing.assert_close(m.relative_out(moved), rel)
    with pytest.raises(ValueError, match="relative_out needs a relative_points model"):
        VLAModel(TCP).relative_out(out.context)
    assert m.context_dim > m.learned_dim  # the given columns the read-out must not see
    # The trunk (what inference runs) never calls the read-out; the loss does, once.
    calls: list[int] = []
    assert m.relative_head is not None
    m.relative_head.register_forward_hook(lambda *_: calls.append(1))
    m.trunk(b["image"], b["words"], b["word_mask"], b["state"])
    assert not calls
    args = (b["image"], b["words"], b["word_mask"], b["state"], b["actions"], b["action_valid"])
    plain = m.loss(*args, generator=torch.Generator().manual_seed(1))
    with_rel = m.loss(*args, generator=torch.Generator().manual_seed(1), relative=b["relative"])
    assert float(with_rel.detach()) > float(plain.detach()) and len(calls) == 1
    m.zero_grad()
    (with_rel - plain).backward()  # type: ignore[no-untyped-call]
    # The read-out's loss reaches the transformer, so the context itself must learn it.
    assert m.layers[0].self_attn.in_proj_weight.grad is not None
    assert float(m.layers[0].self_attn.in_proj_weight.grad.abs().sum()) > 0
    assert m.head[0].weight.grad is None or not m.head[0].weight.grad.any()


def test_relative_points_needs_points_and_the_tcp() -> None:
    with pytest.raises(ValueError, match="relative_points needs aux_points > 0"):
        replace(TINY, action_space="tcp_delta", relative_points=True)
    with pytest.raises(ValueError, match="tcp_delta"):
        replace(TINY, aux_points=1, relative_points=True)
    assert VLAConfig.from_json(RELATIVE.to_json()) == RELATIVE
    assert VLAModel(TCP).relative_head is None  # off by default


def test_a_run_trains_the_read_out(tmp_path: Path) -> None:
    root = tmp_path / "demos"
    write_demos(root, env=True)
    out = tmp_path / "r.safetensors"
    args = _parser().parse_args(["train", "--demos", str(root), "--out", str(out),
                                 "--relative-points", "--aux-in-context"])
    mcfg = replace(_model_config(args), image_size=16, stem_channels=(8, 16), d_model=32,
                   n_layers=2, n_heads=2, ff_mult=2, vocab_size=20, max_words=6,
                   head_hidden=64, time_dim=16, tap_layer=1, keypoint_image=32, keypoints=4,
                   aux_points=1, patch=8)
    assert mcfg.relative_points and mcfg.action_space == "tcp_delta"
    cfg = TrainConfig(minutes=None, max_steps=3, batch=4, bf16=False, progress=False, ema=0.0,
                      model=mcfg)
    r = train([root], out, cfg)
    assert r.steps == 3 and np.isfinite(r.last_loss)
    loaded = ck.load(out)
    assert loaded.model.cfg.relative_points and loaded.train["relative_weight"] == 1.0
    assert loaded.model.relative_head is not None
