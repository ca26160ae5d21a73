"""The selective-assistance stage: fixed test seeds, eight triggers, two protocols, references.

Split: on each task's standard rollouts, the outcome-stratified calibration split of split
seed 0 (the tables' first split); the first `assist_episodes` test episodes of each task by
seed are the fixed assisted test set. Triggers are fit on the demos and the calibration
episodes (`baselines.FitData`), never on the test episodes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import numpy as np

from vlaconf.confidence import baselines
from vlaconf.confidence.episodes import Episode
from vlaconf.confidence.protocols import stratified_split
from vlaconf.sim.tasks import STANDARD_SUITE

from . import assistance as A
from . import triggers as T
from .pipeline import Study, save_json
from .store import RunLog

# (label, baseline name or None for the CFN / Random), the paper's eight triggers
TRIGGERS = (("VLAConf", None), ("Logistic Regression", "logreg"), ("Mahalanobis", "mahalanobis"),
            ("DeepSVDD", "deep-svdd"), ("Energy", "energy"), ("Random", None), ("Time", "time"),
            ("Task-Prior", "task-prior"))


def seed_of(e: Episode) -> int:
    return int(e.uid.rsplit("/", 1)[1])


def split(cfg: Any, rollouts: dict[str, list[Episode]]) -> tuple[list[Episode], list[Episode]]:
    """(calibration episodes pooled over tasks, fixed assisted test episodes)."""
    cal, test = [], []
    for eps in rollouts.values():
        c, t = stratified_split([e.success for e in eps], fraction=cfg.calib_fraction, seed=0)
        cal += [eps[i] for i in c]
        test += sorted((eps[i] for i in t), key=seed_of)[:cfg.assist_episodes]
    return cal, test


def risks(label: str, name: str | None, vlaconf: Any, demos: Sequence[Episode],
          cal: list[Episode], test: list[Episode]) -> tuple[T.Risks, T.Risks]:
    """(test risks, calibration risks) of one trigger."""
    if label == "Random":
        horizon = {e.task: min(d.length for d in demos if d.task == e.task) for e in test + cal}
        return T.random_risks(test, horizon), T.random_risks(cal, horizon)
    method = vlaconf if name is None else baselines.make([name])[0]
    method.fit(baselines.FitData(demos=demos, calibration=cal, seed=0))
    return (T.risks_from_scores([method.scores(e) for e in test]),
            T.risks_from_scores([method.scores(e) for e in cal]))


def run(study: Study, rollouts: dict[str, list[Episode]], demos: Sequence[Episode],
        vlaconf: Any) -> dict[str, Any]:
    cfg = study.cfg
    cal, test_eps = split(cfg, rollouts)
    test = A.TestSet(tasks=tuple(e.task for e in test_eps), seeds=tuple(seed_of(e) for e in test_eps),
                     success=np.asarray([e.success for e in test_eps]))
    plans: dict[tuple[str, str, float], tuple[np.ndarray, float | None]] = {}
    for label, name in TRIGGERS:
        r_test, r_cal = risks(label, name, vlaconf, demos, cal, test_eps)
        for b in cfg.budgets:
            plans[(label, "retrospective", b)] = (T.retrospective(r_test, test_eps, b), None)
            plans[(label, "online", b)] = T.online(r_test, r_cal.maxima, b)
    always = np.full(len(test_eps), A.ALWAYS_STEP, dtype=np.int64)
    log = RunLog(study.out / "assist" / "runs.jsonl")
    wanted = {w for steps, _ in plans.values() for w in A.needed(test, steps)}
    wanted |= set(A.needed(test, always))
    study.assisted("assisted rollouts", sorted(wanted), "assisted", log)
    study.assisted("expert-only", [(t, s, None) for t, s in zip(test.tasks, test.seeds, strict=True)],
                   "expert", log)

    def lookup(task: str, seed: int, step: int) -> bool:
        r = log.get(task, STANDARD_SUITE, "assisted", seed, step)
        if r is None or r.alert_step != step:  # the replay premise (rollouts.py) broke
            raise RuntimeError(f"{task} seed {seed}: help planned at step {step}, the assisted "
                               f"run alerted at {None if r is None else r.alert_step}")
        return r.success

    idx = test.resamples(cfg.bootstrap)
    no_help = A.point("No Help", "reference", None, np.zeros(len(test_eps), bool), test.success, idx)
    ys = A.outcomes(test, always, lookup)
    always_pt = A.point("Always Help", "reference", None, np.ones(len(test_eps), bool), ys, idx)
    expert = np.asarray([log.get(t, STANDARD_SUITE, "expert", s, None).success  # type: ignore[union-attr]
                         for t, s in zip(test.tasks, test.seeds, strict=True)])
    expert_pt = A.point("Expert-only", "reference", None, np.ones(len(test_eps), bool), expert, idx)
    points, paucs = [], {}
    for (label, proto, b), (steps, thr) in plans.items():
        points.append(A.point(label, proto, b, steps != T.NO_HELP, A.outcomes(test, steps, lookup),
                              idx, thr))
    for label, _ in TRIGGERS:
        for proto in A.PROTOCOLS:
            mine = [p for p in points if p.method == label and p.protocol == proto]
            paucs[f"{label}|{proto}"] = A.pauc(mine, no_help.success_rate, always_pt.success_rate,
                                               cfg.max_help)
    runs = [r for r in log.runs.values() if r.help_step is not None]
    result = {"test_episodes": len(test_eps), "per_task": {t: test.tasks.count(t) for t in set(test.tasks)},
              "calibration_episodes": len(cal), "references": [asdict(p) for p in
                                                               (no_help, always_pt, expert_pt)],
              "points": [asdict(p) for p in points], "pauc": paucs,
              "assisted_runs": len(runs),
              # the episode ended within the operator's reaction time: asked, never taken over
              "requests_without_takeover": sum(r.handoffs == 0 for r in runs),
              "max_teleop_steps": max((r.teleop_steps for r in runs), default=0),
              "max_handoffs": max((r.handoffs for r in runs), default=0)}
    save_json(study.out / "assist" / "results.json", result)
    return result
