"""`vlaconf-sim`: simulator tools.

- `collect` records scripted-expert demos;
- `serve` starts franky-sim's FR3 with the task scene for `vlaconf-deploy --robot fr3` HIL
  runs (its options: `vlaconf-sim serve --help`).

Exit status: 0 on success, 2 for bad configuration or arguments, 1 otherwise.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from vlaconf.configs.loader import ConfigError
from vlaconf.runtime.collect import CollectJob, collect


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vlaconf-sim", description="Simulator tools.")
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("serve", add_help=False,
                   help="franky-sim FR3 with the task scene on 127.0.0.1 for --robot fr3 runs")
    c = sub.add_parser("collect", help="record scripted-expert demos in the dataset format",
                       description="Run the task's scripted expert on seeded lockstep episodes "
                       "and record them (LeRobotDataset v3 layout, docs/dataset.md). Seeds "
                       "already in OUT are skipped, so an interrupted run resumes.")
    c.add_argument("--task", required=True, help="task name or task YAML path")
    c.add_argument("--episodes", type=int, required=True, help="episodes (seeds) to run")
    c.add_argument("--out", type=Path, required=True, help="dataset directory (created or appended)")
    c.add_argument("--suite", default=None, help="shifted suite (default: standard)")
    c.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    c.add_argument("--workers", type=int, default=2, help="parallel sim processes (default 2)")
    c.add_argument("--all", action="store_true",
                   help="keep every episode with its success label, not only successes")
    c.add_argument("--noise", type=float, default=0.0, metavar="RAD",
                   help="noise-injected demos (DART): send the expert's rows plus a seeded "
                   "joint offset of this std [rad] and record the expert's own rows as "
                   "action.expert, the recoveries the VLA trains on (default 0: plain demos)")
    c.add_argument("--miss", type=float, default=0.0, metavar="P",
                   help="missed-grasp demos: miss each of the task's grasps on purpose with "
                   "probability P (aim beside it, close on air, open, re-approach) and record "
                   "the real expert's rows as action.expert, the retries the VLA trains on "
                   "(duck_into_cooker, fold_towel; default 0: none)")
    c.add_argument("--robot-config", default="fr3", help="robot config name or path")
    c.add_argument("--loop-config", default="default", help="loop config name or path")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["serve"]:
        from vlaconf.sim.hil_server import main as serve

        return serve(argv[1:])
    args = parser().parse_args(argv)
    if args.episodes < 1 or args.workers < 1:
        print("error: --episodes and --workers must be at least 1", file=sys.stderr)
        return 2
    if not 0.0 <= args.noise <= 0.05:
        print(f"error: --noise must be in [0, 0.05] rad, got {args.noise}", file=sys.stderr)
        return 2
    if not 0.0 <= args.miss <= 1.0:
        print(f"error: --miss must be a probability in [0, 1], got {args.miss}", file=sys.stderr)
        return 2
    try:
        from vlaconf.policies.missed_grasp import miss_targets
        from vlaconf.sim.task_config import load_task

        task = load_task(args.task, args.suite)  # validate before any process starts
        if args.miss > 0:
            miss_targets(task.name)
        job = CollectJob(task=args.task, suite=args.suite, robot=args.robot_config,
                         loop_config=args.loop_config, noise_rad=args.noise, miss_share=args.miss)
        counts = collect(job, out=args.out, episodes=args.episodes, seed=args.seed,
                         workers=args.workers, keep_all=args.all)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # e.g. appending noisy demos to plain ones, --miss on the cup
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"collected {args.task}: ran {counts['run']}, succeeded {counts['succeeded']}, "
          f"kept {counts['kept']}, skipped (already recorded) {counts['skipped']} -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
