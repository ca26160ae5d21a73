"""Per-step cost of the safety filter on one target, including its swept path.

    python bench/supervisor.py --robot fr3 --steps 3000

Also plans Ruckig transitions from moving states (`transition_plan_*`).

Streams a smooth target trajectory around the home pose (every check passes: the
common case, all rules and all `swept_points` configurations evaluated) through
`SafetyFilter.check` and prints the wall-clock percentiles [µs] of one check.
One thread; run on a quiet machine, the p99 reflects other load.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from vlaconf.drivers.description import load_robot
from vlaconf.supervisor.config import load_supervisor_config
from vlaconf.supervisor.safety import SafetyFilter
from vlaconf.supervisor.transitions import TransitionPlanner


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--robot", default="fr3")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--hz", type=float, default=15.0)
    args = ap.parse_args()
    robot = load_robot(args.robot)
    cfg = load_supervisor_config().safety
    filt = SafetyFilter(robot, cfg, period_s=1 / args.hz)
    t = np.arange(args.steps) / args.hz
    # 0.1 rad sinusoids at 0.3 Hz: well inside every limit, so nothing short-circuits.
    targets = robot.home + 0.1 * np.sin(2 * np.pi * 0.3 * t[:, None] + np.arange(7))
    dq0 = np.zeros(7)
    times = np.empty(args.steps)
    actions = set()
    for k, q in enumerate(targets):
        t0 = time.perf_counter()
        res = filt.check(q, 0.5, measured_q=q, measured_dq=dq0, step=k)
        times[k] = time.perf_counter() - t0
        actions.add(res.action)
    p50, p99 = np.percentile(times[100:] * 1e6, [50, 99])
    print(f"robot={robot.name} pairs={filt.geometry.n_pairs} swept_points={cfg.swept_points} "
          f"actions={sorted(actions)}")
    print(f"safety_check_p50_us={p50:.1f}")
    print(f"safety_check_p99_us={p99:.1f}")
    bench_transitions(robot, args.steps)


def bench_transitions(robot, n: int) -> None:
    """Plan a policy -> teleop transition from a moving state to a target within 0.8 rad."""
    planner = TransitionPlanner(robot.limits, load_supervisor_config().transitions.dynamics_factor)
    rng = np.random.default_rng(0)
    lim = planner.limits
    times = np.empty(n)
    for k in range(n):
        q = robot.home + rng.uniform(-0.3, 0.3, 7)
        dq = rng.uniform(-0.5, 0.5, 7) * lim.dq_max
        target = np.clip(q + rng.uniform(-0.8, 0.8, 7), lim.q_min, lim.q_max)
        t0 = time.perf_counter()
        planner.to_target(q, dq, target, kind="policy_to_teleop")
        times[k] = time.perf_counter() - t0
    p50, p99 = np.percentile(times[100:] * 1e6, [50, 99])
    print(f"transition_plan_p50_us={p50:.1f}")
    print(f"transition_plan_p99_us={p99:.1f}")


if __name__ == "__main__":
    main()
