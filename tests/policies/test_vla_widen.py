"""`add_context`: a trained head widened to take the key points, the same function until trained."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from vlaconf.policies import vla_checkpoint as ck
from vlaconf.policies.vla_cli import main
from vlaconf.policies.vla_model import VLAModel
from vlaconf.policies.vla_train import TrainConfig, train
from vlaconf.policies.vla_widen import add_context
from vlaconf.tests.policies.test_vla_data import write_demos
from vlaconf.tests.policies.test_vla_model import TINY
from vlaconf.tests.policies.test_vla_stages import STAGED as POINTS  # one key point, own stem


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3-step run of a model with one key point (checkpoint and train state)."""
    root = tmp_path_factory.mktemp("widen")
    write_demos(root / "demos", env=True)
    out = root / "m.safetensors"
    train([root / "demos"], out, TrainConfig(minutes=None, max_steps=3, batch=4, bf16=False,
                                             progress=False, ema=0.9, model=POINTS))
    return out


def _velocity(model: VLAModel, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    cfg = model.cfg
    mask = torch.zeros(2, cfg.max_words, dtype=torch.bool)
    mask[:, :3] = True
    out = model.trunk(torch.rand(2, 3, cfg.input_size, cfg.input_size, generator=g),
                      torch.randint(0, cfg.vocab_size, (2, cfg.max_words), generator=g), mask,
                      torch.randn(2, cfg.state_dim, generator=g))
    x = torch.randn(2, cfg.chunk, cfg.action_dim, generator=g)
    return model.velocity(x, torch.rand(2, generator=g), out.context).detach()


def test_widened_head_computes_what_the_original_did(trained: Path, tmp_path: Path) -> None:
    wide = add_context(trained, tmp_path / "w.safetensors")
    back = ck.load(tmp_path / "w.safetensors")
    orig = ck.load(trained).model
    assert back.model.cfg.aux_in_context and not orig.cfg.aux_in_context
    extra = 3 * POINTS.aux_points + POINTS.state_dim
    assert back.model.head[0].weight.shape[1] == orig.head[0].weight.shape[1] + extra
    assert back.train["aux_in_context_from"]["columns"] == extra
    assert wide.train["aux_in_context_from"]["checkpoint"] == str(trained)
    # Equal up to float rounding (a wider matmul sums in another order).
    torch.testing.assert_close(_velocity(back.model), _velocity(orig), rtol=1e-5, atol=1e-6)


def test_train_state_is_padded_and_the_resume_trains_the_new_columns(
        trained: Path, tmp_path: Path) -> None:
    out = tmp_path / "w.safetensors"
    add_context(trained, out)
    _, src = ck._header(ck.train_state_path(trained))
    _, dst = ck._header(ck.train_state_path(out))
    for key in ("param", "exp_avg", "exp_avg_sq"):
        a, b = src[f"{key}/head.0.weight"], dst[f"{key}/head.0.weight"]
        torch.testing.assert_close(b[:, : a.shape[1]], a, rtol=0, atol=0)
        assert not b[:, a.shape[1]:].any()
    cols = src["param/head.0.weight"].shape[1]
    cfg = TrainConfig(minutes=None, max_steps=5, batch=4, bf16=False, progress=False, ema=0.0,
                      lr=3e-3, warmup_steps=1, model=POINTS)
    train([trained.parent / "demos"], out, cfg, resume=True)
    c = ck.load(out)
    assert c.model.cfg.aux_in_context and c.train["train_steps"] == 3 + 5  # went on from 3
    assert c.model.head[0].weight[:, cols:].abs().sum() > 0  # the new inputs are in use


def test_refuses_what_it_cannot_widen(trained: Path, tmp_path: Path) -> None:
    with pytest.raises(ck.VLACheckpointError, match="--out is the checkpoint"):
        add_context(trained, trained)
    add_context(trained, tmp_path / "w.safetensors")
    with pytest.raises(ck.VLACheckpointError, match="aux_in_context': already true"):
        add_context(tmp_path / "w.safetensors", tmp_path / "w2.safetensors")
    src = ck.load(trained)
    no_points = replace(TINY, vocab_size=src.model.cfg.vocab_size)
    plain = ck.VLACheckpoint(model=VLAModel(no_points), vocab=src.vocab, norm=src.norm,
                             camera="observation.images.scene", record_size=(320, 180),
                             control_hz=15.0)
    ck.save(plain, tmp_path / "plain.safetensors")
    with pytest.raises(ck.VLACheckpointError, match="aux_points': 0"):
        add_context(tmp_path / "plain.safetensors", tmp_path / "p2.safetensors")


def test_cli_writes_the_copy_and_names_errors(trained: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["add-context", str(trained), "--out", str(tmp_path / "c.safetensors")]) == 0
    assert "aux_in_context=true columns=" in capsys.readouterr().out
    assert main(["add-context", str(trained), "--out", str(trained)]) == 2
    assert "--out is the checkpoint being read" in capsys.readouterr().err


def test_a_copy_without_a_source_state_leaves_no_stale_one(trained: Path, tmp_path: Path) -> None:
    bare = tmp_path / "bare.safetensors"
    ck.save(ck.load(trained), bare)  # weights alone, no train state beside them
    out = tmp_path / "w.safetensors"
    add_context(trained, out)
    assert ck.train_state_path(out).is_file()
    add_context(bare, out)  # over the earlier copy: its padded state belongs to another run
    assert not ck.train_state_path(out).is_file()
    assert ck.load(out).model.cfg.aux_in_context
