"""Built-in VLA: a per-chunk trace of one seeded episode, to see where it goes wrong.

    python bench/vla_trace.py --checkpoint CKPT --task duck_into_cooker --seed 9 [--every 1]
                              [--json OUT.jsonl]

Runs one lockstep episode of the standard suite through the real control loop (as
`bench/policy.py` does) and prints one line per inference (every `--every`-th): the control
step, the TCP [m, world], the gripper width [m] and command, the chunk's closure every 4th row,
the phase the task's scripted expert would be in from the same observation (its `phase`,
computed on a copy of the observation; the expert does not act), how far its chunk and the
expert's part over the rows the loop executes (`dev_rad` on a joint, `dev_m` between TCPs:
what `--expert-trigger` and `--expert-trigger-m` compare), and for each task key
point (`sim/key_points.py`) the TCP minus the point and the auxiliary head's error
(prediction minus truth) [m]. The last line is the task's final judged state.
`--json` also writes the rows as JSON lines.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vlaconf.policies.base import Observation, PolicyOutput
from vlaconf.policies.builtin_vla import BuiltinVLA
from vlaconf.policies.experts import build_expert
from vlaconf.policies.scripted_duck import wrap_half_turn
from vlaconf.policies.vla_checkpoint import load
from vlaconf.policies.vla_kinematics import TcpKinematics
from vlaconf.runtime.dagger import chunk_deviation
from vlaconf.sim.key_points import POINT_NAMES, environment_state


class Wrapped:
    """A bench wrapper of a `BuiltinVLA` (set `self.vla` first): metadata, tap widths and
    features are the VLA's own."""

    vla: BuiltinVLA

    @property
    def metadata(self) -> Any:
        return self.vla.metadata

    def __getattr__(self, name: str) -> Any:
        if name == "vla":  # not set yet: no recursion through __getattr__
            raise AttributeError(name)
        return getattr(self.vla, name)


class Traced(Wrapped):
    """The VLA, recording what `infer` saw, did and believed; the expert only names a phase."""

    def __init__(self, vla: BuiltinVLA, expert: Any, world: Any, points: tuple[str, ...],
                 kinematics: TcpKinematics, rows: int = 8):
        self.vla, self.expert, self.world, self.points = vla, expert, world, points
        self.kinematics, self.executed = kinematics, rows
        self.rows: list[dict[str, Any]] = []

    def reset(self, *, instruction: str, seed: int) -> None:
        self.vla.reset(instruction=instruction, seed=seed)
        self.expert.reset(instruction=instruction, seed=seed)

    def infer(self, obs: Observation) -> PolicyOutput:
        out = self.vla.infer(obs)
        self.rows.append(self._row(obs, out))
        return out

    def _row(self, obs: Observation, out: PolicyOutput) -> dict[str, Any]:
        with torch.inference_mode():
            trunk, _ = self.vla._trunk(obs)  # the pass `infer` made, again: same inputs
        norm = self.vla.ckpt.norm
        k = 3 * len(self.points)
        truth = environment_state(obs.sim_state)[:k].reshape(-1, 3).astype(np.float64)
        pred = None
        if trunk.key_points is not None and norm.env_mean is not None and norm.env_std is not None:
            raw = trunk.key_points.float().numpy()[0][:k]
            pred = (raw * norm.env_std[:k] + norm.env_mean[:k]).reshape(-1, 3).astype(np.float64)
        dev_m = dev_rad = None
        try:
            ref = self.expert.infer(obs).actions
            phase = str(getattr(self.expert, "phase", "-"))
            n = min(self.executed, len(ref))  # the rows the loop executes, as JudgedPolicy compares
            dev_rad, dev_m, _ = chunk_deviation(out.actions[:n], ref[:n], self.kinematics)
        except Exception as exc:  # an expert that cannot plan from here: name the error
            phase = f"({type(exc).__name__})"
        tcp, rot = self.world.tcp_pose()
        row: dict[str, Any] = {
            "step": obs.step, "tcp": np.round(tcp, 3).tolist(),
            "width": round(float(obs.gripper_width), 4), "command": round(float(obs.gripper_command), 2),
            "closure": np.round(out.actions[::4, 7], 2).tolist(), "phase": phase,
            "dev_rad": None if dev_rad is None else round(dev_rad, 3),
            "dev_m": None if dev_m is None else round(dev_m, 4)}
        for j, name in enumerate(self.points):
            row[f"tcp-{name}"] = np.round(tcp - truth[j], 3).tolist()
            if pred is not None:
                row[f"err-{name}"] = np.round(pred[j] - truth[j], 3).tolist()
        if "duck_rot" in obs.sim_state:
            row["yaw-duck"] = round(grasp_yaw_error(rot, obs.sim_state["duck_rot"]), 3)
        return row


def grasp_yaw_error(tcp_rot: np.ndarray, duck_rot: np.ndarray) -> float:
    """The hand's closing axis (the TCP's y, world frame) minus the duck's narrow axis (its
    body y, across the 44 mm) about world z [rad], modulo a half turn into [-pi/2, pi/2):
    what the scripted expert aligns to within 0.06 rad before it descends."""
    hand, duck = np.asarray(tcp_rot).reshape(3, 3)[:, 1], np.asarray(duck_rot).reshape(3, 3)[:, 1]
    return wrap_half_turn(float(np.arctan2(hand[1], hand[0]) - np.arctan2(duck[1], duck[0])))


def run(ckpt_path: Path, task_name: str, seed: int) -> tuple[list[dict[str, Any]], str]:
    from vlaconf.drivers.description import load_robot
    from vlaconf.runtime.config import LoopConfig
    from vlaconf.runtime.episode import EpisodeSpec
    from vlaconf.runtime.loop import ControlLoop
    from vlaconf.runtime.sim_stack import build_sim_stack
    from vlaconf.sim.task_config import load_task

    torch.set_num_threads(1)
    robot, task = load_robot("fr3"), load_task(task_name)
    cfg = LoopConfig()
    stack = build_sim_stack(robot, task, cfg, realtime=False)
    expert = build_expert(stack.world, robot.build_pinocchio(), robot.tcp_frame)
    kin = TcpKinematics(robot.build_pinocchio(), robot.tcp_frame,
                        rest=np.asarray(robot.home, np.float64))
    traced = Traced(BuiltinVLA(load(ckpt_path), threads=1), expert, stack.world,
                    POINT_NAMES.get(task.name, ()), kin, rows=cfg.execute_steps)
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras, policy=traced,
                       clock=stack.clock, env=stack.env, config=cfg)
    try:
        spec = EpisodeSpec(index=0, seed=seed, task=task.name, instruction=task.instruction_for(seed),
                           start_pose=robot.home, time_limit_s=task.time_limit_s)
        result = asyncio.run(loop.run_episode(spec))
        final = f"# success={result.success} reason={result.reason} {stack.world.status()}"
    finally:
        loop.close()
        stack.close()
    return traced.rows, final


def add_seed_args(p: argparse.ArgumentParser, default: tuple[int, int]) -> None:
    """--seeds FIRST END and --workers, for the scripts that trace a range of seeds."""
    p.add_argument("--seeds", type=int, nargs=2, default=default, metavar=("FIRST", "END"))
    p.add_argument("--workers", type=int, default=1)


def map_seeds(p: argparse.ArgumentParser, args: argparse.Namespace,
              one: Callable[[tuple[Any, ...]], tuple[Any, ...]], *extra: Any) -> list[Any]:
    """`one((checkpoint, seed, *extra))` for each seed of `--seeds` in `--workers` spawned
    processes (each result starts with its seed), sorted by seed; bad ranges are refused."""
    if not 0 <= args.seeds[0] < args.seeds[1]:
        p.error(f"--seeds must be FIRST < END, both >= 0; got {args.seeds}")
    if args.workers < 1:
        p.error(f"--workers must be at least 1, got {args.workers}")
    jobs = [(str(args.checkpoint), s, *extra) for s in range(*args.seeds)]
    with mp.get_context("spawn").Pool(args.workers) as pool:
        return sorted(pool.map(one, jobs), key=lambda t: t[0])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--task", required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--every", type=int, default=1, help="print every N-th inference")
    p.add_argument("--json", type=Path, default=None, help="also write the rows as JSON lines")
    args = p.parse_args()
    if args.every < 1:
        p.error(f"--every must be at least 1, got {args.every}")
    rows, final = run(args.checkpoint, args.task, args.seed)
    for row in rows[:: args.every]:
        print(" ".join(f"{k}={v}" for k, v in row.items()))
    print(final)
    if args.json is not None:
        args.json.write_text("".join(json.dumps(r) + "\n" for r in rows))


if __name__ == "__main__":
    main()
