"""`vlaconf-experiment`: the paper's study on the sim tasks, end to end, resumable.

    vlaconf-experiment --task all --out results/ [--quick] [--workers 2] [--publish docs/]

Stages (pipeline.py): successful expert demos -> labelled policy rollouts with features
(standard suite, then each shifted suite) -> VLAConf and VLAConf-NoStep heads -> calibration
tables (pre-execution, online @50 % retrospective, causal) over outcome-stratified splits ->
calibration across completion -> real assisted rollouts for eight triggers at three budgets
under the retrospective and the online protocol, with No Help / Always Help / Expert-only ->
out/results.md and its figures. `--publish DIR` copies them to DIR/results.md and
DIR/results_figures/. Rerunning with the same --out resumes; another config is refused.
Exit status: 0 done, 2 bad input.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from vlaconf.confidence import baselines
from vlaconf.configs.loader import ConfigError
from vlaconf.sim.tasks import STANDARD_SUITE

from . import assist_stage, temporal
from .config import TASKS, ExperimentConfig, policy_fields, quick, save_or_check
from .pipeline import Study, save_json
from .results_md import write_results

# Label-free methods only: each is fit once on the demos (the per-split refits are the tables').
TEMPORAL_METHODS = ("VLAConf", "VLAConf-NoStep", "mahalanobis", "time")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vlaconf-experiment", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", default="all", help="'all' or comma-separated task names")
    p.add_argument("--out", type=Path, required=True, help="output directory (resumable)")
    p.add_argument("--quick", action="store_true", help="small counts for CI (not a measurement)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="run the built-in VLA from this checkpoint (its token states are the "
                   "features; the expert's demos get them from its trunk). Default: the noisy "
                   "expert")
    p.add_argument("--workers", type=int, default=1, help="rollout processes (default 1)")
    p.add_argument("--rollouts", type=int, default=None, help="standard-suite rollouts per task")
    p.add_argument("--suite-rollouts", type=int, default=None, help="rollouts per shifted suite")
    p.add_argument("--assist-episodes", type=int, default=None, help="assisted test episodes per task")
    p.add_argument("--fresh", action="store_true", help="delete --out first")
    p.add_argument("--publish", type=Path, default=None, help="copy results.md and figures here")
    p.add_argument("--no-progress", action="store_true")
    return p


def _config(a: argparse.Namespace) -> ExperimentConfig:
    tasks = TASKS if a.task == "all" else tuple(t.strip() for t in a.task.split(","))
    base = quick(tasks) if a.quick else ExperimentConfig(tasks=tasks)
    over = {k: v for k, v in (("rollouts", a.rollouts), ("suite_rollouts", a.suite_rollouts),
                              ("assist_episodes", a.assist_episodes)) if v is not None}
    over.update(policy_fields(a.checkpoint, tasks))
    return ExperimentConfig(**{**base.model_dump(), **over})


def run(cfg: ExperimentConfig, out: Path, *, workers: int, progress: bool, command: str) -> Path:
    """Every stage; returns the path of results.md."""
    t0 = time.perf_counter()
    study = Study(cfg=cfg, out=out, workers=workers, progress=progress)
    demos = [e for t in cfg.tasks for e in study.demos(t)]
    rollouts = {t: study.rollouts(t, STANDARD_SUITE) for t in cfg.tasks}
    est, nostep = study.estimators(demos)
    methods = study.methods(est, nostep)
    tables = {t: study.table(t, STANDARD_SUITE, rollouts[t], methods, demos) for t in cfg.tasks}
    by_name = {m.name: m for m in methods}
    for n in TEMPORAL_METHODS:
        by_name[n].fit(baselines.FitData(demos=demos, calibration=[], seed=0))
    curves = {t: {n: temporal.curve(by_name[n], rollouts[t], seeds=cfg.split_seeds,
                                    fraction=cfg.calib_fraction) for n in TEMPORAL_METHODS}
              for t in cfg.tasks}
    save_json(out / "temporal.json", curves)
    suites = {}
    for t in cfg.tasks:
        for s in cfg.task_suites(t):
            suites[(t, s)] = study.table(t, s, study.rollouts(t, s), methods, demos)
    assist = assist_stage.run(study, rollouts, demos, by_name["VLAConf"])
    return write_results(out, cfg, tables=tables, suites=suites, curves=curves, assist=assist,
                         command=command, minutes=(time.perf_counter() - t0) / 60,
                         workers=workers)


def publish(out: Path, dest: Path) -> None:
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy2(out / "results.md", dest / "results.md")
    figs = dest / "results_figures"
    if figs.exists():
        shutil.rmtree(figs)
    shutil.copytree(out / "results_figures", figs)


def main(argv: Sequence[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    torch.set_num_threads(1)
    try:
        cfg = _config(a)
        if a.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {a.workers}")
        if a.fresh and a.out.exists():
            if not (a.out / "config.json").is_file():
                raise ValueError(f"--fresh: {a.out} is not an experiment output (no config.json); "
                                 "refusing to delete it")
            shutil.rmtree(a.out)
        save_or_check(cfg, a.out)
    except (ValueError, ConfigError) as exc:  # pydantic's ValidationError is a ValueError
        print(f"vlaconf-experiment: error: {exc}", file=sys.stderr)
        return 2
    command = "vlaconf-experiment " + " ".join(sys.argv[1:] if argv is None else argv)
    path = run(cfg, a.out, workers=a.workers, progress=not a.no_progress, command=command)
    if a.publish is not None:
        publish(a.out, a.publish)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
