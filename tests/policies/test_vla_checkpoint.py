"""Built-in VLA checkpoints: round trip, errors that name the field, training state."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from vlaconf.policies import vla_checkpoint as ck
from vlaconf.tests.policies.test_vla_policy import tiny_checkpoint


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _rewrite(src: Path, dst: Path, *, header: dict[str, object] | None = None,
             drop: str | None = None, reshape: str | None = None) -> None:
    with safe_open(str(src), framework="pt") as f:
        meta = json.loads((f.metadata() or {})["vlaconf"])
        tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    meta.update(header or {})
    if drop:
        del tensors[drop]
    if reshape:
        tensors[reshape] = torch.zeros(3)
    save_file(tensors, str(dst), metadata={"vlaconf": json.dumps(meta)})


def test_round_trip_keeps_weights_vocab_and_normalisation(tmp_path: Path) -> None:
    a = tiny_checkpoint()
    ck.save(a, tmp_path / "a.safetensors")
    b = ck.load(tmp_path / "a.safetensors")
    assert b.model.cfg == a.model.cfg and b.vocab.words == a.vocab.words
    assert (b.camera, b.record_size, b.control_hz, b.train) == (a.camera, a.record_size,
                                                                a.control_hz, a.train)
    for k, v in a.model.state_dict().items():
        torch.testing.assert_close(b.model.state_dict()[k], v)
    np.testing.assert_array_equal(b.norm.action_std, a.norm.action_std)
    assert not b.model.training


@pytest.mark.parametrize(("edit", "field"), [
    ({"header": {"format": "other"}}, "'format'"),
    ({"header": {"format_version": 9}}, "'format_version'"),
    ({"header": {"model": {"d_model": 32, "bogus": 1}}}, "'model'"),
    ({"header": {"vocab": ["a", "b"]}}, "'vocab'"),
    ({"header": {"normalisation": {"state_mean": [0.0] * 8}}}, "'normalisation.state_std'"),
    ({"header": {"record_size": [320]}}, "'record_size'"),
    ({"drop": "head.0.weight"}, "'tensor head.0.weight'"),
    ({"reshape": "proprio.bias"}, "'tensor proprio.bias'"),
    ({"reshape": "extra.thing"}, "'tensor extra.thing'"),
])
def test_bad_checkpoint_names_the_field(tmp_path: Path, edit: dict[str, object],
                                        field: str) -> None:
    ck.save(tiny_checkpoint(), tmp_path / "good.safetensors")
    _rewrite(tmp_path / "good.safetensors", tmp_path / "bad.safetensors", **edit)  # type: ignore[arg-type]
    with pytest.raises(ck.VLACheckpointError, match=f"field {field}"):
        ck.load(tmp_path / "bad.safetensors")


def test_not_a_checkpoint(tmp_path: Path) -> None:
    with pytest.raises(ck.VLACheckpointError, match="does not exist"):
        ck.load(tmp_path / "none.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(ck.VLACheckpointError, match="not a safetensors file"):
        ck.load(tmp_path / "junk.safetensors")
    save_file({"x": torch.zeros(1)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(ck.VLACheckpointError, match="metadata.vlaconf"):
        ck.load(tmp_path / "plain.safetensors")


def test_train_state_round_trip(tmp_path: Path) -> None:
    c = tiny_checkpoint()
    model = c.model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model.proprio(torch.randn(2, 8)).sum().backward()  # type: ignore[no-untyped-call]
    for p in model.parameters():
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    opt.step()
    ck.save_train_state(tmp_path / "m.safetensors", opt, model, {"step": 1, "samples": 2,
                                                                  "elapsed_s": 0.5})
    opt2 = torch.optim.AdamW(model.parameters(), lr=1e-3)
    progress = ck.load_train_state(tmp_path / "m.safetensors", opt2, model)
    assert progress["step"] == 1 and progress["samples"] == 2
    w = model.proprio.weight
    torch.testing.assert_close(opt2.state[w]["exp_avg"], opt.state[w]["exp_avg"])
    torch.testing.assert_close(opt2.state[w]["exp_avg_sq"], opt.state[w]["exp_avg_sq"])
