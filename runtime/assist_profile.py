"""The main job's assisted default: which policy, estimator and trigger `vlaconf-deploy --task T`
runs when the command names none of them.

A task with a shipped profile (`configs/assist/<task>.yaml`) runs, by default, that
profile's policy with the VLAConf estimator in the loop, the supervisor, and the
simulated teleoperator answering alerts. The estimator checkpoint and the supervisor
config (its `trigger.tau`) sit beside the profile and were made by the commands the
profile's comments give. A task without one runs the scripted expert unassisted, as
before. The profile applies only in sim and only when the command chooses no policy and
no trigger itself (`--policy`, `--checkpoint`, `--assist`, `--estimator`,
`--trigger-script`, `--expert-trigger`, `--collect`); `--no-assist` runs the profile's
policy alone, the unassisted baseline on the same seeds.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import Field

from vlaconf.configs.loader import ConfigError, StrictModel, load_model
from vlaconf.policies.noisy_expert import ExpertNoise


class AssistProfile(StrictModel):
    """configs/assist/<task>.yaml; file names are relative to the profile's folder."""

    policy: Literal["noisy"]  # the built-in VLA joins once a checkpoint ships (docs/policy.md)
    expert_noise_rad: float = Field(ge=0.0, le=0.1)  # NoisyExpert's std; 0.1 rad is a flail
    estimator: str = Field(min_length=1)  # the calibrated VLAConf checkpoint
    supervisor: str = Field(min_length=1)  # the supervisor YAML with the calibrated tau


@dataclass(frozen=True, kw_only=True)
class ResolvedProfile:
    path: Path  # the profile YAML
    policy: str
    expert_noise_rad: float
    estimator: Path
    supervisor: Path


def profile_dir() -> Path:
    return Path(str(resources.files("vlaconf.configs").joinpath("assist")))


def shipped_profile(task: str) -> ResolvedProfile | None:
    """The task's shipped profile, its files checked to exist, or None when it has none."""
    path = profile_dir() / f"{task}.yaml"
    if not path.is_file():
        return None
    prof = load_model(AssistProfile, path)
    files = {}
    for key in ("estimator", "supervisor"):
        f = path.parent / getattr(prof, key)
        if not f.is_file():
            raise ConfigError(path, key, f"{f} does not exist")
        files[key] = f
    return ResolvedProfile(path=path, policy=prof.policy,
                           expert_noise_rad=prof.expert_noise_rad, **files)


def _chooses_itself(args: argparse.Namespace) -> bool:
    return (args.policy is not None or args.checkpoint is not None or args.assist
            or args.estimator is not None or args.trigger_script is not None
            or args.expert_trigger is not None or args.collect or args.robot != "sim")


def apply_defaults(args: argparse.Namespace) -> ResolvedProfile | None:
    """Fill `args` with the task's shipped profile where the command chose nothing itself;
    returns the profile applied (None: the plain defaults, scripted and unassisted)."""
    profile = None if _chooses_itself(args) else shipped_profile(args.task)
    if profile is None:
        if args.policy is None:
            args.policy = "scripted"
        if args.expert_noise is None:
            args.expert_noise = ExpertNoise().std_rad  # NoisyExpert's own default
        return None
    args.policy = profile.policy
    if args.expert_noise is None:
        args.expert_noise = profile.expert_noise_rad
    if not args.no_assist:
        args.assist, args.estimator = True, profile.estimator
        if args.supervisor_config is None:
            args.supervisor_config = str(profile.supervisor)
    return profile


def describe(profile: ResolvedProfile, args: argparse.Namespace) -> str:
    """One line saying what the default chose and how to choose otherwise."""
    mode = ("unassisted (--no-assist)" if args.no_assist else
            f"VLAConf estimator {profile.estimator.name}, simulated teleoperator on alerts")
    return (f"main job ({profile.path.name}): noisy scripted expert ({profile.expert_noise_rad:g} rad), "
            f"{mode}; --policy scripted for the plain expert")
