"""What one run of `vlaconf-experiment` measures: tasks, counts, seeds and budgets.

One frozen pydantic model, validated once when the CLI builds it; `out/config.json` keeps
it, and a resumed run with a different config is refused (stage outputs would mix).
Seeds are fixed blocks so every stage is reproducible and no two stages share a seed:
demos from 1000, standard-suite rollouts from 100, shifted-suite rollouts from 5000.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from vlaconf.confidence.baselines import BASELINES
from vlaconf.configs.loader import StrictModel
from vlaconf.sim.tasks import STANDARD_SUITE, suite_names

TASKS = ("cup_on_table", "duck_into_cooker", "fold_towel")
DEMO_SEED, ROLLOUT_SEED, SUITE_SEED = 1000, 100, 5000

# The noisy expert's joint-offset std per task [rad] (policies/noisy_expert.py), chosen so
# the standard suite leaves failures for the estimator. Success over 20 episodes (seeds
# 100-119): cup 0.008 -> 1.00, 0.012 -> 0.85, 0.016 -> 0.30; duck 0.008 -> 1.00,
# 0.012 -> 0.40, 0.016 -> 0.00; towel (the shipped assist profile's) 0.004 -> 0.80 of 80.
DEFAULT_NOISE = {"cup_on_table": 0.012, "duck_into_cooker": 0.010, "fold_towel": 0.004}

Fraction = Annotated[float, Field(gt=0.0, lt=1.0)]


class ExperimentConfig(StrictModel):
    """Counts are per task. `assist_episodes` test episodes per task get real assisted
    rollouts (the paper: 30 per task); `bootstrap` resamples for the task-stratified CIs."""

    tasks: tuple[str, ...] = TASKS
    # noisy: the scripted expert plus joint noise, key-point features (docs/results.md);
    # builtin: the built-in VLA from `checkpoint`, its token states as features.
    policy: Literal["noisy", "builtin"] = "noisy"
    checkpoint: str | None = None  # builtin only: the VLA checkpoint file
    checkpoint_sha256: str | None = None  # its hash, so a resume with another file is refused
    noise_rad: dict[str, Annotated[float, Field(ge=0.0, le=0.05)]] = DEFAULT_NOISE
    demos: Annotated[int, Field(ge=2)] = 40
    rollouts: Annotated[int, Field(ge=4)] = 200  # the floor on the standard suite
    suites: tuple[str, ...] | None = None  # None: every shipped shifted suite
    suite_rollouts: Annotated[int, Field(ge=0)] = 40
    calib_fraction: Fraction = 0.1  # the paper's outcome-stratified 10 % calibration split
    split_seeds: Annotated[int, Field(ge=1)] = 5
    baselines: tuple[str, ...] = tuple(BASELINES)  # every baseline of the estimator
    estimator_steps: Annotated[int, Field(ge=10)] = 3000  # CFN head steps (confidence TrainConfig)
    budgets: tuple[Fraction, ...] = (0.1, 0.2, 0.3)
    assist_episodes: Annotated[int, Field(ge=2)] = 60
    bootstrap: Annotated[int, Field(ge=100)] = 10_000
    max_help: Fraction = 0.3  # pAUC over actual help rates 0..max_help

    @model_validator(mode="after")
    def _known(self) -> ExperimentConfig:
        unknown = [t for t in self.tasks if t not in TASKS]
        if unknown or not self.tasks:
            raise ValueError(f"tasks: unknown {unknown} (known: {', '.join(TASKS)})")
        missing = [t for t in self.tasks if t not in self.noise_rad]
        if missing:
            raise ValueError(f"noise_rad: no noise for {missing}")
        bad_baselines = [b for b in self.baselines if b not in BASELINES]
        if bad_baselines:
            raise ValueError(f"baselines: unknown {bad_baselines} (known: {', '.join(BASELINES)})")
        if (self.policy == "builtin") != (self.checkpoint is not None):
            raise ValueError("checkpoint: policy 'builtin' needs a checkpoint and 'noisy' "
                             f"takes none (policy {self.policy!r}, checkpoint {self.checkpoint!r})")
        for t in self.tasks:
            bad = [s for s in self.suites or () if s not in suite_names(t)]
            if bad:
                raise ValueError(f"suites: {bad} not shipped for {t} "
                                 f"(known: {', '.join(suite_names(t))})")
        return self

    def task_suites(self, task: str) -> tuple[str, ...]:
        """The shifted suites this run evaluates for `task` (never the standard one)."""
        names = self.suites if self.suites is not None else suite_names(task)
        return tuple(s for s in names if s != STANDARD_SUITE) if self.suite_rollouts else ()


def policy_fields(checkpoint: Path | None, tasks: tuple[str, ...]) -> dict[str, Any]:
    """The config's policy fields for a VLA checkpoint (None: the noisy expert); refuses a
    file that is not a VLA checkpoint or was not trained on every task of the run."""
    if checkpoint is None:
        return {"policy": "noisy"}
    from vlaconf.policies.vla_checkpoint import load

    if not checkpoint.is_file():
        raise ValueError(f"--checkpoint {checkpoint}: no such file")
    trained = set(load(checkpoint).train.get("tasks", ()))  # VLACheckpointError: a ValueError
    missing = [t for t in tasks if t not in trained]
    if missing:
        raise ValueError(f"{checkpoint}: trained on {sorted(trained)}, not on {missing}; "
                         "pass --task with the tasks it was trained on")
    digest = hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    return {"policy": "builtin", "checkpoint": str(checkpoint), "checkpoint_sha256": digest}


def quick(tasks: tuple[str, ...]) -> ExperimentConfig:
    """The CI preset: every stage, small counts (minutes on two cores, not a measurement)."""
    # The towel's cloth is the cost (about 6 s an episode against 0.5 s): one budget, and a
    # handful of episodes per stage, keep the three tasks to a few minutes.
    return ExperimentConfig(tasks=tasks, demos=4, rollouts=16, suites=("layout",),
                            suite_rollouts=8, calib_fraction=0.25, split_seeds=2,
                            estimator_steps=200, budgets=(0.2,), assist_episodes=6,
                            bootstrap=200)


def save_or_check(cfg: ExperimentConfig, out: Path) -> None:
    """Write out/config.json, or refuse to resume a run made with another config."""
    path = out / "config.json"
    now: dict[str, Any] = json.loads(cfg.model_dump_json())
    if path.is_file():
        before = json.loads(path.read_text())
        if before != now:
            diff = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
            raise ValueError(f"{path}: this output directory was made with another config "
                             f"(differs in {', '.join(diff)}); use a new --out or --fresh")
        return
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(now, indent=2) + "\n")
