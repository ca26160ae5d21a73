"""`vlaconf-deploy`'s command line: every flag, with the reason for its default."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from vlaconf.policies.noisy_expert import ExpertNoise
from vlaconf.runtime.cli_telemetry import add_arguments
from vlaconf.runtime.sim_stack import POLICIES


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vlaconf-deploy",
        description="Run a VLA policy closed-loop on a task. The MuJoCo simulation of the FR3, "
        "its camera and the task scene is the default robot.",
    )
    p.add_argument("--task", required=True,
                   help="task name (configs/tasks/<name>.yaml) or path to a task YAML")
    p.add_argument("--suite", default=None,
                   help="shifted suite of the task (configs/suites/<task>/<suite>.yaml): "
                        "camera_pose, lighting, background, robot_init, layout, sensor_noise, "
                        "unseen_colors, paraphrase (default: standard)")
    p.add_argument("--episodes", type=int, default=3, help="number of episodes (default 3)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the first episode; episode i uses seed+i (default 0)")
    p.add_argument("--robot", default="sim", choices=("sim", "fr3"),
                   help="sim: the in-process MuJoCo FR3 (default); fr3: a Franka over the libfranka "
                        "protocol at --robot-ip (a real FR3, or `vlaconf-sim serve` for HIL); "
                        "fr3 always runs on the wall clock")
    p.add_argument("--robot-ip", default=None, help="the Franka's address (with --robot fr3)")
    p.add_argument("--zenoh", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                   help="zenoh endpoint for camera frames and HIL status (with --robot fr3)")
    p.add_argument("--camera", default="zenoh", choices=("zenoh", "l515"),
                   help="with --robot fr3: scene frames over zenoh (the HIL server's, default) or "
                        "from a RealSense L515 on this machine (docs/hardware.md); with the L515 "
                        "use a loop config with max_frame_age_s 0.1")
    p.add_argument("--camera-config", type=Path, default=None, metavar="FILE",
                   help="with --camera l515: the L515 YAML (serial, modes; default: built-in)")
    p.add_argument("--no-hil", action="store_true",
                   help="with --robot fr3: a real robot, no HIL server (success is unlabelled)")
    p.add_argument("--realtime", action="store_true",
                   help="run on the wall clock (physics on its own thread) instead of lockstep")
    p.add_argument("--policy", default=None, choices=POLICIES,
                   help="policy to run (default: the task's shipped assist profile, "
                        "configs/assist/<task>.yaml, else scripted): scripted (the task's scripted "
                        "expert), noisy (the "
                        "expert with injected joint noise and a key-point feature tap, the stand-in "
                        "until the built-in VLA covers the task) or builtin (the built-in VLA; no "
                        "trained checkpoint ships yet, see docs/policy.md)")
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="with --policy builtin: the built-in VLA's checkpoint (vlaconf-policy train)")
    p.add_argument("--expert-noise", type=float, default=None, metavar="RAD",
                   help="with --policy noisy: each joint's offset std [rad] (an Ornstein-Uhlenbeck "
                        f"path, {ExpertNoise().tau_s:g} s correlation; policies/noisy_expert.py; "
                        f"default: the profile's, else {ExpertNoise().std_rad:g})")
    p.add_argument("--noise-scale", type=float, default=0.0, metavar="S",
                   help="with --policy builtin: the flow's starting noise, 0..1 (default 0, from the "
                        "origin: one chunk per observation, the better on the cup; 1 = as trained)")
    p.add_argument("--robot-config", default="fr3",
                   help="robot name (configs/robots/<name>.yaml) or path (default fr3)")
    p.add_argument("--loop-config", default="default",
                   help="loop settings: name under configs/runtime/ or path (default: default)")
    p.add_argument("--supervisor-config", default=None, metavar="FILE",
                   help="supervisor YAML: safety rules, limits and margins "
                        "(default: configs/supervisor/default.yaml)")
    p.add_argument("--assist", action="store_true",
                   help="confidence-triggered teleop handoff: when confidence falls below tau "
                        "the leader takes over for at most K chunks (docs/teleop.md); on by "
                        "default for a task with a shipped assist profile (configs/assist/)")
    p.add_argument("--no-assist", action="store_true",
                   help="run a task's assist profile's policy alone (the unassisted baseline)")
    p.add_argument("--leader", default="sim", choices=("sim", "gello", "remote"),
                   help="with --assist: the simulated teleoperator (default) or a GELLO arm")
    p.add_argument("--leader-port", default=None, help="GELLO serial port (with --leader gello)")
    p.add_argument("--gello-calibration", type=Path, default=None,
                   help="GELLO calibration YAML (with --leader gello)")
    p.add_argument("--trigger-script", default=None, metavar="WINDOWS",
                   help="with --assist and a policy without features (the scripted expert): "
                        "inject low confidence in step windows, e.g. '40-60,120-130'; recorded "
                        "as source 'schedule', never as an estimate")
    p.add_argument("--estimator", type=Path, default=None, metavar="CKPT",
                   help="with --assist and --policy builtin: the calibrated VLAConf estimator "
                        "(vlaconf-confidence train/calibrate) on the policy's features; tau is "
                        "the supervisor config's trigger.tau (docs/dataset.md, feature columns)")
    p.add_argument("--expert-trigger", type=float, default=None, metavar="RAD",
                   help="with --assist in sim: hand over when the policy's chunk deviates from "
                        "the scripted expert's by more than RAD on a joint (or disagrees on the "
                        "gripper); privileged, for DAgger rollouts (docs/policy.md), recorded as "
                        "source 'expert-agreement', never as an estimate")
    p.add_argument("--expert-trigger-m", type=float, default=None, metavar="M",
                   help="with --expert-trigger: also hand over when the two chunks' TCPs part by "
                        "more than M metres on a row (a grasp misses by 1-2 cm, which the joint "
                        "threshold does not see)")
    p.add_argument("--collect", action="store_true",
                   help="calibration rollouts: unassisted episodes, each labelled by the operator "
                        "by key at its end (y/n/u, a pedal mapped to keys works); the next one "
                        "starts only after the operator confirms the scene is reset")
    p.add_argument("--record", type=Path, default=None, metavar="DIR",
                   help="record every episode to DIR (LeRobotDataset v3 layout, docs/dataset.md)")
    p.add_argument("--ros", action="store_true",
                   help="publish joint states, the camera and supervisor/confidence diagnostics "
                        "on ROS 2 (rclpy, Fast DDS; docs/ros2.md)")
    p.add_argument("--ros-config", default="default", metavar="NAME|FILE",
                   help="with --ros: bridge settings (configs/ros/<name>.yaml or a path)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE",
                   help="also write the per-episode results and the summary as JSON")
    p.add_argument("--view", action=argparse.BooleanOptionalAction, default=None,
                   help="live terminal view of each episode: state, confidence trace, handoffs "
                        "(default: on when stdout is a terminal, off with --collect or -v)")
    p.add_argument("-v", "--verbose", action="store_true", help="log warnings and details")
    add_arguments(p)
    return p


def check(args: argparse.Namespace) -> str | None:
    """The first inconsistency between flags, as a message naming them, or None. Runs after
    the assist profile filled its defaults and before anything starts."""
    sources = [args.trigger_script, args.expert_trigger, args.estimator]
    rules: list[tuple[bool, str]] = [
        (args.episodes < 1, "--episodes must be at least 1"),
        (args.assist and sum(s is not None for s in sources) != 1,
         "--assist needs exactly one confidence source: --estimator CKPT (VLAConf on the policy's "
         "features), --trigger-script WINDOWS (scheduled low readings) or --expert-trigger RAD "
         "(sim: disagreement with the scripted expert)"),
        (args.estimator is not None and (not args.assist or args.policy not in ("builtin", "noisy")),
         "--estimator needs --assist and a policy with features (--policy builtin or noisy)"),
        (args.collect and (args.assist or args.record is None),
         "--collect runs unassisted episodes for calibration: it needs --record DIR and no --assist"),
        (args.expert_trigger is not None and not args.assist, "--expert-trigger needs --assist"),
        (args.expert_trigger_m is not None and args.expert_trigger is None,
         "--expert-trigger-m needs --expert-trigger"),
        (args.expert_trigger_m is not None and not (np.isfinite(args.expert_trigger_m)
                                                    and args.expert_trigger_m > 0),
         f"--expert-trigger-m must be > 0 metres, got {args.expert_trigger_m}"),
        (args.assist and args.leader == "gello" and (args.leader_port is None
                                                     or args.gello_calibration is None),
         "--leader gello needs --leader-port and --gello-calibration"),
        ((args.policy == "builtin") != (args.checkpoint is not None),
         "--policy builtin needs --checkpoint, and --checkpoint needs --policy builtin"),
        (not (np.isfinite(args.expert_noise) and args.expert_noise >= 0.0),
         f"--expert-noise must be finite and >= 0, got {args.expert_noise}"),
        (not 0.0 <= args.noise_scale <= 1.0, f"--noise-scale must be in [0, 1], got {args.noise_scale}"),
        ((args.robot == "fr3") != (args.robot_ip is not None),
         "--robot fr3 needs --robot-ip, and --robot-ip needs --robot fr3"),
        (args.no_assist and args.assist, "--no-assist and --assist contradict each other"),
        (bool(args.view) and args.collect,
         "--view with --collect: the labelling prompts would be drawn over"),
    ]
    return next((message for bad, message in rules if bad), None)
