"""results.md and its plots, written only from the stage outputs (no number is typed).

Tables shaped like the paper's: per task and averaged (the average of each split seed's
per-task values, then mean and 95 % Student-t half-width over seeds), one table per
protocol; shifted suites; selective assistance (operating points with task-stratified
bootstrap CIs, pAUC over 0..max_help) under the retrospective and the online protocol.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vlaconf.confidence.protocols import summarise
from vlaconf.confidence.report import PROTOCOL_TITLES

METRICS = (("ece_w10", "ECE"), ("brier", "Brier"), ("nll", "NLL"), ("failure_auroc", "AUROC"))


def _cell(values: Sequence[float]) -> str:
    s = summarise(list(values))
    return "n/a" if math.isnan(s.mean) else f"{s.mean:.3f} ± {(s.high - s.low) / 2:.3f}"


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def calibration_tables(tables: dict[str, dict[str, Any]]) -> list[str]:
    """One table per protocol: methods x (tasks + Avg.) x metrics, and the step time."""
    tasks = list(tables)
    methods = list(next(iter(tables.values()))["methods"])
    lines = [_row(["Task", *tasks]), "|---" * (len(tasks) + 1) + "|",
             _row(["success rate", *(f"{tables[t]['success_rate']:.3f} ({tables[t]['n_episodes']})"
                                     for t in tasks)]), ""]
    for proto, title in PROTOCOL_TITLES.items():
        head = ["Method"] + [f"{t} {m}" for t in [*tasks, "Avg."] for _, m in METRICS] + ["µs/step"]
        lines += [f"### {title}", "", _row(head), "|---" * len(head) + "|"]
        for name in methods:
            cells = [name]
            for t in tasks:
                cells += [_cell(tables[t]["methods"][name][proto][k]["values"]) for k, _ in METRICS]
            for k, _ in METRICS:
                per_seed = np.asarray([tables[t]["methods"][name][proto][k]["values"] for t in tasks],
                                      dtype=np.float64)
                cells.append(_cell(np.nanmean(per_seed, axis=0).tolist()))
            us = np.mean([tables[t]["methods"][name]["inference_us_per_step"] for t in tasks])
            lines.append(_row([*cells, f"{us:.1f}"]))
        lines.append("")
    return lines


def suite_tables(suites: dict[tuple[str, str], dict[str, Any]], proto: str = "causal") -> list[str]:
    """Per (task, suite): success rate, then each method's Brier and failure AUROC."""
    if not suites:
        return ["No shifted suites were run."]
    methods = list(next(iter(suites.values()))["methods"])
    out = []
    for key, label in (("brier", "Brier"), ("failure_auroc", "failure AUROC")):
        head = ["Task", "Suite", "success", *methods]
        out += [f"{PROTOCOL_TITLES[proto]}, {label} (per-suite calibration, held-out test)", "",
                _row(head), "|---" * len(head) + "|"]
        for (task, suite), res in sorted(suites.items()):
            out.append(_row([task, suite, f"{res['success_rate']:.2f} ({res['n_episodes']})",
                             *(_cell(res["methods"][m][proto][key]["values"]) for m in methods)]))
        out.append("")
    return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def assistance_table(res: dict[str, Any], proto: str) -> list[str]:
    head = ["Method", "Budget", "Actual HR (%)", "HR 95% CI", "ASR (%)", "ASR 95% CI", "pAUC 0:30"]
    lines = [_row(head), "|---" * len(head) + "|"]
    seen: set[str] = set()
    for p in res["points"]:
        if p["protocol"] != proto:
            continue
        first = p["method"] not in seen
        seen.add(p["method"])
        thr = "" if p["threshold"] is None else f" (thr {p['threshold']:.3g})"
        lines.append(_row([p["method"] if first else "", f"{_pct(p['budget'])}%{thr}",
                           _pct(p["help_rate"]), f"[{_pct(p['help_ci'][0])}, {_pct(p['help_ci'][1])}]",
                           _pct(p["success_rate"]),
                           f"[{_pct(p['success_ci'][0])}, {_pct(p['success_ci'][1])}]",
                           f"{res['pauc'][p['method'] + '|' + proto]:.3f}" if first else ""]))
    for p in res["references"]:
        hr = "--" if p["method"] == "Expert-only" else _pct(p["help_rate"])
        lines.append(_row([p["method"], "reference", hr, "", _pct(p["success_rate"]),
                           f"[{_pct(p['success_ci'][0])}, {_pct(p['success_ci'][1])}]", "--"]))
    return lines


def help_rate_plot(res: dict[str, Any], path: Path) -> None:
    """Assisted success against actual help rate, one panel per protocol, bootstrap CIs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    refs = {p["method"]: p for p in res["references"]}
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, proto in zip(axes, ("retrospective", "online"), strict=True):
        for m in dict.fromkeys(p["method"] for p in res["points"]):
            pts = sorted((p for p in res["points"] if p["method"] == m and p["protocol"] == proto),
                         key=lambda p: p["help_rate"])
            x = np.asarray([0.0] + [p["help_rate"] for p in pts]) * 100
            y = np.asarray([refs["No Help"]["success_rate"]] + [p["success_rate"] for p in pts]) * 100
            err = np.asarray([[0.0, 0.0]] + [[p["success_rate"] - p["success_ci"][0],
                                             p["success_ci"][1] - p["success_rate"]] for p in pts]).T
            ax.errorbar(x, y, yerr=err * 100, marker="o", ms=3, capsize=2, label=m)
        for name, style in (("Always Help", "--"), ("Expert-only", ":")):
            ax.axhline(refs[name]["success_rate"] * 100, ls=style, color="grey", lw=1, label=name)
        ax.set_title(f"{proto} protocol")
        ax.set_xlabel("actual help rate [%]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("assisted success rate [%]")
    axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
