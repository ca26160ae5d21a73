"""Calibrate the estimator for assistance and choose the trigger threshold tau from labelled rollouts.

    python -m vlaconf.runtime.assist_tau --rollouts DIR --estimator CKPT --out-estimator CKPT2 \
        --out-config supervisor.yaml (--help-rate 0.2 | --false-alarm 0.1) \
        [--calib-fraction 0.5] [--seed 0] [--base-config FILE] [--split-json FILE]

1. The rollouts (labelled, with feature columns: `--record` of a feature-tapping policy,
   or `python -m vlaconf.runtime.features`) are split by outcome (each class split by
   `--calib-fraction`, `confidence.protocols.stratified_split`); the estimator's Platt
   maps are fit on the calibration part only (`vlaconf-confidence calibrate`'s fit) and
   written to `--out-estimator`. The other episodes (their seeds) are the held-out test
   set, listed in `--split-json`.
2. Each calibration episode is replayed through the online `Estimator.update` (pooled
   features as recorded, proprio, step k = frame_index + 1, every row but the judged last
   one, which the loop never scores) and summarised by the lowest p_t the trigger could
   act on (step >= `trigger.min_step`).
3. tau (`supervisor/trigger.py`): `--help-rate R`, the largest tau that triggers on at most
   R of the calibration episodes (the paper's budgets; a fraction of episodes, as its help
   rate is); or `--false-alarm A`, the split-conformal tau bounding the rate at which a
   successful rollout triggers by A (FAIL-Detect / SAFE). The base supervisor config with
   that `trigger.tau` is written to `--out-config`, validated by loading it back, for
   `vlaconf-deploy --assist --estimator CKPT2 --supervisor-config FILE`.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import yaml

from vlaconf.confidence import checkpoint as ckpt_io
from vlaconf.confidence import dataset
from vlaconf.confidence.cli import calibrate_checkpoint
from vlaconf.confidence.episodes import Episode
from vlaconf.confidence.estimator import Estimator
from vlaconf.confidence.protocols import stratified_split
from vlaconf.confidence.tap import FeatureTap
from vlaconf.configs.loader import ConfigError
from vlaconf.supervisor.config import SupervisorConfig, load_supervisor_config
from vlaconf.supervisor.trigger import tau_conformal, tau_for_help_rate

F64 = npt.NDArray[np.float64]


def online_p(est: Estimator, episode: Episode) -> F64:
    """(T-1,) calibrated p_t the online estimator gives at rows 0..T-2 of a recorded episode
    (the judged last row is never scored online); (1,) for a one-row episode."""
    est.reset()
    n = max(1, episode.length - 1)
    out = np.empty(n)
    for t in range(n):
        tap = FeatureTap(visual=episode.visual[t], language=episode.language[t])
        p = est.update(tap, episode.proprio[t], t + 1).p_success
        if p is None:
            raise ValueError("the estimator is not calibrated (calibration.online is null)")
        out[t] = p
    return out


def episode_minima(est: Estimator, episodes: Sequence[Episode], min_step: int = 1) -> F64:
    """(N,) lowest p_t per episode over the steps the trigger may act on (0-based step >= min_step)."""
    mins = []
    for e in episodes:
        p = online_p(est, e)
        mins.append(float(p[min(min_step, len(p) - 1):].min()))
    return np.asarray(mins)


@dataclass(frozen=True, kw_only=True)
class TauChoice:
    tau: float
    rule: str  # "help_rate=R" or "false_alarm=A"
    calibration_episodes: int
    predicted_help_rate: float  # fraction of calibration episodes with min p_t < tau


def choose_tau(minima: F64, success: npt.NDArray[np.bool_], *, help_rate: float | None = None,
               false_alarm: float | None = None) -> TauChoice:
    """Exactly one rule: a target episode help rate, or a conformal false-alarm bound."""
    if (help_rate is None) == (false_alarm is None):
        raise ValueError("choose exactly one of help_rate and false_alarm")
    if help_rate is not None:
        tau, rule = tau_for_help_rate(minima.tolist(), help_rate), f"help_rate={help_rate}"
    else:
        assert false_alarm is not None
        if not success.any():
            raise ValueError("the conformal rule needs successful calibration rollouts")
        tau, rule = tau_conformal(minima[success].tolist(), false_alarm), f"false_alarm={false_alarm}"
    return TauChoice(tau=tau, rule=rule, calibration_episodes=len(minima),
                     predicted_help_rate=float(np.mean(minima < tau)))


def write_config(base: SupervisorConfig, tau: float, out: Path, note: str) -> SupervisorConfig:
    """`base` with trigger.tau = tau, as YAML at `out` (loaded back: validated like any config)."""
    data = base.model_dump(mode="json")
    data["trigger"]["tau"] = float(tau)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(f"# {note}\n" + yaml.safe_dump(data, sort_keys=False))
    return load_supervisor_config(out)


def _seeds(root: Path, rollouts: Sequence[Episode]) -> list[int | None]:
    """Seed of each labelled episode, in the order `confidence.dataset.read` returns them."""
    from vlaconf.runtime.dataset_reader import DatasetReader

    labelled = [e for e in DatasetReader(root).episodes if e.success is not None]
    if [(e.length, e.success) for e in labelled] != [(r.length, r.success) for r in rollouts]:
        raise ValueError(f"{root}: the runtime and estimator readers disagree on the episodes")
    return [e.seed for e in labelled]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m vlaconf.runtime.assist_tau", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rollouts", required=True, type=Path, help="labelled rollouts with features")
    p.add_argument("--estimator", required=True, type=Path, help="trained estimator checkpoint")
    p.add_argument("--out-estimator", required=True, type=Path, help="calibrated copy to write")
    p.add_argument("--out-config", required=True, type=Path, help="supervisor YAML to write")
    rule = p.add_mutually_exclusive_group(required=True)
    rule.add_argument("--help-rate", type=float, help="target fraction of episodes helped")
    rule.add_argument("--false-alarm", type=float,
                      help="bound on the fraction of successful rollouts that trigger")
    p.add_argument("--calib-fraction", type=float, default=0.5,
                   help="share of each outcome class used to calibrate (default 0.5: small sets)")
    p.add_argument("--seed", type=int, default=0, help="split seed")
    p.add_argument("--window", choices=("alive", "t_min"), default="alive",
                   help="steps the online map is fit on: every scored step of each episode "
                        "(alive, default: what the trigger acts on) or t <= T_min (the causal protocol)")
    p.add_argument("--base-config", default=None, help="supervisor YAML to start from")
    p.add_argument("--split-json", type=Path, default=None, help="write the split's seeds here")
    return p


def run(a: argparse.Namespace) -> dict[str, object]:
    rollouts = dataset.read(a.rollouts)
    y = np.asarray([e.success for e in rollouts], dtype=bool)
    if y.all() or not y.any():
        raise ValueError(f"{a.rollouts}: calibration needs successes and failures "
                         f"({int(y.sum())} of {len(y)} succeeded)")
    cal, test = stratified_split(y.tolist(), fraction=a.calib_fraction, seed=a.seed)
    calib = [rollouts[i] for i in cal]
    ckpt = calibrate_checkpoint(ckpt_io.load(a.estimator), calib, "max", a.window)
    ckpt_io.save(ckpt, a.out_estimator)
    base = load_supervisor_config(a.base_config)
    minima = episode_minima(Estimator(ckpt), calib, base.trigger.min_step)
    choice = choose_tau(minima, y[cal], help_rate=a.help_rate, false_alarm=a.false_alarm)
    note = (f"trigger.tau by {choice.rule} on {choice.calibration_episodes} calibration rollouts "
            f"of {a.rollouts} (estimator {a.out_estimator}); python -m vlaconf.runtime.assist_tau")
    write_config(base, choice.tau, a.out_config, note)
    all_seeds = _seeds(a.rollouts, rollouts)
    seeds = {"calibration": [all_seeds[i] for i in cal], "test": [all_seeds[i] for i in test]}
    if a.split_json is not None:
        a.split_json.write_text(json.dumps(seeds, indent=2))
    return {"tau": choice.tau, "rule": choice.rule, "calibration": len(cal), "test": len(test),
            "predicted_help_rate": choice.predicted_help_rate,
            "calibration_success": float(y[cal].mean()), "online": ckpt.calibration.online}


def main(argv: Sequence[str] | None = None) -> int:
    """Exit status 0, or 2 on bad input (the message names the file and field)."""
    args = _parser().parse_args(argv)
    try:
        out = run(args)
    except (dataset.DatasetError, ckpt_io.CheckpointError, ConfigError, ValueError,
            FileNotFoundError) as exc:
        print(f"assist_tau: error: {exc}", file=sys.stderr)
        return 2
    print(" ".join(f"{k}={v}" for k, v in out.items()))
    print(f"wrote {args.out_estimator} and {args.out_config}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
