"""Selective assistance in sim: a policy unassisted and assisted (VLAConf + simulated operator).

    python bench/assist.py --policy VLA_CKPT|noisy [--estimator EST_CKPT] [--supervisor-config SUP.yaml]
        [--tau T] (--seeds 0-9 | --split-json SPLIT.json) [--task cup_on_table]
        [--record DIR] [--plot help_rate.png] [--handoffs 1] [--noise-scale 0] [--expert-noise RAD]

`--policy` is a built-in VLA checkpoint, or `noisy`: the task's scripted expert with injected
joint noise and its key-point feature tap (policies/noisy_expert.py, `--expert-noise`).

On one fixed set of seeds, lockstep (deterministic) episodes through the real control loop:
1. unassisted: the policy alone (hooks: `LatestTap`, safety filter); each step's pooled features
   are kept and replayed through the online estimator afterwards, giving the passive p_t;
2. assisted (with `--estimator`): the same seeds in one session with `AssistHook` on
   `EstimatorConfidence` and the simulated teleoperator (the scripted expert on a leader
   arm) before the safety filter: p_t < tau alerts, the operator claims after 0.5 s and
   drives for at most K = 4 chunks of 8 steps, then hands back (supervisor config).

tau: `--tau`, else the supervisor config's `trigger.tau` (`python -m vlaconf.runtime.assist_tau`
writes one for a help-rate target or a conformal false-alarm bound). `--handoffs` caps
handoffs per episode (default 1: the paper's single handoff; the shipped config allows 2).

Prints `unassisted_success=`, `assisted_success=`, `help_rate=` (the paper's definition:
the fraction of episodes in which help was requested, i.e. the trigger fired at least once),
`help_step_fraction=` (fraction of the assisted session's steps in ALERT, ENGAGING or
TELEOP: what the session help budget counts), `handoffs=` (operator takeovers),
`handoff_episodes=`, `teleop_steps=`, `predicted_help_rate=` (from the passive p_t at
this tau), `failure_auroc_passive=` (max failure risk 1 - min p_t against the unassisted
failures) and `tau=`. `--plot` draws the passive help rate over tau with the assisted
point. Without `--estimator` only the unassisted run happens (with `--record`: rollouts
with features for calibration). Episodes run on one torch thread. The whole chain (demos ->
features -> estimator -> rollouts -> calibration and tau -> this) is `bench/assist_chain.sh`,
explained with measured numbers in docs/assist.md.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlaconf.confidence.episodes import Episode
from vlaconf.confidence.estimator import Estimator
from vlaconf.experiment.rollouts import StepTrace
from vlaconf.policies.noisy_expert import ExpertNoise
from vlaconf.runtime.assist_tau import online_p
from vlaconf.runtime.episode import EpisodeResult, EpisodeSpec
from vlaconf.runtime.features import LatestTap, load_estimator, tap_dims

HELPED = ("alert", "engaging", "teleop")


@dataclass
class Outcome:
    seed: int
    success: bool
    steps: int
    alerted: bool = False
    handoffs: int = 0
    teleop_steps: int = 0
    help_steps: int = 0
    first_alert: int | None = None


class Trace(StepTrace):
    """A step sink keeping each step's proprio and pooled features (for the passive p_t)."""

    def __init__(self, taps: LatestTap) -> None:
        super().__init__(taps)
        self.episodes: list[Episode | None] = []  # None: no step was recorded

    def end_episode(self, result: EpisodeResult) -> None:
        self.episodes.append(self.episode(f"seed{result.spec.seed}", result.spec.task,
                                          bool(result.success)))


def parse_seeds(text: str) -> list[int]:
    seeds: list[int] = []
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if m is None:
            raise SystemExit(f"--seeds {text!r}: expected e.g. '0-9' or '3,5,8'")
        lo = int(m.group(1))
        seeds += list(range(lo, int(m.group(2) or lo) + 1))
    return seeds


def session(args: argparse.Namespace, seeds: list[int], *, assisted: bool, tau: float | None,
            record: Path | None) -> tuple[list[Outcome], Trace]:
    """Run `seeds` in one control loop (one session: the help budget spans its episodes)."""
    from vlaconf.drivers.description import load_robot
    from vlaconf.policies.builtin_vla import BuiltinVLA
    from vlaconf.runtime.assist import AssistHook
    from vlaconf.runtime.collect import record_sizes
    from vlaconf.runtime.config import load_loop_config
    from vlaconf.runtime.loop import ControlLoop
    from vlaconf.runtime.recorder import EpisodeRecorder
    from vlaconf.runtime.sim_stack import build_policy, build_sim_stack, sim_leader
    from vlaconf.runtime.sources import EstimatorConfidence, PreparingPolicy
    from vlaconf.sim.task_config import load_task
    from vlaconf.supervisor.config import load_supervisor_config
    from vlaconf.supervisor.safety import SafetyFilter, SafetyFilterHook

    robot, task, loop_cfg = load_robot("fr3"), load_task(args.task), load_loop_config("default")
    stack = build_sim_stack(robot, task, loop_cfg, realtime=False)
    policy: Any
    if args.policy == "noisy":
        policy = build_policy("noisy", stack, robot, expert_noise=ExpertNoise(std_rad=args.expert_noise))
    else:
        policy = BuiltinVLA(Path(args.policy), flow_steps=10, threads=1, noise_scale=args.noise_scale)
    dims = tap_dims(policy)
    assert dims is not None
    taps = LatestTap(dims)
    cfg = load_supervisor_config(args.supervisor_config)
    trig = cfg.trigger.model_copy(update={"max_handoffs_per_episode": args.handoffs})
    cfg = cfg.model_copy(update={"trigger": trig})
    safety = SafetyFilter(robot, cfg.safety, period_s=loop_cfg.period)
    hooks: list[Any] = [taps]
    assist = None
    if assisted:
        source = EstimatorConfidence(load_estimator(args.estimator, dims))
        policy = PreparingPolicy(policy, source)  # as vlaconf-deploy: prepare off the loop
        assist = AssistHook(cfg, robot.limits, sim_leader(stack, robot), source,
                            period_s=loop_cfg.period, tau=tau, safety=safety)
        hooks.append(assist)
    hooks.append(SafetyFilterHook(safety))
    trace = Trace(taps)
    sinks: list[Any] = [trace]
    if record is not None:
        sinks.append(EpisodeRecorder.open(record, cameras=record_sizes(task), loop=loop_cfg,
                                          robot=robot.name, taps=taps,
                                          supervisor_state=None if assist is None else assist.state_at))
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras, policy=policy,
                       clock=stack.clock, env=stack.env, config=loop_cfg, hooks=hooks, sinks=sinks,
                       record_images=record is not None)
    out = []
    try:
        for i, seed in enumerate(seeds):
            spec = EpisodeSpec(index=i, seed=seed, task=task.name, instruction=task.instruction_for(seed),
                               start_pose=robot.home, time_limit_s=task.time_limit_s)
            r = asyncio.run(loop.run_episode(spec))
            o = Outcome(seed=seed, success=bool(r.success), steps=r.steps)
            notes = r.notes.get("assist")
            if isinstance(notes, dict):
                events = notes["events"]
                alerts = [e[0] for e in events if e[3] == "alert"]
                o.alerted, o.first_alert = bool(alerts), (alerts[0] if alerts else None)
                o.handoffs, o.teleop_steps = int(notes["handoffs"]), int(notes["teleop_steps"])
                o.help_steps = sum(s in HELPED for s in notes["state"])
            out.append(o)
            mode = "assisted  " if assisted else "unassisted"
            print(f"  {mode} seed {seed:5d} {'success' if o.success else 'failure'} steps {o.steps:4d}"
                  + (f" alert@{o.first_alert} handoffs {o.handoffs} teleop {o.teleop_steps}"
                     if o.alerted else ""), flush=True)
    finally:
        loop.close()
        stack.close()
        for s in sinks:
            s.close()
    return out, trace


def passive_minima(estimator: Estimator, trace: Trace, min_step: int) -> np.ndarray:
    """Lowest passive p_t per episode from `min_step` on (NaN for an episode without steps)."""
    out = []
    for e in trace.episodes:
        p = online_p(estimator, e) if e is not None else np.array([np.nan])
        out.append(float(p[min(min_step, len(p) - 1):].min()))
    return np.array(out)


def plot(path: Path, minima: np.ndarray, tau: float, realised: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = np.linspace(0.0, 1.0, 201)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.step(grid, [(minima < t).mean() for t in grid], where="post", label="passive: min p_t < tau")
    ax.plot([tau], [realised], "o", label=f"assisted run, tau={tau:.3g}")
    ax.set_xlabel("tau")
    ax.set_ylabel("help rate (fraction of episodes)")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True, help="built-in VLA checkpoint, or 'noisy' (the noisy expert)")
    p.add_argument("--expert-noise", type=float, default=ExpertNoise().std_rad,
                   help="with --policy noisy: each joint's offset std [rad]")
    p.add_argument("--estimator", type=Path, default=None, help="calibrated VLAConf checkpoint")
    p.add_argument("--supervisor-config", default=None, help="supervisor YAML (its trigger.tau)")
    p.add_argument("--tau", type=float, default=None, help="override the config's trigger.tau")
    p.add_argument("--seeds", default=None, help="e.g. 0-9 or 3,5,8")
    p.add_argument("--split-json", type=Path, default=None, help="assist_tau's split: its test seeds")
    p.add_argument("--task", default="cup_on_table")
    p.add_argument("--noise-scale", type=float, default=0.0,
                   help="the VLA flow's starting noise (default 0, from the origin; 1 = as trained)")
    p.add_argument("--handoffs", type=int, default=1, help="handoffs per episode (paper: 1)")
    p.add_argument("--record", type=Path, default=None, help="record to DIR/unassisted, DIR/assisted")
    p.add_argument("--plot", type=Path, default=None, help="help rate over tau PNG")
    args = p.parse_args()
    torch.set_num_threads(1)
    # Safety clamps of a weak policy are logged per rule and episode; the counts are in the notes.
    logging.basicConfig(level=logging.ERROR)
    if (args.seeds is None) == (args.split_json is None):
        raise SystemExit("give exactly one of --seeds and --split-json")
    seeds = parse_seeds(args.seeds) if args.seeds else json.loads(args.split_json.read_text())["test"]
    from vlaconf.supervisor.config import load_supervisor_config

    trigger = load_supervisor_config(args.supervisor_config).trigger
    tau = trigger.tau if args.tau is None else args.tau
    record: Path | None = args.record
    base, trace = session(args, seeds, assisted=False, tau=None,
                          record=None if record is None else record / "unassisted")
    unassisted = np.mean([o.success for o in base])
    print(f"episodes={len(seeds)} unassisted_success={unassisted:.3f}")
    if args.estimator is None:
        return
    helped, _ = session(args, seeds, assisted=True, tau=tau,
                        record=None if record is None else record / "assisted")
    est = load_estimator(args.estimator, trace.taps.dims)
    minima = passive_minima(est, trace, trigger.min_step)
    from vlaconf.confidence.metrics import auroc

    fail = np.array([not o.success for o in base])
    auc = auroc(1.0 - minima, fail) if 0 < fail.sum() < len(fail) else float("nan")
    help_rate = float(np.mean([o.alerted for o in helped]))
    steps = sum(o.steps for o in helped)
    print(f"tau={tau:.4g} unassisted_success={unassisted:.3f} "
          f"assisted_success={np.mean([o.success for o in helped]):.3f} help_rate={help_rate:.3f} "
          f"help_step_fraction={sum(o.help_steps for o in helped) / max(steps, 1):.4f} "
          f"handoffs={sum(o.handoffs for o in helped)} "
          f"handoff_episodes={sum(o.handoffs > 0 for o in helped)} "
          f"teleop_steps={sum(o.teleop_steps for o in helped)} "
          f"predicted_help_rate={float(np.mean(minima < tau)):.3f} failure_auroc_passive={auc:.3f}")
    if args.plot is not None:
        plot(args.plot, minima, tau, help_rate)
        print(f"wrote {args.plot}")


if __name__ == "__main__":
    main()
