"""The weight average: its update rule, what the checkpoint and the train state hold, resume."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from vlaconf.policies import vla_checkpoint as ck
from vlaconf.policies.vla_cli import main
from vlaconf.policies.vla_ema import WeightAverage
from vlaconf.policies.vla_model import VLAModel
from vlaconf.policies.vla_train import TrainConfig, train
from vlaconf.tests.policies.test_vla_model import TINY
from vlaconf.tests.policies.test_vla_policy import tiny_checkpoint


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _fill(model: VLAModel, value: float) -> None:
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(value)


def test_update_lerps_with_the_warmed_up_decay() -> None:
    live = VLAModel(TINY)
    avg = WeightAverage(live, 0.99)
    _fill(avg.model, 1.0)
    _fill(live, 0.0)
    assert avg.rate() == pytest.approx(0.1)  # (1 + 0) / (10 + 0): the first update follows
    avg.update(live)
    assert float(next(avg.model.parameters()).flatten()[0]) == pytest.approx(0.1)
    avg.updates = 10_000  # long past the warm-up: the configured decay
    assert avg.rate() == 0.99
    avg.update(live)
    assert float(next(avg.model.parameters()).flatten()[0]) == pytest.approx(0.099)
    assert not any(p.requires_grad for p in avg.model.parameters())
    assert all(p.requires_grad for p in live.parameters())


@pytest.mark.parametrize("decay", [-0.1, 1.0])
def test_decay_out_of_range_is_refused(decay: float) -> None:
    with pytest.raises(ValueError, match="EMA decay"):
        WeightAverage(VLAModel(TINY), decay)
    with pytest.raises(ValueError, match="TrainConfig.ema"):
        TrainConfig(ema=decay, bf16=False)


def _weights(model: VLAModel) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in model.named_parameters()}


def _differs(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return any(not torch.equal(a[k], b[k]) for k in a)


def test_checkpoint_holds_the_average_and_raw_exports_the_optimised_weights(
        tmp_path: Path, demo_dir: Path) -> None:
    cfg = TrainConfig(minutes=None, max_steps=4, batch=4, bf16=False, progress=False,
                      model=TINY, ema=0.9)
    out = tmp_path / "m.safetensors"
    train([demo_dir], out, cfg)
    averaged = ck.load(out)
    assert averaged.train["weights"] == "ema" and averaged.train["ema"] == 0.9
    assert main(["raw", str(out), "--out", str(tmp_path / "raw.safetensors")]) == 0
    raw = ck.load(tmp_path / "raw.safetensors")
    assert raw.train["weights"] == "raw" and raw.train["train_steps"] == 4
    assert _differs(_weights(averaged.model), _weights(raw.model))
    # The raw export is the train state's weights, which resume from.
    state = ck.load(out).model  # the run's shape (its vocabulary sizes the embedding)
    ck.load_train_state(out, torch.optim.AdamW(state.parameters()), state)
    assert not _differs(_weights(state), _weights(raw.model))


def test_without_averaging_the_checkpoint_is_the_optimised_weights(
        tmp_path: Path, demo_dir: Path) -> None:
    cfg = TrainConfig(minutes=None, max_steps=3, batch=4, bf16=False, progress=False,
                      model=TINY, ema=0.0)
    out = tmp_path / "m.safetensors"
    train([demo_dir], out, cfg)
    c = ck.load(out)
    assert c.train["weights"] == "raw"
    state = ck.load(out).model
    _fill(state, 0.0)
    ck.load_train_state(out, torch.optim.AdamW(state.parameters()), state)
    assert not _differs(_weights(state), _weights(c.model))


def test_resume_goes_on_from_the_optimised_weights_and_the_average(
        tmp_path: Path, demo_dir: Path) -> None:
    """A resume of zero steps writes back exactly what it read: the average into the
    checkpoint, the optimised weights into the train state, the update count kept."""
    cfg = TrainConfig(minutes=None, max_steps=3, batch=4, bf16=False, progress=False,
                      model=TINY, ema=0.9)
    out = tmp_path / "m.safetensors"
    train([demo_dir], out, cfg)
    before_avg = _weights(ck.load(out).model)
    ck.raw_checkpoint(out, tmp_path / "raw0.safetensors")
    before_raw = _weights(ck.load(tmp_path / "raw0.safetensors").model)
    train([demo_dir], out, TrainConfig(minutes=None, max_steps=0, batch=4, bf16=False,
                                       progress=False, model=TINY, ema=0.9), resume=True)
    assert not _differs(before_avg, _weights(ck.load(out).model))
    ck.raw_checkpoint(out, tmp_path / "raw1.safetensors")
    assert not _differs(before_raw, _weights(ck.load(tmp_path / "raw1.safetensors").model))
    progress, _ = ck._header(ck.train_state_path(out))
    assert progress["ema_updates"] == 3


def test_raw_of_a_state_without_weights_names_what_is_missing(tmp_path: Path) -> None:
    """Train states written before weight averaging hold moments only."""
    model = VLAModel(TINY)
    out = tmp_path / "old.safetensors"
    ck.save(tiny_checkpoint(), out)
    save_file({"exp_avg/proprio.weight": torch.zeros_like(model.proprio.weight)},
              str(ck.train_state_path(out)), metadata={"vlaconf": "{}"})
    assert main(["raw", str(out), "--out", str(tmp_path / "r.safetensors")]) == 2
    with pytest.raises(ck.VLACheckpointError, match=r"param/\*"):
        ck.raw_checkpoint(out, tmp_path / "r.safetensors")


def test_raw_refuses_to_overwrite_the_checkpoint_it_reads(tmp_path: Path, demo_dir: Path) -> None:
    cfg = TrainConfig(minutes=None, max_steps=2, batch=4, bf16=False, progress=False,
                      model=TINY, ema=0.9)
    out = tmp_path / "m.safetensors"
    train([demo_dir], out, cfg)
    before = out.read_bytes()
    with pytest.raises(ck.VLACheckpointError, match="the checkpoint being read"):
        ck.raw_checkpoint(out, tmp_path / "." / "m.safetensors")
    assert main(["raw", str(out), "--out", str(out)]) == 2
    assert out.read_bytes() == before
