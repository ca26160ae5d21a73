"""Scene layouts for the built-in VLA's localisation: one rendered frame and its key points per seed.

A demo teaches the keypoint path where things are from one scene layout per episode, so a
few hundred demos give a few hundred layouts, and the path memorises them: trained on the 80
plain duck and towel demos alone, its key-point loss fell to a fifth while its error on
held-out demos stayed at 3-5 cm (docs/policy.md). A layout costs one reset and one render
instead of an episode, so thousands are cheap; `vlaconf-policy train --layouts FILE` adds
their key-point loss to every step (`VLAModel.locate`, no actions needed).

Each sample: `SimWorld.reset(seed)` (the task's randomisation and appearance, as an episode
starts), the arm moved to a random hand-down pose over the table by Pinocchio IK (so the arm
occludes the scene as it does in a demo; the reset's `mj_forward`, no physics), the scene camera's
stream frame (`MujocoCamera.render_current`, the task's camera noise included), area-resized
to the recorded video size and then to the model input as demo frames are
(`vla_data.resize`), and the task's key points (`sim/key_points.py`, m, world frame).
With `articulated_share` p, a seeded share p of the layouts also gets the task's
`layout_variant` (`SimWorld.vary_layout`): the duck's lid at a uniform angle, where a reset
always closes it, so the path sees the open-lid scenes of the task's second half in
thousands of layouts rather than the demos' few hundred (it placed the duck 1.1 cm off with
the lid closed and 1.7 cm, 5.6 cm at the 90th percentile, with it open: docs/policy_runs.md).
Not reproduced: the video codec's artefacts on recorded demo frames; states only physics
makes (a lifted towel, a held duck).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from rich.progress import Progress

from vlaconf.sim.key_points import POINT_NAMES, SIZE, environment_state

# Where the random TCP goes [m] (world frame): the tasks' reach, from just above the table
# to above the objects, as the demos' arm poses span it.
TCP_LOW = np.array([0.30, -0.32, 0.05])
TCP_HIGH = np.array([0.72, 0.32, 0.45])
YAW_RANGE = 0.9  # [rad] hand yaw about world z either side of home's
_POSE_SALT = 0x1A70  # the pose stream is seeded apart from the task's own randomisation
_VARIANT_SALT = 0x1A71  # so is the articulated variant: share 0 renders what it did before
_NEAR_SALT = 0x1A72  # and the hover near a key point: share 0 renders what it did before
# The hover [m]: the TCP within this xy radius of a key point, this far above it. A grasp's
# approach ends 10 cm above its point (the experts' approach_height) and the built-in
# VLA's missed duck grasps closed 3-24 cm off it, most within 10 (bench/duck_grasp.py),
# where its estimate of the duck ran 3-5 cm off against 1-1.5 cm with the hand away
# (docs/policy_runs.md, "The duck's grasp").
NEAR_RADIUS = 0.09
NEAR_HEIGHT = (0.02, 0.15)


class LayoutsError(ValueError):
    """A layouts file that is missing, not one, or of the wrong shape."""


@dataclass(frozen=True)
class Layouts:
    """frames (N, S, S, 3) uint8 at the model input size; env (N, 12) float32 key points [m],
    NaN-padded (`sim/key_points.py`); tasks (N,) task names; seeds (N,) the reset seeds."""

    frames: npt.NDArray[np.uint8]
    env: npt.NDArray[np.float32]
    tasks: npt.NDArray[np.str_]
    seeds: npt.NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.frames)

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as f:  # np.savez would append .npz to a name without it
            np.savez_compressed(f, frames=self.frames, env=self.env, tasks=self.tasks,
                                seeds=self.seeds)

    @classmethod
    def load(cls, path: Path) -> Layouts:
        if not path.is_file():
            raise LayoutsError(f"{path}: no such layouts file")
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise LayoutsError(f"{path}: not a layouts file ({exc})") from exc
        with z:
            missing = {"frames", "env", "tasks", "seeds"} - set(z.files)
            if missing:
                raise LayoutsError(f"{path}: not a layouts file (missing {sorted(missing)})")
            frames, env, tasks, seeds = z["frames"], z["env"], z["tasks"], z["seeds"]
        if frames.ndim != 4 or frames.shape[3] != 3 or frames.dtype != np.uint8:
            raise LayoutsError(f"{path}: field 'frames': want (N, S, S, 3) uint8, got "
                               f"{frames.shape} {frames.dtype}")
        n = len(frames)
        if env.shape != (n, SIZE) or tasks.shape != (n,) or seeds.shape != (n,):
            raise LayoutsError(f"{path}: fields 'env', 'tasks', 'seeds': want {n} rows (env "
                               f"{SIZE} wide), got {env.shape}, {tasks.shape}, {seeds.shape}")
        return cls(frames=frames, env=env.astype(np.float32), tasks=tasks.astype(np.str_),
                   seeds=seeds.astype(np.int64))

    @classmethod
    def concat(cls, parts: Sequence[Layouts]) -> Layouts:
        if not parts:
            raise LayoutsError("no layouts to join")
        sizes = {p.frames.shape[1:] for p in parts}
        if len(sizes) > 1:
            raise LayoutsError(f"layouts of different frame sizes: {sorted(sizes)}")
        return cls(frames=np.concatenate([p.frames for p in parts]),
                   env=np.concatenate([p.env for p in parts]),
                   tasks=np.concatenate([p.tasks for p in parts]),
                   seeds=np.concatenate([p.seeds for p in parts]))


def _near(points: npt.NDArray[np.float32], which: Sequence[int],
          rng: np.random.Generator) -> npt.NDArray[np.float64]:
    """A TCP position [m] hovering near one of `points` ((SIZE,) key points) chosen among
    the indices `which`: uniform in a disc of NEAR_RADIUS about it, NEAR_HEIGHT above it."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    p = pts[which[int(rng.integers(len(which)))]]
    r, a = NEAR_RADIUS * np.sqrt(rng.random()), rng.uniform(-np.pi, np.pi)
    offset = np.array([r * np.cos(a), r * np.sin(a), rng.uniform(*NEAR_HEIGHT)])
    return np.asarray(p + offset, np.float64)


def _random_pose(ik: object, rest: npt.NDArray[np.float64], down: npt.NDArray[np.float64],
                 rng: np.random.Generator,
                 pos: npt.NDArray[np.float64] | None = None) -> npt.NDArray[np.float64]:
    """Joints [rad] for a hand-down TCP at `pos` (default: random over the table) with a
    random yaw; `rest` where IK fails."""
    from vlaconf.policies.ik import IKError, PoseIK

    assert isinstance(ik, PoseIK)
    pos = rng.uniform(TCP_LOW, TCP_HIGH) if pos is None else pos
    yaw = rng.uniform(-YAW_RANGE, YAW_RANGE)
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ down
    try:
        return np.asarray(ik.solve(rest, pos, rot), np.float64)
    except IKError:
        return rest


def render_layouts(task_name: str, seeds: Sequence[int], size: int, *,
                   articulated_share: float = 0.0, near_share: float = 0.0,
                   near_points: Sequence[str] = (), progress: bool = True) -> Layouts:
    """One frame (`size` px square) and the key points of each seed's layout of `task_name`
    (about 0.15 s a layout on one core here); a seeded `articulated_share` of them in the
    task's `layout_variant`, and a seeded `near_share` with the hand hovering near one of the
    task's key points (`_near`; among `near_points`, default all of them) instead of anywhere
    over the table (the same seeds and shares draw the same layouts)."""
    for name, share in (("articulated", articulated_share), ("near", near_share)):
        if not 0.0 <= share <= 1.0:
            raise LayoutsError(f"{name} share must be in [0, 1], got {share}")
    from vlaconf.drivers.description import load_robot
    from vlaconf.drivers.mujoco_camera import MujocoCamera
    from vlaconf.policies.ik import PoseIK
    from vlaconf.policies.vla_data import resize
    from vlaconf.sim.scene import SCENE_CAMERA
    from vlaconf.sim.task_config import load_task
    from vlaconf.sim.world import SimWorld

    robot, task = load_robot("fr3"), load_task(task_name)
    names = POINT_NAMES.get(task.name, ())
    unknown = sorted(set(near_points) - set(names))
    if unknown:
        raise LayoutsError(f"near points {unknown} are not key points of {task.name} "
                           f"(it has {list(names)})")
    which = [names.index(n) for n in near_points] or list(range(len(names)))
    scene = task.cameras.scene
    if not scene.enabled:
        raise LayoutsError(f"task {task.name!r} has no scene camera to render layouts with")
    world = SimWorld(robot.sim_asset(), task)
    cam = MujocoCamera.from_config(world, SCENE_CAMERA, scene, realtime=False)
    ik = PoseIK(robot.build_pinocchio(), robot.tcp_frame, rest=robot.home)
    down = ik.fk(robot.home)[1]
    record = (scene.render_width, scene.render_height)  # what collect records (record_sizes)
    frames = np.empty((len(seeds), size, size, 3), np.uint8)
    env = np.empty((len(seeds), SIZE), np.float32)
    try:
        with Progress(disable=not progress) as bar:
            job = bar.add_task(f"layouts {task.name}", total=len(seeds))
            for i, seed in enumerate(seeds):
                q = _pose(world, ik, robot.home, down, int(seed), near_share, which)
                world.reset(int(seed), start_pose=q)  # the layout an episode of this seed has
                variant = np.random.default_rng([int(seed), _VARIANT_SALT])
                if variant.random() < articulated_share:
                    world.vary_layout(variant)
                rgb = cam.render_current().rgb
                small = np.asarray(cv2.resize(rgb, record, interpolation=cv2.INTER_AREA), np.uint8)
                frames[i] = resize(small, size)
                env[i] = environment_state(world.privileged_state())
                bar.advance(job)
    finally:
        cam.stop()
    return Layouts(frames=frames, env=env, tasks=np.full(len(seeds), task.name),
                   seeds=np.asarray(seeds, np.int64))


def _pose(world: Any, ik: object, rest: npt.NDArray[np.float64], down: npt.NDArray[np.float64],
          seed: int, near_share: float, which: Sequence[int]) -> npt.NDArray[np.float64]:
    """The arm's joints for `seed`'s layout: near a key point on a seeded `near_share` (read
    from a first reset of the same seed: the reset's layout does not depend on the arm)."""
    rng = np.random.default_rng([seed, _POSE_SALT])
    near = np.random.default_rng([seed, _NEAR_SALT])
    if near.random() >= near_share:
        return _random_pose(ik, rest, down, rng)
    world.reset(seed)
    points = environment_state(world.privileged_state())
    return _random_pose(ik, rest, down, rng, _near(points, which, near))


class LayoutBatcher:
    """Random batches of layout frames and their normalised key points for `VLAModel.locate`:
    image (B, 3, S, S) float in [0, 1], env (B, 3 * aux_points) with NaN where absent."""

    def __init__(self, layouts: Layouts, env_normed: npt.NDArray[np.float32], *, input_size: int):
        if layouts.frames.shape[1:3] != (input_size, input_size):
            raise LayoutsError(f"layout frames are {layouts.frames.shape[1]} px, the model takes "
                               f"{input_size} px (render them with --size {input_size})")
        if len(env_normed) != len(layouts):
            raise LayoutsError(f"{len(env_normed)} key-point rows for {len(layouts)} layouts")
        self.frames = layouts.frames
        self.env = env_normed

    def batch(self, rng: np.random.Generator, n: int) -> tuple[Any, Any]:
        import torch

        from vlaconf.policies.vla_targets import image_tensor

        idx = rng.integers(0, len(self.frames), size=n)
        return image_tensor(self.frames[idx]), torch.from_numpy(self.env[idx])
