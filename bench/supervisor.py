"""Per-step cost of the safety filter on one target, including its swept path.

    python bench/supervisor.py --robot fr3 --steps 3000
    python bench/supervisor.py --baseline 44c3eb8   # also the supervisor as of that commit

Also plans Ruckig transitions from moving states (`transition_plan_*`).

Streams a smooth target trajectory around the home pose (every check passes: the
common case, all rules and all `swept_points` configurations evaluated) through
`SafetyFilter.check` and prints the wall-clock percentiles [µs] of one check.
Pinned to one core, one thread; run on a quiet machine, the p99 reflects other load.

With --baseline REV, the supervisor's collision modules (`path_bounds.py`, `cover.py`,
`swept_path.py`, `collision.py`: those REV has), `safety.py` and `transitions.py` are also
loaded as they were at git revision REV and timed on the same inputs, in blocks
interleaved with the current code, and baseline_* figures and current / baseline ratios
are printed.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from revision import ROOT, load_revision

from vlaconf.drivers.description import load_robot
from vlaconf.supervisor.config import load_supervisor_config
from vlaconf.supervisor.safety import SafetyFilter
from vlaconf.supervisor.transitions import TransitionPlanner

BLOCK = 250  # calls per interleaved block with --baseline
# In import order; a revision may predate some of them (then the current one is used).
SUPERVISOR = ["path_bounds", "cover", "swept_path", "collision", "safety", "transitions"]


def baseline_modules(rev: str) -> dict[str, Any]:
    """The supervisor's modules as they were at `rev` (those it has), by module name."""
    found = []
    for name in SUPERVISOR:
        path = f"supervisor/{name}.py"
        there = subprocess.run(["git", "cat-file", "-e", f"{rev}:{path}"], cwd=ROOT, capture_output=True)
        if there.returncode == 0:
            found.append((f"vlaconf.supervisor.{name}", path))
    return load_revision(rev, found)


def interleaved(calls: list[Callable[[int], object]], n: int) -> list[np.ndarray]:
    """Seconds per call of each `call(k)` for k < n, in blocks of BLOCK calls taking turns."""
    times = [np.empty(n) for _ in calls]
    for start in range(0, n, BLOCK):
        for call, t in zip(calls, times, strict=True):
            for k in range(start, min(start + BLOCK, n)):
                t0 = time.perf_counter()
                call(k)
                t[k] = time.perf_counter() - t0
    return times


def report(name: str, times: list[np.ndarray], baseline: str | None) -> None:
    labels = [name] + ([f"baseline_{baseline}_{name}"] if baseline else [])
    pct = [np.percentile(t[100:] * 1e6, [50, 99]) for t in times]
    for label, (p50, p99) in zip(labels, pct, strict=True):
        print(f"{label}_p50_us={p50:.1f}")
        print(f"{label}_p99_us={p99:.1f}")
    if baseline:
        print(f"{name}_ratio_p50_current_over_baseline={pct[0][0] / pct[1][0]:.3f}")
        print(f"{name}_ratio_p99_current_over_baseline={pct[0][1] / pct[1][1]:.3f}")


def bench_safety(robot: Any, filters: list[Any], steps: int, hz: float, amplitude: float,
                 freq: float) -> list[np.ndarray]:
    t = np.arange(steps) / hz
    # By default 0.1 rad sinusoids at 0.3 Hz: well inside every limit, so nothing short-circuits.
    targets = robot.home + amplitude * np.sin(2 * np.pi * freq * t[:, None] + np.arange(7))
    dq0 = np.zeros(7)
    actions: set[str] = set()

    def call(f: Any) -> Callable[[int], object]:
        def one(k: int) -> None:
            actions.add(f.check(targets[k], 0.5, measured_q=targets[k], measured_dq=dq0, step=k).action)
        return one

    times = interleaved([call(f) for f in filters], steps)
    print(f"robot={robot.name} pairs={filters[0].geometry.n_pairs} "
          f"swept_points={filters[0].config.swept_points} actions={sorted(actions)}")
    return times


def bench_transitions(robot: Any, planners: list[Any], n: int) -> list[np.ndarray]:
    """Plan a policy -> teleop transition from a moving state to a target within 0.8 rad."""
    rng = np.random.default_rng(0)
    lim = planners[0].limits
    q = robot.home + rng.uniform(-0.3, 0.3, (n, 7))
    dq = rng.uniform(-0.5, 0.5, (n, 7)) * lim.dq_max
    target = np.clip(q + rng.uniform(-0.8, 0.8, (n, 7)), lim.q_min, lim.q_max)

    def call(p: Any) -> Callable[[int], object]:
        return lambda k: p.to_target(q[k], dq[k], target[k], kind="policy_to_teleop")

    return interleaved([call(p) for p in planners], n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="fr3")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--hz", type=float, default=15.0)
    ap.add_argument("--baseline", metavar="REV", help="also time the supervisor as of git revision REV")
    ap.add_argument("--amplitude", type=float, default=0.1, help="[rad] of the target sinusoids")
    ap.add_argument("--freq", type=float, default=0.3, help="[Hz] of the target sinusoids (faster: more motion "
                    "per step, so more link pairs need a fresh look)")
    args = ap.parse_args()
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[-1]})
    robot = load_robot(args.robot)
    sup = load_supervisor_config()
    filters: list[Any] = [SafetyFilter(robot, sup.safety, period_s=1 / args.hz)]
    planners: list[Any] = [TransitionPlanner(robot.limits, sup.transitions.dynamics_factor)]
    if args.baseline:
        old = baseline_modules(args.baseline)
        filters.append(old["vlaconf.supervisor.safety"].SafetyFilter(robot, sup.safety, period_s=1 / args.hz))
        planners.append(old["vlaconf.supervisor.transitions"].TransitionPlanner(
            robot.limits, sup.transitions.dynamics_factor))
    print(f"load_average_1min={os.getloadavg()[0]:.2f} cores={os.cpu_count()}")
    times = bench_safety(robot, filters, args.steps, args.hz, args.amplitude, args.freq)
    report("safety_check", times, args.baseline)
    report("transition_plan", bench_transitions(robot, planners, args.steps), args.baseline)


if __name__ == "__main__":
    main()
