"""Checkpoint round trip and errors that name the field."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from vlaconf.confidence import checkpoint
from vlaconf.confidence.checkpoint import Checkpoint, CheckpointError
from vlaconf.confidence.config import Calibration, HeadConfig, PlattParams, TrainConfig
from vlaconf.confidence.model import VLAConfNet


def _ckpt() -> Checkpoint:
    torch.manual_seed(0)
    net = VLAConfNet(HeadConfig(visual_dim=6, language_dim=4, proprio_dim=3, mix_hidden=16,
                                feature_dim=8, proj_dim=8, head_hidden=8, coin_dim=8))
    net.set_input_stats(torch.randn(13), torch.rand(13) + 0.5)
    net.set_prior_stats(torch.randn(32, 6), torch.randn(32, 4), torch.randn(32, 3),
                        torch.arange(1, 33))
    cal = Calibration(pre=PlattParams(a=0.5, b=1.0), online=PlattParams(a=0.25, b=-0.5))
    return Checkpoint(net=net.eval(), train=TrainConfig(steps=7), calibration=cal, feature_layer=3)


def _rewrite(src, dst, edit) -> None:
    with safe_open(str(src), framework="pt") as f:
        header = json.loads(f.metadata()["vlaconf"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open is not iterable)
    edit(header, tensors)
    save_file(tensors, str(dst), metadata={"vlaconf": json.dumps(header)})


def test_round_trip_keeps_scores_and_header(tmp_path) -> None:
    ck = _ckpt()
    path = tmp_path / "e.safetensors"
    checkpoint.save(ck, path)
    back = checkpoint.load(path)
    args = (torch.randn(5, 6), torch.randn(5, 4), torch.randn(5, 3), torch.tensor([1, 2, 3, 300, 7]))
    with torch.no_grad():
        np.testing.assert_array_equal(ck.net(*args).numpy(), back.net(*args).numpy())
    assert back.calibration == ck.calibration
    assert back.train == ck.train and back.feature_layer == 3
    header = checkpoint.read_header(path)
    assert header["format_version"] == checkpoint.FORMAT_VERSION
    assert header["head"]["step_horizon"] == 256 and header["head"]["coin_dim"] == 8
    assert len(header["normalisation"]["input_mean"]) == 13


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (lambda h, t: h.update(format_version=2), "format_version"),
        (lambda h, t: h.update(format="other"), "format"),
        (lambda h, t: h["head"].pop("coin_dim"), "head.coin_dim"),
        (lambda h, t: h.pop("calibration"), "calibration"),
        (lambda h, t: h["calibration"].update(online={"a": -1.0, "b": 0.0}), "calibration.online"),
        (lambda h, t: h["normalisation"].update(input_std=[1.0] * 12), "normalisation.input_std"),
        (lambda h, t: h["head"].update(proj_dim=9), "head.proj.0.weight"),
        (lambda h, t: t.pop("head.coin.2.bias"), "head.coin.2.bias"),
        (lambda h, t: t.update(extra=torch.zeros(1)), "extra"),
        (lambda h, t: h["head"].update(colour="red"), "head.colour"),
    ],
)
def test_bad_checkpoints_name_the_field(tmp_path, edit, field) -> None:
    good, bad = tmp_path / "g.safetensors", tmp_path / "b.safetensors"
    checkpoint.save(_ckpt(), good)
    _rewrite(good, bad, edit)
    with pytest.raises(CheckpointError, match=f"'{field}"):
        checkpoint.load(bad)


def test_foreign_file_is_rejected(tmp_path) -> None:
    path = tmp_path / "x.safetensors"
    path.write_bytes(b"not a safetensors file at all")
    with pytest.raises(CheckpointError, match="not a safetensors checkpoint"):
        checkpoint.load(path)
    save_file({"w": torch.zeros(2)}, str(path))
    with pytest.raises(CheckpointError, match="'vlaconf'"):
        checkpoint.load(path)
