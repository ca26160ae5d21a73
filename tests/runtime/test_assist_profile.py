"""The main job's assisted default: a task's shipped profile fills policy, estimator and tau only
when the command chooses none itself; broken profiles are refused with the key named."""

from __future__ import annotations

from pathlib import Path

import pytest

from vlaconf.configs.loader import ConfigError
from vlaconf.policies.experts import expert_tasks
from vlaconf.runtime import assist_profile
from vlaconf.runtime.assist_profile import apply_defaults, describe, shipped_profile
from vlaconf.runtime.cli_args import check, parser
from vlaconf.runtime.features import TapDims, load_estimator
from vlaconf.sim.key_points import SIZE


def args_of(*argv: str):
    return parser().parse_args(["--task", "cup_on_table", *argv])


@pytest.fixture
def profiles(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    (tmp_path / "est.safetensors").write_bytes(b"x")
    (tmp_path / "sup.yaml").write_text("trigger: {tau: 0.3}\n")
    (tmp_path / "cup_on_table.yaml").write_text(
        "policy: noisy\nexpert_noise_rad: 0.004\nestimator: est.safetensors\nsupervisor: sup.yaml\n")
    monkeypatch.setattr(assist_profile, "profile_dir", lambda: tmp_path)
    return tmp_path


def test_a_profile_makes_the_plain_command_assisted(profiles: Path) -> None:
    args = args_of()
    prof = apply_defaults(args)
    assert prof is not None and prof.path == profiles / "cup_on_table.yaml"
    assert (args.policy, args.expert_noise, args.assist) == ("noisy", 0.004, True)
    assert args.estimator == profiles / "est.safetensors"
    assert args.supervisor_config == str(profiles / "sup.yaml")
    assert check(args) is None
    assert "simulated teleoperator" in describe(prof, args)


def test_no_assist_runs_the_profile_policy_alone(profiles: Path) -> None:
    args = args_of("--no-assist")
    prof = apply_defaults(args)
    assert prof is not None and args.policy == "noisy" and not args.assist and args.estimator is None
    assert check(args) is None and "unassisted" in describe(prof, args)


@pytest.mark.parametrize("flags", [("--policy", "scripted"), ("--assist", "--trigger-script", "3-5"),
                                   ("--collect", "--record", "x"), ("--robot", "fr3", "--robot-ip", "1.2.3.4")])
def test_a_command_that_chooses_keeps_its_choice(profiles: Path, flags: tuple[str, ...]) -> None:
    args = args_of(*flags)
    assert apply_defaults(args) is None
    assert args.estimator is None and args.policy == (flags[1] if flags[0] == "--policy" else "scripted")


def test_a_task_without_a_profile_runs_the_scripted_expert_unassisted(profiles: Path) -> None:
    args = parser().parse_args(["--task", "duck_into_cooker"])
    assert apply_defaults(args) is None
    assert (args.policy, args.assist, args.estimator) == ("scripted", False, None)
    assert args.expert_noise > 0  # NoisyExpert's default, for an explicit --policy noisy


@pytest.mark.parametrize(("text", "key"), [
    ("policy: noisy\nexpert_noise_rad: 0.004\nestimator: est.safetensors\n", "supervisor"),
    ("policy: noisy\nexpert_noise_rad: 0.5\nestimator: est.safetensors\nsupervisor: sup.yaml\n",
     "expert_noise_rad"),
    ("policy: noisy\nexpert_noise_rad: 0.004\nestimator: gone.safetensors\nsupervisor: sup.yaml\n",
     "estimator"),
])
def test_a_broken_profile_is_refused_naming_the_key(profiles: Path, text: str, key: str) -> None:
    (profiles / "cup_on_table.yaml").write_text(text)
    with pytest.raises(ConfigError) as err:
        apply_defaults(args_of())
    assert key in str(err.value) and "cup_on_table.yaml" in str(err.value)


def test_contradicting_flags_are_named() -> None:
    args = args_of("--assist", "--no-assist", "--trigger-script", "3-5")
    apply_defaults(args)
    assert "--no-assist" in (check(args) or "")
    args = args_of("--policy", "noisy", "--expert-noise", "-1")
    apply_defaults(args)
    assert "--expert-noise" in (check(args) or "")
    args = args_of("--policy", "builtin", "--checkpoint", "x.safetensors", "--noise-scale", "1.5")
    apply_defaults(args)
    assert "--noise-scale" in (check(args) or "")
    args = args_of("--collect", "--record", "runs", "--view")
    apply_defaults(args)
    assert "--view with --collect" in (check(args) or "")
    args = args_of("--collect", "--record", "runs", "--no-view")
    apply_defaults(args)
    assert check(args) is None


@pytest.mark.parametrize("task", ["fold_towel"])
def test_the_shipped_profile_fits_the_noisy_expert(task: str) -> None:
    prof = shipped_profile(task)
    assert prof is not None and prof.policy == "noisy"
    est = load_estimator(prof.estimator, TapDims(visual=SIZE, language=len(expert_tasks())))
    assert est.checkpoint.calibration.online is not None
