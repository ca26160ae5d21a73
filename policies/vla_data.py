"""Training data of the built-in VLA, read straight from recorded demos (docs/dataset.md).

The LeRobot v3 layout is read with pyarrow (meta/episodes, data/ parquet) and PyAV
(videos/ mp4): `policies/` must not import `runtime/`. Frames are resized to
S x S (INTER_AREA) once at load time and kept as uint8 in memory, in one array
(S = 128: 48 KiB a frame, about 0.5 GB for 10^4 steps).

Rows from the first non-finite state or action on (the final 'hold' row of a recording
has a NaN action) are dropped. Targets: for the observation at step i, the chunk rows
k = 0..H-1 are the recorded actions at steps i + k (the last action repeated past the episode end, flagged
invalid); `vla_targets` turns them into the model's chunk targets. Recordings with an
`observation.environment_state` column (sim demos) also give the task key points.
Noise-injected demos (DART, `vlaconf-sim collect --noise`) also hold `action.expert`, the
expert's own row before the injected offset: it is the target there, while the target in
force (the chunk's base) still comes from `action`, what was actually sent. Missed-grasp
demos (`vlaconf-sim collect --miss`) hold it too, the real expert's row beside the rows of
a copy aiming beside the target (`policies/missed_grasp.py`), and are read the same way.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np
import numpy.typing as npt
import pyarrow.parquet as pq

from .motion import MAX_START_GAP

SCENE_KEY = "observation.images.scene"
ENV_KEY = "observation.environment_state"
EXPERT_KEY = "action.expert"
ENV_SIZE = 12  # vlaconf.sim.key_points.SIZE: 4 key points x (x, y, z)
F32 = npt.NDArray[np.float32]


class DemoFormatError(ValueError):
    """A demo directory the loader cannot read; the message names the file and field."""


def resize(frame: npt.NDArray[np.uint8], size: int) -> npt.NDArray[np.uint8]:
    """(H, W, 3) uint8 -> (size, size, 3) uint8 (area interpolation, aspect not kept)."""
    if frame.shape[:2] == (size, size):
        return frame
    out = cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)
    return np.asarray(out, dtype=np.uint8)


@dataclass
class DemoSet:
    """Every step of every used episode, concatenated.

    frames (N, S, S, 3) uint8; state (N, 8) f32 [rad x7, m]; action (N, 8) f32 absolute
    [rad x7, closure], the target rows (as sent; the expert's own in DART demos);
    episode_end (N,) int64: exclusive end index of the step's episode;
    instruction (N,) index into `instructions`; tasks: task name per episode;
    env (N, 12) f32 task key points [m] (NaN where a recording has none, e.g. corrections);
    robot: the datasets' robot_type (one per DemoSet); commanded (N, 7) f32: the joint
    target in force when step i was observed (`Observation.commanded_q`: the previous
    row's action), the measured joints where there was none (first step, after a hold) or
    it was more than `MAX_START_GAP` away; corrected (N,) bool: the step is from a
    `corrections` dataset (an expert intervention in an assisted rollout).
    """

    frames: npt.NDArray[np.uint8]
    state: F32
    action: F32
    episode_end: npt.NDArray[np.int64]
    instruction: npt.NDArray[np.int64]
    instructions: list[str]
    tasks: list[str]
    env: F32 | None = None
    robot: str = "fr3"
    commanded: F32 | None = None
    corrected: npt.NDArray[np.bool_] | None = None

    def __post_init__(self) -> None:
        if self.corrected is None:
            self.corrected = np.zeros(len(self.state), bool)
        if self.commanded is None:
            self.commanded = self.state[:, :7].copy()
        if self.env is None:
            self.env = np.full((len(self.state), ENV_SIZE), np.nan, np.float32)

    def __len__(self) -> int:
        return len(self.state)

    def closure_levels(self, min_share: float = 0.005) -> list[float]:
        """The gripper closures the demos command, each on at least `min_share` of the rows
        (rounded to 1e-3): (0, 1) for the cup's and the duck's experts, (0, 0.2, 1) with the
        towel's, whose hand approaches at 0.2 (fingers 60 mm apart)."""
        return _levels_of(self.action[:, 7], min_share)

    def closure_levels_by_instruction(self, min_share: float = 0.005) -> dict[str, list[float]]:
        """`closure_levels` of each instruction's rows alone, keyed by the instruction text:
        the towel's 0.2 belongs to the towel, and sent on the duck it is a half-open hand."""
        return {text: _levels_of(self.action[self.instruction == i, 7], min_share)
                for i, text in enumerate(self.instructions)}

    def step_tasks(self) -> npt.NDArray[np.str_]:
        """(N,) the task name of each step (episodes are contiguous, in `tasks` order)."""
        ends = np.unique(self.episode_end)  # one exclusive end per episode, in order
        return np.asarray(self.tasks)[np.searchsorted(ends, self.episode_end)]

    def chunk_indices(self, horizon: int) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """(N, H) step indices of each step's action chunk and (N, H) validity."""
        raw = np.arange(len(self))[:, None] + np.arange(horizon)[None, :]
        last = self.episode_end[:, None] - 1
        return np.minimum(raw, last), raw <= last


def _levels_of(col: F32, min_share: float) -> list[float]:
    values, counts = np.unique(np.round(col[np.isfinite(col)].astype(np.float64), 3),
                               return_counts=True)
    return [float(v) for v, c in zip(values, counts, strict=True)
            if c >= min_share * max(1, int(counts.sum()))]


def _col(table: Any, name: str, path: Path) -> list[Any]:
    if name not in table.column_names:
        raise DemoFormatError(f"{path}: field {name!r}: column missing")
    values: list[Any] = table.column(name).to_pylist()
    return values


def _decode(path: Path, size: int) -> npt.NDArray[np.uint8]:
    try:
        with av.open(str(path)) as container:
            frames = [resize(np.asarray(f.to_ndarray(format="rgb24"), np.uint8), size)
                      for f in container.decode(video=0)]
    except (av.FFmpegError, OSError) as exc:
        raise DemoFormatError(f"{path}: field '<file>': not a decodable video ({exc})") from exc
    return np.stack(frames) if frames else np.zeros((0, size, size, 3), np.uint8)


def _runs(flags: npt.NDArray[np.bool_], min_len: int = 2) -> list[tuple[int, int]]:
    """[start, end) of each run of True at least `min_len` long."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], flags.astype(np.int8), [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True) if b - a >= min_len]


def _read_episode(root: Path, info: dict[str, Any], index: int, length: int, camera: str,
                  image_size: int, corrections: bool
                  ) -> tuple[F32, F32, F32, F32, npt.NDArray[np.uint8], list[tuple[int, int]]]:
    """One episode's state, action, commanded joints, key points (NaN if not recorded),
    frames and the [start, end) row ranges to train on."""
    chunk, file = index // info["chunks_size"], index % info["chunks_size"]
    data_path = root / info["data_path"].format(chunk_index=chunk, file_index=file)
    video_path = root / info["video_path"].format(video_key=camera, chunk_index=chunk,
                                                  file_index=file)
    columns = ["observation.state", "action", *(["intervention"] if corrections else [])]
    have = set(pq.read_schema(data_path).names)
    for name in columns:
        if name not in have:
            raise DemoFormatError(f"{data_path}: field {name!r}: column missing")
    columns += [k for k in (ENV_KEY, EXPERT_KEY) if k in have]
    steps = pq.read_table(data_path, columns=columns)
    s = np.asarray(steps.column("observation.state").to_pylist(), np.float32)
    a = np.asarray(steps.column("action").to_pylist(), np.float32)
    e = (np.asarray(steps.column(ENV_KEY).to_pylist(), np.float32) if ENV_KEY in have
         else np.full((len(s), ENV_SIZE), np.nan, np.float32))
    f = _decode(video_path, image_size)
    if not (len(s) == len(a) == len(f) == length):
        raise DemoFormatError(f"{data_path}: field '<rows>': {len(s)} steps, "
                              f"{len(f)} frames, metadata says {length}")
    # A recording ends on a 'hold' row whose action is NaN (no command): rows from the
    # first non-finite one on are not used.
    label = (np.asarray(steps.column(EXPERT_KEY).to_pylist(), np.float32) if EXPERT_KEY in have
             else a)
    bad = ~(np.isfinite(s).all(1) & np.isfinite(a).all(1) & np.isfinite(label).all(1))
    n = int(np.argmax(bad)) if bad.any() else length
    if corrections:
        flags = np.asarray(steps.column("intervention").to_pylist(), bool)[:n]
        ranges = _runs(flags)
    else:
        ranges = [(0, n)] if n >= 2 else []
    return s, label, commanded_joints(s, a), e, f, ranges


def commanded_joints(state: F32, action: F32) -> F32:
    """(N, 8) measured states and (N, 8) sent actions (NaN = hold) -> (N, 7) the target in
    force at each observation, as `policies.motion.plan_start` picks its row 0."""
    out = state[:, :7].copy()
    prev = action[:-1, :7]
    ok = np.isfinite(prev).all(1) & (np.abs(prev - state[1:, :7]).max(1) < MAX_START_GAP)
    out[1:][ok] = prev[ok]
    return out


@dataclass(frozen=True)
class _Pick:
    """One episode chosen from the metadata, before any of it is decoded."""

    root: Path
    info: dict[str, Any]
    index: int
    length: int
    text: str
    task: str
    corrections: bool


def _pick_episodes(roots: list[Path], camera: str, corrections: tuple[Path, ...]
                   ) -> tuple[list[_Pick], set[str]]:
    """Successful (or unlabelled, uninterrupted) episodes of `roots` from their metadata
    alone, plain datasets first, and the robot types seen."""
    picks: list[_Pick] = []
    robots: set[str] = set()
    fix = {Path(c).resolve() for c in corrections}
    plain = [r for r in roots if Path(r).resolve() not in fix]
    for root in [*plain, *corrections]:
        info_path = root / "meta" / "info.json"
        if not info_path.is_file():
            raise DemoFormatError(f"{info_path}: field '<file>': missing (not a dataset?)")
        info = json.loads(info_path.read_text())
        robots.add(str(info.get("robot_type", "fr3")))
        if camera not in info.get("features", {}):
            raise DemoFormatError(f"{info_path}: field 'features.{camera}': missing")
        is_fix = Path(root).resolve() in fix
        for ep_path in sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
            table = pq.read_table(ep_path)
            rows = zip(_col(table, "episode_index", ep_path), _col(table, "length", ep_path),
                       _col(table, "instruction", ep_path), _col(table, "task_name", ep_path),
                       _col(table, "success", ep_path), _col(table, "interrupted", ep_path),
                       strict=True)
            for index, length, text, task, success, interrupted in rows:
                if (success is False and not is_fix) or interrupted or length < 2:
                    continue
                picks.append(_Pick(root, info, int(index), int(length), str(text), str(task),
                                   is_fix))
    return picks, robots


def load_demos(roots: list[Path], image_size: int, *, camera: str = SCENE_KEY,
               max_episodes: int | None = None, corrections: tuple[Path, ...] = ()) -> DemoSet:
    """Successful (or unlabelled, uninterrupted) episodes of every dataset in `roots`.

    Datasets in `corrections` (also listed in `roots` or not) are assisted rollouts
    (DAgger): from them only the runs of consecutive `intervention` rows are used, each
    as an episode of its own, whatever the episode's outcome: the expert's commands
    from states the policy itself reached.

    Memory: the frame array is allocated once, from the metadata's episode lengths, and
    each episode is decoded into its slice, so the peak is about one copy of the frames
    (S = 128: 48 KiB a step), not the two a concatenation of per-episode arrays needs.
    Rows never written (a recording's final hold row, the uncorrected rows of an
    assisted rollout) are pages never touched, so they cost no resident memory.
    """
    picks, robots = _pick_episodes(roots, camera, corrections)
    if len(robots) > 1:
        raise DemoFormatError(f"{', '.join(map(str, roots))}: field 'robot_type': datasets of "
                              f"several robots {sorted(robots)}; train one robot at a time")
    frames = np.empty((sum(p.length for p in picks), image_size, image_size, 3), np.uint8)
    states, actions, envs, commands, ends, instr, fixed = [], [], [], [], [], [], []
    instructions: list[str] = []
    tasks: list[str] = []
    total = 0
    for p in picks:
        if max_episodes is not None and len(tasks) >= max_episodes:
            break
        s, a, c, e, f, ranges = _read_episode(p.root, p.info, p.index, p.length, camera,
                                              image_size, p.corrections)
        if p.text not in instructions:
            instructions.append(p.text)
        for lo, hi in ranges:
            frames[total:total + hi - lo] = f[lo:hi]
            total += hi - lo
            states.append(s[lo:hi])
            actions.append(a[lo:hi])
            envs.append(e[lo:hi])
            commands.append(c[lo:hi])
            ends.append(np.full(hi - lo, total, np.int64))
            instr.append(np.full(hi - lo, instructions.index(p.text), np.int64))
            fixed.append(np.full(hi - lo, p.corrections))
            tasks.append(p.task)
    if not tasks:
        raise DemoFormatError(f"{', '.join(map(str, roots))}: field 'episodes': no usable "
                              "episode (successful and not interrupted)")
    return DemoSet(frames=frames[:total], state=np.concatenate(states),
                   action=np.concatenate(actions), episode_end=np.concatenate(ends),
                   instruction=np.concatenate(instr), instructions=instructions, tasks=tasks,
                   env=np.concatenate(envs), robot=robots.pop(),
                   commanded=np.concatenate(commands), corrected=np.concatenate(fixed))
