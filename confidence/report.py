"""Run every method through every protocol over seeds; write Table I, JSON and plots.

Outputs in REPORT_DIR: report.md (a table shaped like the paper's Table I, the
ECE binning named in the header, plus the other binnings and the causal view),
results.json (every number, per seed), reliability_<protocol>.png (seed 0).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import Progress

from .baselines import FitData, Method
from .episodes import Episode
from .metrics import reliability_png
from .protocols import (
    PROTOCOLS,
    evaluate_protocol,
    shortest_by_task,
    stratified_split,
    summarise,
)

PROTOCOL_TITLES = {
    "pre": "Pre-Execution",
    "progress50": "Online @50 % (retrospective)",
    "causal": "Online causal (t <= T_min)",
}
TABLE_METRICS = ("ece_w10", "brier", "nll", "failure_auroc")


def _score_all(method: Method, episodes: Sequence[Episode]) -> tuple[list[np.ndarray], float]:
    """Per-episode step scores and the mean scoring time per step [us]."""
    t0 = time.perf_counter()
    scores = [np.asarray(method.scores(e), dtype=np.float64) for e in episodes]
    steps = sum(e.length for e in episodes)
    return scores, (time.perf_counter() - t0) / max(steps, 1) * 1e6


def run(
    rollouts: Sequence[Episode],
    methods: Sequence[Method],
    *,
    demos: Sequence[Episode] | None,
    seeds: int = 5,
    fraction: float = 0.1,
    progress: bool = True,
) -> dict[str, Any]:
    """Every metric for every method, protocol and seed (a JSON-ready dict)."""
    t_min = shortest_by_task(rollouts)
    success = [e.success for e in rollouts]
    per: dict[str, dict[str, dict[str, list[float]]]] = {}
    timing: dict[str, float] = {}
    plots: dict[str, dict[str, tuple[list[float], list[float]]]] = {p: {} for p in PROTOCOLS}
    fixed: dict[str, list[np.ndarray]] = {}
    splits = [stratified_split(success, fraction=fraction, seed=s) for s in range(seeds)]
    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task("evaluating", total=len(methods) * seeds)
        for m in methods:
            refit = m.uses_labels or (m.needs_demos and demos is None)
            if not refit:
                m.fit(FitData(demos=demos or [], calibration=[], seed=0))
                fixed[m.name], timing[m.name] = _score_all(m, rollouts)
            per[m.name] = {p: {} for p in PROTOCOLS}
            for seed, (cal, test) in enumerate(splits):
                if refit:
                    cal_eps = [rollouts[i] for i in cal]
                    fit_demos = demos if demos is not None else [e for e in cal_eps if e.success]
                    m.fit(FitData(demos=fit_demos, calibration=cal_eps, seed=seed))
                    scores, timing[m.name] = _score_all(m, rollouts)
                else:
                    scores = fixed[m.name]
                for proto in PROTOCOLS:
                    metrics, _, p, y = evaluate_protocol(scores, rollouts, cal, test, proto, t_min)
                    for k, v in metrics.items():
                        per[m.name][proto].setdefault(k, []).append(v)
                    if seed == 0:
                        plots[proto][m.name] = (p.tolist(), y.tolist())
                bar.advance(task)
    results: dict[str, Any] = {
        "n_episodes": len(rollouts),
        "success_rate": float(np.mean(success)),
        "seeds": seeds,
        "calibration_fraction": fraction,
        "t_min": t_min,
        "binning": {"ece_w10": "10 equal-width bins", "ece_w15": "15 equal-width bins",
                    "ece_m12": "12 equal-mass bins"},
        "methods": {},
    }
    for name, protos in per.items():
        results["methods"][name] = {
            "inference_us_per_step": timing[name],
            **{p: {k: asdict(summarise(v)) for k, v in ms.items()} for p, ms in protos.items()},
        }
    results["_plots"] = plots
    return results


def _cell(summary: dict[str, Any]) -> str:
    mean, low, high = summary["mean"], summary["low"], summary["high"]
    if np.isnan(mean):
        return "n/a"
    return f"{mean:.4f} ± {(high - low) / 2:.4f}"


def markdown(results: dict[str, Any], *, notes: Sequence[str] = ()) -> str:
    """Table I (pre-execution, online @50 %, causal) and the other ECE binnings."""
    lines = [
        "# VLAConf evaluation",
        "",
        f"{results['n_episodes']} rollouts, success rate {results['success_rate']:.3f}; "
        f"{results['seeds']} outcome-stratified splits with "
        f"{results['calibration_fraction']:.0%} for calibration. Cells: mean ± half-width "
        "of the 95 % Student-t interval over seeds. ECE: 10 equal-width bins. "
        "AUROC: failure is the positive class. Time: estimator scoring per step, offline "
        "batch, µs (the VLA forward pass is not included).",
        "",
        "Online @50 % is the paper's retrospective protocol: the checkpoint is placed with "
        "the first-success step, so it knows the outcome's timing; when failures run to a "
        "timeout, even the fixed-time rule can score well there. Online causal uses only the "
        "prefix up to each task's shortest rollout and is the deploy-time view.",
        "",
    ]
    head = ["Method"]
    for proto in PROTOCOLS:
        t = PROTOCOL_TITLES[proto]
        head += [f"{t} ECE (10 eq-width)", f"{t} Brier", f"{t} NLL", f"{t} AUROC"]
    head.append("Inf. time (µs/step)")
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, res in results["methods"].items():
        cells = [name]
        for proto in PROTOCOLS:
            cells += [_cell(res[proto][k]) for k in TABLE_METRICS]
        cells.append(f"{res['inference_us_per_step']:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## ECE under the other binnings", ""]
    head2 = ["Method"] + [f"{PROTOCOL_TITLES[p]} {b}" for p in PROTOCOLS
                          for b in ("ECE (15 eq-width)", "ECE (12 eq-mass)")]
    lines += ["| " + " | ".join(head2) + " |", "|" + "---|" * len(head2)]
    for name, res in results["methods"].items():
        cells = [name] + [_cell(res[p][k]) for p in PROTOCOLS for k in ("ece_w15", "ece_m12")]
        lines.append("| " + " | ".join(cells) + " |")
    if notes:
        lines += ["", "## Notes", "", *[f"- {n}" for n in notes]]
    return "\n".join(lines) + "\n"


def write(results: dict[str, Any], out: str | Path, *, notes: Sequence[str] = ()) -> None:
    """report.md, results.json and one reliability PNG per protocol under `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plots = results.pop("_plots", {})
    results["notes"] = list(notes)
    (out / "results.json").write_text(json.dumps(results, indent=2, allow_nan=True))
    (out / "report.md").write_text(markdown(results, notes=notes))
    for proto, curves in plots.items():
        reliability_png(
            {k: (np.asarray(p), np.asarray(y)) for k, (p, y) in curves.items()},
            out / f"reliability_{proto}.png",
            title=f"{PROTOCOL_TITLES[proto]}, seed 0 test split",
        )
