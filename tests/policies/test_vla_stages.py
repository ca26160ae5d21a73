"""Two-stage training (`TrainConfig.keypoint_share`): the keypoint path alone, then frozen."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest
import torch

from vlaconf.policies import vla_checkpoint as ck
from vlaconf.policies.vla_cli import _model_config, _parser
from vlaconf.policies.vla_model import VLAModel
from vlaconf.policies.vla_schedule import KeypointStage
from vlaconf.policies.vla_train import TrainConfig, train
from vlaconf.tests.policies.test_vla_data import write_demos
from vlaconf.tests.policies.test_vla_model import TINY

# A separate 32 px keypoint stem with the auxiliary head: the path stage one trains.
STAGED = replace(TINY, keypoint_image=32, aux_points=1, keypoints=4)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def env_demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("env_demos")
    write_demos(root, env=True)
    return root


def _cfg(steps: int, share: float) -> TrainConfig:
    return TrainConfig(minutes=None, max_steps=steps, batch=4, bf16=False, progress=False,
                       ema=0.0, lr=3e-3, warmup_steps=1, model=STAGED, keypoint_share=share)


def _split(model: VLAModel) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """(keypoint path, everything else) parameters by name."""
    path = {id(p) for m in model.keypoint_path() for p in m.parameters()}
    kp, rest = {}, {}
    for n, p in model.named_parameters():
        (kp if id(p) in path else rest)[n] = p.detach().clone()
    return kp, rest


def _changed(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> set[str]:
    return {k for k in a if not torch.equal(a[k], b[k])}


def test_stage_one_trains_the_keypoint_path_alone_then_it_stays_frozen(
        tmp_path: Path, env_demos: Path) -> None:
    out = tmp_path / "s.safetensors"
    train([env_demos], out, _cfg(0, 0.5))
    kp0, rest0 = _split(ck.load(out).model)
    # Stage one the whole budget (share 0.99 of 3 steps): only the keypoint path moves.
    train([env_demos], out, _cfg(3, 0.99), resume=True)
    c = ck.load(out)
    kp1, rest1 = _split(c.model)
    assert _changed(kp0, kp1) == set(kp0) and not _changed(rest0, rest1)
    assert "keypoints_frozen_at" not in c.train
    # Half of 4 steps: two more of stage one, then the path freezes and the rest trains.
    train([env_demos], out, _cfg(4, 0.5), resume=True)
    c = ck.load(out)
    kp2, rest2 = _split(c.model)
    assert c.train["keypoints_frozen_at"] == 5 and c.train["train_steps"] == 7
    assert _changed(kp1, kp2) == set(kp1)
    assert "head.0.weight" in _changed(rest1, rest2) and "layers.0.linear1.weight" in _changed(rest1, rest2)
    # A later resume, even one asking for no stage one, keeps the path frozen.
    train([env_demos], out, _cfg(2, 0.0), resume=True)
    kp3, rest3 = _split(ck.load(out).model)
    assert not _changed(kp2, kp3) and _changed(rest2, rest3)


def test_stage_one_needs_a_separate_keypoint_path_and_key_points(
        tmp_path: Path, env_demos: Path, demo_dir: Path) -> None:
    with pytest.raises(ValueError, match=r"--keypoint-share .*keypoint_image > 0 and aux_points > 0"):
        train([env_demos], tmp_path / "a.safetensors", replace(_cfg(1, 0.5), model=TINY))
    with pytest.raises(ValueError, match="observation.environment_state"):
        train([demo_dir], tmp_path / "b.safetensors", _cfg(1, 0.5))
    with pytest.raises(ValueError, match="--correction-share needs --corrections"):
        train([env_demos], tmp_path / "c.safetensors", replace(_cfg(1, 0.0), correction_share=0.3))
    with pytest.raises(ValueError, match="keypoint_share must be in"):
        _cfg(1, 1.0)


def test_each_stage_warms_up_and_decays_over_its_own_share() -> None:
    cfg = replace(_cfg(10, 0.25), warmup_steps=10)
    stage = KeypointStage(0.25)
    assert stage.stage_one(0.1) and stage.lr(0, cfg, 0.0) == pytest.approx(cfg.lr / 10)
    assert stage.lr(1000, cfg, 0.2499) == pytest.approx(cfg.lr * cfg.final_lr_frac, rel=1e-3)
    assert stage.switch(400, 0.25) and not stage.switch(401, 0.3) and not stage.stage_one(0.1)
    assert stage.lr(400, cfg, 0.25) == pytest.approx(cfg.lr / 10)  # a fresh warm-up
    assert stage.lr(1400, cfg, 0.625) == pytest.approx(cfg.lr * 0.55)  # half way: the mean
    assert not KeypointStage(0.0).stage_one(0.0) and not KeypointStage(0.0).switch(0, 0.5)


def test_cli_patch_and_share() -> None:
    base = ["train", "--demos", "d", "--out", "o.safetensors"]
    args = _parser().parse_args([*base, "--patch", "16", "--keypoint-share", "0.25"])
    cfg = _model_config(args)
    assert args.keypoint_share == 0.25
    assert (cfg.patch, cfg.stem_channels, cfg.n_visual) == (16, (32, 64, 128), 16)


def test_unfreeze_trains_a_frozen_path_again_end_to_end(tmp_path: Path, env_demos: Path) -> None:
    out = tmp_path / "u.safetensors"
    train([env_demos], out, _cfg(4, 0.5))
    c = ck.load(out)
    assert c.train["keypoints_frozen_at"] == 2
    levels = c.train["gripper_levels"]  # the closures the demos command, for BuiltinVLA
    assert levels == sorted(levels) and len(levels) >= 2 and 0.0 <= levels[0] <= levels[-1] <= 1.0
    kp0, rest0 = _split(c.model)
    train([env_demos], out, replace(_cfg(2, 0.0), unfreeze_keypoints=True), resume=True)
    c = ck.load(out)
    kp1, rest1 = _split(c.model)
    assert _changed(kp0, kp1) == set(kp0) and "head.0.weight" in _changed(rest0, rest1)
    assert "keypoints_frozen_at" not in c.train
    assert (c.train["keypoints_frozen_at_before"], c.train["keypoints_unfrozen_at"]) == (2, 4)
    # A later plain resume stays end to end.
    train([env_demos], out, _cfg(1, 0.0), resume=True)
    kp2, _ = _split(ck.load(out).model)
    assert _changed(kp1, kp2) == set(kp1)


def test_unfreeze_needs_a_frozen_path(tmp_path: Path, env_demos: Path) -> None:
    out = tmp_path / "e.safetensors"
    train([env_demos], out, _cfg(1, 0.0))
    with pytest.raises(ValueError, match="--unfreeze-keypoints .* needs --resume of a checkpoint"):
        train([env_demos], out, replace(_cfg(1, 0.0), unfreeze_keypoints=True), resume=True)
    with pytest.raises(ValueError, match="unfreeze_keypoints ends the two-stage schedule"):
        replace(_cfg(1, 0.5), unfreeze_keypoints=True)
    args = _parser().parse_args(["train", "--demos", "d", "--out", "o", "--unfreeze-keypoints"])
    assert args.unfreeze_keypoints
