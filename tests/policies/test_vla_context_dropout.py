"""Context dropout: on a dropped sample the head acts from the key points and proprio alone."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from vlaconf.policies.vla_model import VLAConfig, VLAModel
from vlaconf.policies.vla_train import TrainConfig, train
from vlaconf.tests.policies.test_vla_model import TINY, _inputs

CONTEXT = VLAConfig(**{**TINY.to_json(), "stem_channels": (8, 16), "aux_points": 2,
                       "aux_in_context": True})


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _loss(m: VLAModel, p: float, seed: int = 0) -> torch.Tensor:
    x = _inputs(4, m.cfg)
    g = torch.Generator().manual_seed(seed)
    actions = torch.randn(4, m.cfg.chunk, m.cfg.action_dim, generator=g)
    valid = torch.ones(4, m.cfg.chunk, dtype=torch.bool)
    return m.loss(x["image"], x["words"], x["word_mask"], x["state"], actions, valid,
                  generator=g, flow_samples=2, context_dropout=p)


def test_a_dropped_sample_keeps_only_the_points_and_proprio() -> None:
    torch.manual_seed(0)
    m = VLAModel(CONTEXT)
    ctx = m.trunk(**_inputs(6, CONTEXT)).context
    out = m.drop_learned_context(ctx, 1.0)
    learned = m.context_dim - 3 * 2 - CONTEXT.state_dim
    assert torch.count_nonzero(out[:, :learned]) == 0
    torch.testing.assert_close(out[:, learned:], ctx[:, learned:])
    torch.testing.assert_close(m.drop_learned_context(ctx, 0.0), ctx)


def test_all_dropped_no_flow_gradient_reaches_the_transformer() -> None:
    torch.manual_seed(0)
    m = VLAModel(CONTEXT)
    _loss(m, 1.0).backward()
    trunk = [p.grad for n, p in m.named_parameters() if n.startswith("layers.")]
    assert all(g is None or torch.count_nonzero(g) == 0 for g in trunk)
    first = m.head[0].weight.grad
    assert first is not None and torch.count_nonzero(first) > 0


def test_no_dropout_is_the_loss_as_before() -> None:
    torch.manual_seed(0)
    m = VLAModel(CONTEXT)
    x = _inputs(4, CONTEXT)
    g = torch.Generator().manual_seed(0)
    actions = torch.randn(4, CONTEXT.chunk, CONTEXT.action_dim, generator=g)
    valid = torch.ones(4, CONTEXT.chunk, dtype=torch.bool)
    before = m.loss(x["image"], x["words"], x["word_mask"], x["state"], actions, valid,
                    generator=g, flow_samples=2)
    torch.testing.assert_close(_loss(m, 0.0), before)


def test_dropout_is_refused_without_the_points_in_context(tmp_path: Path) -> None:
    m = VLAModel(TINY)
    with pytest.raises(ValueError, match="aux_in_context"):
        m.drop_learned_context(torch.zeros(2, m.context_dim), 0.5)
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        VLAModel(CONTEXT).drop_learned_context(torch.zeros(2, VLAModel(CONTEXT).context_dim), 1.5)
    # Refused before any demo is read: the directory does not exist.
    with pytest.raises(ValueError, match="--context-dropout 0.5 needs .*aux_in_context"):
        train([tmp_path / "none"], tmp_path / "m.safetensors",
              TrainConfig(minutes=None, max_steps=1, context_dropout=0.5, model=TINY))
    with pytest.raises(ValueError, match=r"context_dropout must be in \[0, 1\], got -0.1"):
        train([tmp_path / "none"], tmp_path / "m.safetensors",
              TrainConfig(minutes=None, max_steps=1, context_dropout=-0.1, model=CONTEXT))


def test_the_cli_names_a_share_outside_0_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                           ) -> None:
    from vlaconf.policies.vla_cli import main

    rc = main(["train", "--demos", str(tmp_path), "--out", str(tmp_path / "m.safetensors"),
               "--context-dropout", "1.5"])
    assert rc == 2 and "--context-dropout must be in [0, 1], got 1.5" in capsys.readouterr().err


def test_a_kept_part_stays_on_a_dropped_sample() -> None:
    torch.manual_seed(0)
    m = VLAModel(CONTEXT)
    ctx = m.trunk(**_inputs(6, CONTEXT)).context
    d = CONTEXT.d_model
    out = m.drop_learned_context(ctx, 1.0, keep=("proprio",))
    assert torch.count_nonzero(out[:, :d]) == 0  # the pooled visual tokens
    torch.testing.assert_close(out[:, d: 2 * d], ctx[:, d: 2 * d])  # the proprio token
    assert torch.count_nonzero(out[:, 2 * d: 3 * d]) == 0  # the keypoint projection
    torch.testing.assert_close(out[:, 3 * d:], ctx[:, 3 * d:])  # the points and raw proprio
    with pytest.raises(ValueError, match=r"context_keep \['hands'\]: not learned parts"):
        m.drop_learned_context(ctx, 1.0, keep=("hands",))


def test_keep_without_a_dropout_or_a_part_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="needs a dropout > 0"):
        train([tmp_path / "none"], tmp_path / "m.safetensors",
              TrainConfig(minutes=None, max_steps=1, context_keep=("proprio",), model=CONTEXT))
    with pytest.raises(ValueError, match=r"context_keep \['pot'\]: not learned parts"):
        train([tmp_path / "none"], tmp_path / "m.safetensors",
              TrainConfig(minutes=None, max_steps=1, context_dropout=0.5, context_keep=("pot",),
                          model=CONTEXT))
