"""The report's tables: the average column is each split seed's mean over tasks, summarised
over seeds; assistance rows list every budget and the references."""

from __future__ import annotations

from typing import Any

from vlaconf.experiment import report


def _table(values: dict[str, list[float]], success: float) -> dict[str, Any]:
    metric = {k: {"values": v} for k, v in values.items()}
    return {"success_rate": success, "n_episodes": 10,
            "methods": {"VLAConf": {"inference_us_per_step": 4.0,
                                    **{p: metric for p in ("pre", "progress50", "causal")}}}}


def test_average_column_is_the_mean_over_tasks_of_each_seed() -> None:
    keys = ("ece_w10", "brier", "nll", "failure_auroc")
    a = _table({k: [0.1, 0.3] for k in keys}, 0.8)
    b = _table({k: [0.3, 0.5] for k in keys}, 0.6)
    lines = report.calibration_tables({"a": a, "b": b})
    row = next(line for line in lines if line.startswith("| VLAConf |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    # per task: mean 0.2 and 0.4; Avg.: seeds (0.2, 0.4) -> mean 0.3, t(1 dof) half-width 1.27
    assert cells[1].startswith("0.200 ±") and cells[5].startswith("0.400 ±")
    assert cells[9] == "0.300 ± 1.271"
    assert cells[-1] == "4.0"
    assert "| success rate | 0.800 (10) | 0.600 (10) |" in lines


def test_assistance_table_lists_budgets_then_references() -> None:
    pt = {"method": "VLAConf", "protocol": "online", "help_rate": 0.1, "help_ci": [0.05, 0.15],
          "success_rate": 0.9, "success_ci": [0.85, 0.95], "threshold": 3.2}
    res = {"points": [{**pt, "budget": b} for b in (0.1, 0.2)],
           "pauc": {"VLAConf|online": 0.912},
           "references": [{"method": m, "help_rate": h, "success_rate": 0.8,
                           "success_ci": [0.7, 0.9]} for m, h in (("No Help", 0.0),
                                                                  ("Always Help", 1.0),
                                                                  ("Expert-only", 1.0))]}
    lines = report.assistance_table(res, "online")
    assert lines[2].startswith("| VLAConf | 10.0% (thr 3.2) | 10.0 | [5.0, 15.0] | 90.0")
    assert lines[2].endswith("| 0.912 |") and lines[3].startswith("|  | 20.0%")
    assert [line.split("|")[1].strip() for line in lines[4:]] == ["No Help", "Always Help",
                                                                   "Expert-only"]
    assert "| -- |" in lines[-1]
