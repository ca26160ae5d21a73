"""`vlaconf-deploy`: run closed-loop episodes of a task (MuJoCo sim by default).

Exit status: 0 when every episode ran (whatever its outcome), 1 when the run
failed, 2 for bad configuration or arguments (before any simulation step).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol

import numpy as np
from rich.console import Console

from vlaconf.configs.loader import ConfigError
from vlaconf.drivers.base import DriverError
from vlaconf.drivers.description import RobotDescription, load_robot
from vlaconf.policies.base import Policy
from vlaconf.policies.experts import build_expert
from vlaconf.policies.noisy_expert import ExpertNoise
from vlaconf.policies.vla_checkpoint import VLACheckpointError
from vlaconf.runtime.assist import AssistHook
from vlaconf.runtime.assist_profile import apply_defaults, describe
from vlaconf.runtime.cli_args import check, parser
from vlaconf.runtime.cli_telemetry import TelemetryStack, open_telemetry, validate
from vlaconf.runtime.config import LoopConfig, load_loop_config
from vlaconf.runtime.episode import EpisodeResult, EpisodeSpec, LoopHook, StepSink
from vlaconf.runtime.loop import ControlLoop
from vlaconf.runtime.ros_env import RosUnavailableError
from vlaconf.runtime.sim_stack import (
    AssistSpec,
    SimStack,
    build_hooks,
    build_policy,
    build_sim_stack,
    sim_leader,
)
from vlaconf.runtime.sources import ConfidenceSource, EstimatorConfidence, PreparingPolicy, TappedConfidence
from vlaconf.runtime.timing import CycleStats
from vlaconf.sim.task_config import BaseTaskConfig, load_task
from vlaconf.supervisor.config import load_supervisor_config

if TYPE_CHECKING:
    from vlaconf.runtime.control_plane import ControlPlane
    from vlaconf.runtime.features import LatestTap
    from vlaconf.runtime.hw_stack import HwStack
    from vlaconf.runtime.operator import OperatorLabeller


def _episode_line(r: EpisodeResult) -> str:
    s = r.stats.summary()
    mark = {True: "[green]success[/]", False: "[red]failure[/]", None: "[yellow]unlabelled[/]"}
    return (f"episode {r.spec.index:3d} seed {r.spec.seed:5d} {mark[r.success]} "
            f"steps {r.steps:4d} sim {r.sim_duration_s:5.1f}s wall {r.wall_duration_s:5.2f}s "
            f"loop p99 {s['overhead_p99_ms']:.2f}ms starved {int(s['starved_cycles'])}"
            + _safety_text(r) + _assist_text(r)
            + ("" if r.reason in ("success", "time_limit") else f" [dim]{r.reason}[/]"))


def _assist_text(r: EpisodeResult) -> str:
    notes = r.notes.get("assist")
    if not isinstance(notes, dict):
        return ""
    return f" handoffs {notes.get('handoffs', 0)} teleop steps {notes.get('teleop_steps', 0)}"


def _safety_text(r: EpisodeResult) -> str:
    counts = r.notes.get("safety_counts")
    if not isinstance(counts, dict) or not counts:
        return " safety ok"
    return " safety " + ",".join(f"{k}={v}" for k, v in sorted(counts.items()))


def summarize(results: Sequence[EpisodeResult]) -> dict[str, float]:
    total = CycleStats()
    for r in results:
        total.add(r.stats)
    labelled = [r for r in results if r.success is not None]
    out = {
        "episodes": float(len(results)),
        "success_rate": (sum(bool(r.success) for r in labelled) / len(labelled))
        if labelled else float("nan"),
        "mean_steps": sum(r.steps for r in results) / max(1, len(results)),
        "watchdog_trips": float(sum(r.watchdog_trips for r in results)),
        "aborted": float(sum(r.reason.startswith("aborted") for r in results)),
    }
    out.update(total.summary())
    return out


def _build(args: argparse.Namespace, robot: RobotDescription, task: BaseTaskConfig,
           loop_cfg: LoopConfig) -> tuple[SimStack | HwStack, Policy]:
    """The robot side (sim in-process, or the real driver over the libfranka protocol)."""
    if args.robot == "sim":
        stack = build_sim_stack(robot, task, loop_cfg, realtime=args.realtime)
        return stack, build_policy(args.policy, stack, robot, args.checkpoint, args.noise_scale,
                                   ExpertNoise(std_rad=args.expert_noise))
    from vlaconf.runtime.hw_stack import build_hw_policy, build_hw_stack

    l515 = None
    if args.camera == "l515":
        from vlaconf.drivers.l515 import load_l515_config

        l515 = load_l515_config(args.camera_config)
    hw = build_hw_stack(robot, task, loop_cfg, robot_ip=args.robot_ip, hil=not args.no_hil,
                        zenoh_connect=[args.zenoh], camera_source=args.camera, l515=l515)
    try:
        return hw, build_hw_policy(args.policy, robot, task)
    except BaseException:
        hw.close()
        raise


def _assist(args: argparse.Namespace, stack: SimStack | HwStack, robot: RobotDescription,
            policy: Policy, control: ControlPlane | None = None) -> AssistSpec | None:
    if not args.assist:
        return None
    from vlaconf.runtime.sources import ScheduledConfidence

    source: ConfidenceSource
    if args.expert_trigger is not None:
        from vlaconf.runtime.dagger import ExpertAgreement

        source = ExpertAgreement(args.expert_trigger, threshold_m=args.expert_trigger_m)
    elif args.estimator is not None:
        from vlaconf.runtime.features import load_estimator, tap_dims
        from vlaconf.runtime.sources import EstimatorConfidence

        try:  # widths and calibration checked here, before the first step
            est = load_estimator(args.estimator, tap_dims(policy))
        except ValueError as exc:
            raise ConfigError("--estimator", "", str(exc)) from exc
        source = EstimatorConfidence(est)
    else:
        source = ScheduledConfidence.parse(args.trigger_script)
    if args.leader == "remote":
        from vlaconf.runtime.control_plane import RemoteLeader

        assert control is not None  # main() checked --telemetry
        return AssistSpec(leader=RemoteLeader(control), source=source)
    if args.leader == "gello":
        from vlaconf.teleop.gello import GelloBus, GelloCalibration, GelloLeader

        gello = GelloLeader(GelloBus(args.leader_port), GelloCalibration.load(args.gello_calibration))
        gello.start()
        return AssistSpec(leader=gello, source=source)
    if not isinstance(stack, SimStack):
        raise ConfigError("--leader", "sim", "the simulated leader needs --robot sim")
    return AssistSpec(leader=sim_leader(stack, robot), source=source)


class _Sink(StepSink, Protocol):
    def close(self) -> None: ...


def _sinks(args: argparse.Namespace, robot: RobotDescription, task: BaseTaskConfig,
           stack: SimStack | HwStack, loop_cfg: LoopConfig, assist_hook: AssistHook | None,
           tapped: TappedConfidence | None, tel: TelemetryStack | None = None,
           taps: LatestTap | None = None) -> list[_Sink]:
    """Per-step sinks: the ROS 2 bridge first (its notes then reach the recording), then the
    recorder, then zenoh telemetry. A sink that cannot start closes the ones already open."""
    sinks: list[_Sink] = []
    try:
        if args.ros:
            from vlaconf.runtime.ros_bridge import RosBridge
            from vlaconf.runtime.ros_env import load_ros_config
            from vlaconf.runtime.ros_status import StatusFeed

            feed = StatusFeed(
                state_at=None if assist_hook is None else assist_hook.state_at,
                confidence_at=None if tapped is None else tapped.reading_at,
                tau=None if assist_hook is None else assist_hook.trigger.tau,
                source=None if tapped is None else tapped.name)
            sinks.append(RosBridge(load_ros_config(args.ros_config), robot, feed))
        if args.record is not None:
            from vlaconf.runtime.collect import record_sizes
            from vlaconf.runtime.recorder import EpisodeRecorder

            sizes = record_sizes(task)
            cams = {c.name: sizes[c.name] for c in stack.cameras if c.name in sizes}
            sinks.append(EpisodeRecorder.open(
                args.record, cameras=cams, loop=loop_cfg, robot=robot.name,
                supervisor_state=None if assist_hook is None else assist_hook.state_at, taps=taps))
        if tel is not None:
            from vlaconf.runtime.telemetry import TelemetrySink

            sinks.append(TelemetrySink(tel.telemetry, supervisor=assist_hook, confidence=tapped))
    except BaseException:
        for sink in sinks:
            sink.close()
        raise
    return sinks


def _live_view(args: argparse.Namespace, console: Console, hooks: list[LoopHook],
               assist_hook: AssistHook | None, tapped: TappedConfidence | None) -> _Sink:
    from vlaconf.runtime.live_view import LiveView
    from vlaconf.supervisor.safety import SafetyFilterHook

    safety = next((h.filter for h in hooks if isinstance(h, SafetyFilterHook)), None)
    return LiveView(console, episodes=args.episodes, supervisor=assist_hook, confidence=tapped,
                    safety=safety)


def _judged(args: argparse.Namespace, stack: SimStack | HwStack, robot: RobotDescription,
            policy: Policy) -> Policy:
    """With --expert-trigger, the policy run beside the scripted expert (sim only)."""
    if args.expert_trigger is None:
        return policy
    if not isinstance(stack, SimStack):
        raise ConfigError("--expert-trigger", args.expert_trigger,
                          "the expert judge reads simulator state: needs --robot sim")
    from vlaconf.policies.vla_kinematics import TcpKinematics
    from vlaconf.runtime.dagger import JudgedPolicy

    model = robot.build_pinocchio()
    kin = (None if args.expert_trigger_m is None  # FK only where the TCP threshold reads it
           else TcpKinematics(model, robot.tcp_frame, rest=np.asarray(robot.home, np.float64)))
    return JudgedPolicy(policy, build_expert(stack.world, model, robot.tcp_frame), kinematics=kin)


async def run(args: argparse.Namespace, console: Console) -> list[EpisodeResult]:
    robot = load_robot(args.robot_config)
    task = load_task(args.task, args.suite)
    loop_cfg = load_loop_config(args.loop_config)
    stack, policy = _build(args, robot, task, loop_cfg)
    tel: TelemetryStack | None = None
    sinks: list[_Sink] = []
    try:
        policy = _judged(args, stack, robot, policy)
        if args.telemetry:
            sup = load_supervisor_config(args.supervisor_config)
            tel = open_telemetry(args, robot.name, sup.handoff.leader_stale_s)
        control = None if tel is None else tel.control
        assist = _assist(args, stack, robot, policy, control)
        if assist is not None and isinstance(assist.source, EstimatorConfidence):
            policy = PreparingPolicy(policy, assist.source)  # Estimator.prepare off the loop
        tapped = None
        if assist is not None and (args.ros or args.telemetry or args.view):
            tapped = TappedConfidence(assist.source)  # telemetry and the view read each reading
            assist = AssistSpec(leader=assist.leader, source=tapped)
        hooks = build_hooks(robot, loop_cfg, args.supervisor_config, assist)
        assist_hook = next((h for h in hooks if isinstance(h, AssistHook)), None)
        labeller = None
        if args.collect:
            from vlaconf.runtime.operator import OperatorLabeller

            labeller = OperatorLabeller()
            hooks.insert(0, labeller)  # the safety filter stays last
        if control is not None:
            from vlaconf.runtime.control_plane import ControlPlaneHook

            estop = None if assist_hook is None else assist_hook.request_estop
            hooks.insert(len(hooks) - 1, ControlPlaneHook(control, estop))
        taps = None
        if args.record is not None:
            from vlaconf.runtime.features import LatestTap, tap_dims

            dims = tap_dims(policy)
            if dims is not None:  # a feature-tapping policy: its pooled features are recorded
                taps = LatestTap(dims)
                hooks.insert(0, taps)  # passive; the safety filter stays last
        sinks = _sinks(args, robot, task, stack, loop_cfg, assist_hook, tapped, tel, taps)
        if args.view:  # last: it only reads what the others left
            sinks.append(_live_view(args, console, hooks, assist_hook, tapped))
    except BaseException:
        for part in (*sinks, *([tel] if tel else []), stack):
            part.close()
        raise
    loop = ControlLoop(arm=stack.arm, gripper=stack.gripper, cameras=stack.cameras, policy=policy,
                       clock=stack.clock, env=stack.env, config=loop_cfg, sinks=sinks,
                       hooks=hooks, record_images=args.record is not None
                       or any(getattr(sk, "publishes_images", False) for sk in sinks))
    try:
        return await _episodes(args, task, robot, loop, labeller, control, console)
    finally:
        loop.close()
        stack.close()
        for sink in sinks:
            sink.close()
        if tel is not None:
            tel.close()


async def _recovered(loop: ControlLoop, labeller: OperatorLabeller | None) -> None:
    """Before an episode: a faulted arm (a Franka after a reflex) recovers only when an
    operator present (--collect) asks for it; otherwise `DriverError` stops the run."""
    fault = getattr(loop.arm, "fault", None)
    if fault is None:
        return
    if labeller is None or not labeller.confirm_recover(fault):
        # exit 1 through main's DriverError path: the run did not finish its episodes
        raise DriverError(f"arm fault: {fault}; stopped (recovery needs an operator: --collect)")
    await loop.arm.recover()  # type: ignore[attr-defined]


async def _episodes(args: argparse.Namespace, task: BaseTaskConfig, robot: RobotDescription,
                    loop: ControlLoop, labeller: OperatorLabeller | None,
                    control: ControlPlane | None, console: Console) -> list[EpisodeResult]:
    results: list[EpisodeResult] = []
    for i in range(args.episodes):
        seed = args.seed + i
        spec = EpisodeSpec(index=i, seed=seed, task=task.name,
                           instruction=task.instruction_for(seed), start_pose=robot.home,
                           time_limit_s=task.time_limit_s)
        if labeller is not None and i > 0:
            from vlaconf.runtime.operator import OperatorStop

            try:
                labeller.confirm_reset(spec)
            except OperatorStop:
                break
        await _recovered(loop, labeller)
        if control is not None and control.arbiter.estopped_by is not None:
            console.print(f"e-stop latched by station {control.arbiter.estopped_by}: "
                          "waiting for a resume")
            await control.wait_resumed()
        result = await loop.run_episode(spec)
        results.append(result)
        console.print(_episode_line(result))
        if labeller is not None and labeller.stop_requested:
            break
    return results


def main(argv: Sequence[str] | None = None) -> int:
    args = parser().parse_args(argv)
    console = Console(highlight=False, soft_wrap=True)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.ERROR,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        profile = apply_defaults(args)
    except ConfigError as exc:  # a broken shipped profile: nothing moved
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    bad = check(args) or validate(args)
    if bad is not None:
        print(f"error: {bad}", file=sys.stderr)
        return 2
    if args.view is None:  # -v logs to stderr and would tear the frames; --collect prompts
        from vlaconf.runtime.live_view import LiveView

        args.view = LiveView.enabled_for(console) and not args.collect and not args.verbose
    if profile is not None:
        console.print(describe(profile, args))
    try:
        results = asyncio.run(run(args, console))
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)  # plain: one greppable line
        return 2
    except RosUnavailableError as exc:  # --ros without a working rclpy: nothing moved
        print(f"ros error: {exc}", file=sys.stderr)
        return 2
    except VLACheckpointError as exc:  # a bad or missing policy checkpoint: nothing moved
        print(f"checkpoint error: {exc}", file=sys.stderr)
        return 2
    except DriverError as exc:  # connection failures, a faulted arm: nothing more was sent
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted; the arm was brought to rest", file=sys.stderr)
        return 1
    summary = summarize(results)
    console.print(
        f"[bold]summary[/] task {args.task}: {len(results)} episodes, "
        f"success rate {summary['success_rate']:.2f}, mean steps {summary['mean_steps']:.0f}\n"
        f"  loop overhead p50/p99 {summary['overhead_p50_ms']:.2f}/{summary['overhead_p99_ms']:.2f} ms, "
        f"inference p50/p99 {summary['inference_p50_ms']:.1f}/{summary['inference_p99_ms']:.1f} ms, "
        f"starved cycles {int(summary['starved_cycles'])}, "
        f"watchdog trips {int(summary['watchdog_trips'])}, aborted {int(summary['aborted'])}"
    )
    if args.json is not None:
        args.json.write_text(json.dumps({"summary": summary, "episodes": [
            {"index": r.spec.index, "seed": r.spec.seed, "success": r.success,
             "first_success_step": r.first_success_step, "steps": r.steps, "reason": r.reason}
            for r in results]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
