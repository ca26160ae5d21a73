"""Assemble out/results.md and out/results_figures/ from the stage outputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from vlaconf.sim.tasks import STANDARD_SUITE

from . import report, temporal
from .config import DEMO_SEED, ROLLOUT_SEED, SUITE_SEED, ExperimentConfig

POLICY_NOTE = (
    "**Policy.** Every rollout here is the *noisy scripted expert* (`policies/noisy_expert.py`: "
    "the task's expert plus a seeded Ornstein-Uhlenbeck joint offset, std per task below) with "
    "its key-point feature tap: `features.visual` are the task's key points and "
    "`features.language` the task one-hot. These are privileged simulator features, not VLA "
    "token states; the built-in VLA of issue #5 has no checkpoint in the success band yet, so "
    "the study runs on the one policy with genuine failures and a feature tap. Visual shifts "
    "(lighting, background, colours, camera pose, sensor noise) do not reach these features; "
    "layout, robot start pose and paraphrase can.")


def policy_note(cfg: ExperimentConfig) -> str:
    """What the rollouts ran and what their features are."""
    if cfg.policy == "noisy":
        return POLICY_NOTE
    return (f"**Policy.** Every rollout here is the *built-in VLA* from `{cfg.checkpoint}` "
            f"(sha256 `{(cfg.checkpoint_sha256 or '')[:12]}`, `policies/builtin_vla.py`), its "
            "flow started from zero noise. `features.visual` and `features.language` are the "
            "masked means of its visual and language token states at the checkpoint's tap "
            "layer; the demos are the scripted expert acting, with the VLA's trunk run on the "
            "same observations (`policies/shadow.py`).")


def _figures(out: Path, cfg: ExperimentConfig, curves: dict[str, Any], assist: dict[str, Any]
             ) -> dict[str, str]:
    figs = out / "results_figures"
    figs.mkdir(parents=True, exist_ok=True)
    names: dict[str, str] = {}
    for t in cfg.tasks:
        for proto in ("pre", "progress50", "causal"):
            src = out / "tables" / t / STANDARD_SUITE / f"reliability_{proto}.png"
            if src.is_file():
                name = f"reliability_{t}_{proto}.png"
                shutil.copy2(src, figs / name)
                names[f"rel|{t}|{proto}"] = name
    temporal.plot(curves, figs / "calibration_across_completion.png")
    report.help_rate_plot(assist, figs / "help_rate_curves.png")
    return names


def write_results(out: Path, cfg: ExperimentConfig, *, tables: dict[str, Any],
                  suites: dict[tuple[str, str], Any], curves: dict[str, Any],
                  assist: dict[str, Any], command: str, minutes: float, workers: int) -> Path:
    rel = _figures(out, cfg, curves, assist)
    log = out / "invocations.jsonl"
    with log.open("a") as f:
        f.write(json.dumps({"command": command, "minutes": round(minutes, 2), "workers": workers})
                + "\n")
    history = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    per_task = ", ".join(f"{t} {n}" for t, n in sorted(assist["per_task"].items()))
    noise = ", ".join(f"{t} {cfg.noise_rad[t]} rad" for t in cfg.tasks)
    lines = [
        "# Results: the VLAConf study on the sim tasks",
        "",
        "Every number and figure below was written by the pipeline "
        "(`experiment/`), from this command:",
        "",
        f"    {command}",
        "",
        "Invocations on this output directory (a resumed one reruns nothing it finds on disk):",
        "",
        *(f"- `{r['command']}`: {r['minutes']:.1f} min, {r['workers']} worker(s)" for r in history),
        "",
        policy_note(cfg),
        "",
        f"- Noise: {noise}." if cfg.policy == "noisy" else "- Noise: none injected.",
        f"- Seeds: {cfg.demos} expert demos per task from seed {DEMO_SEED} (successful ones train "
        f"the heads); {cfg.rollouts} standard-suite rollouts per task from seed {ROLLOUT_SEED}; "
        f"{cfg.suite_rollouts} rollouts per shifted suite from seed {SUITE_SEED}.",
        f"- Splits: {cfg.split_seeds} outcome-stratified splits, {cfg.calib_fraction:.0%} for "
        "calibration (per task); cells are mean ± 95 % Student-t half-width over split seeds. "
        "ECE: 10 equal-width bins. AUROC: failure is the positive class. Avg.: each seed's mean "
        "over tasks. µs/step: offline batch scoring of the estimator or baseline only.",
        f"- Heads: {cfg.estimator_steps} training steps each, on the demos of all tasks.",
        "",
        "## Calibration (Table I shape)",
        "",
        *report.calibration_tables(tables),
        "Reliability diagrams (split seed 0, test part):",
        "",
        *(f"![{k}](results_figures/{v})" for k, v in rel.items()),
        "",
        "## Calibration across task completion (retrospective)",
        "",
        "![calibration across completion](results_figures/calibration_across_completion.png)",
        "",
        "## Shifted suites",
        "",
        *report.suite_tables(suites),
        "## Selective assistance with real assisted rollouts",
        "",
        f"{assist['test_episodes']} fixed test episodes ({per_task}) "
        f"from split seed 0's test part; triggers fit on the demos and its "
        f"{assist['calibration_episodes']} calibration episodes. A trigger requests one handoff; "
        "the simulated teleoperator claims after 0.5 s and drives at most 4 chunks of 8 steps "
        f"({assist['assisted_runs']} distinct assisted rollouts; at most "
        f"{assist['max_teleop_steps']} teleop steps and {assist['max_handoffs']} handoff in any; "
        f"in {assist['requests_without_takeover']} the episode ended before the operator took "
        "over, which still counts as help requested). "
        f"CIs: {cfg.bootstrap} task-stratified bootstrap resamples. pAUC over actual help rate "
        f"0..{cfg.max_help:.0%}, interpolated to Always Help past the highest point.",
        "",
        "### Retrospective coverage protocol (the paper's)",
        "",
        "Thresholds chosen on the test episodes' complete passive trajectories for exact "
        "coverages: no outcome is used, but the test trajectories are.",
        "",
        *report.assistance_table(assist, "retrospective"),
        "",
        "### Leak-free online protocol",
        "",
        "Each threshold fixed on the calibration episodes before any test rollout (the "
        "share of them it would have helped); the realised help rate is what the test "
        "episodes then did.",
        "",
        *report.assistance_table(assist, "online"),
        "",
        "![help-rate curves](results_figures/help_rate_curves.png)",
        "",
    ]
    path = out / "results.md"
    path.write_text("\n".join(lines))
    return path
