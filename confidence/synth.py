"""Synthetic episodes with known ground truth, for tests and for trying the CLI.

Each task follows a smooth path through feature space indexed by progress phi in
[0, 1]: visual features are a random mix of cosines of phi, the language vector
is fixed per task, proprio has 7 "joints" on their own path and a gripper that is
open (1) before phi = 0.5 and closed (0) after. A success runs until phi = 1.
Failures run to the timeout and come in three kinds:
- stall (phase-dependent): progress freezes at phi0 < 0.5, so every frame looks
  like a healthy early frame; only its step says it is late (open gripper late);
- drift (off-support): after phi0 the features move away from the path;
- start (off-support from the first frame, visible pre-execution): the episode
  starts far from the demonstrated variants and never completes (phi <= 0.9).
Knobs: support density (episodes, variant spread, noise), the failure rate and
the stall share, and the task mix.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .episodes import Episode

_BASIS = 4  # cosine basis functions of phi per path


@dataclass(frozen=True, kw_only=True)
class SynthConfig:
    """Controls of the synthetic set."""

    # Number of episodes; with a fixed variant spread, more episodes = denser support.
    episodes: int = 200
    # Number of tasks; each has its own feature path and instruction vector.
    tasks: int = 2
    # Task mix (relative weights, one per task); None = uniform.
    task_weights: tuple[float, ...] | None = None
    # Fraction of failed episodes (0 gives a demonstration set).
    failure_rate: float = 0.3
    # Share of failures that stall (phase-dependent) rather than drift off support.
    stall_share: float = 0.5
    # Share of failures that start off support (the rest of the failures drift).
    start_share: float = 0.0
    # Extra per-episode offset spread of a "start" failure (vs variant_spread).
    start_spread: float = 1.0
    # Feature widths: small so tests train in seconds.
    visual_dim: int = 32
    language_dim: int = 16
    proprio_dim: int = 8
    # Success length range in steps (uniform); K = 256 covers it.
    min_length: int = 40
    max_length: int = 56
    # Failures run to timeout = timeout_factor * max_length steps.
    timeout_factor: float = 1.4
    # Per-episode offset spread (support width) and per-step noise, in feature units.
    variant_spread: float = 0.1
    noise: float = 0.03
    # Distance travelled off the path by a drift failure at the timeout.
    drift_scale: float = 3.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.failure_rate <= 1.0 or not 0.0 <= self.stall_share <= 1.0:
            raise ValueError("SynthConfig.failure_rate and stall_share must be in [0, 1]")
        if not 0.0 <= self.start_share <= 1.0 - self.stall_share:
            raise ValueError("SynthConfig.start_share must be in [0, 1 - stall_share]")
        if self.task_weights is not None and len(self.task_weights) != self.tasks:
            raise ValueError("SynthConfig.task_weights needs one weight per task")
        if not 2 <= self.min_length <= self.max_length or self.proprio_dim < 2:
            raise ValueError("SynthConfig needs 2 <= min_length <= max_length, proprio_dim >= 2")


@dataclass(frozen=True)
class _Task:
    visual: np.ndarray
    language: np.ndarray
    joints: np.ndarray


def _tasks(cfg: SynthConfig, rng: np.random.Generator) -> list[_Task]:
    return [
        _Task(
            visual=rng.normal(0, 1, (cfg.visual_dim, _BASIS)),
            language=rng.normal(0, 1, cfg.language_dim),
            joints=rng.normal(0, 1, (cfg.proprio_dim - 1, _BASIS)),
        )
        for _ in range(cfg.tasks)
    ]


def _basis(phi: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.cos(np.pi * np.arange(_BASIS)[None, :] * phi[:, None])
    return out


def _episode(
    cfg: SynthConfig, task: _Task, idx: int, rng: np.random.Generator
) -> dict[str, object]:
    t_success = int(rng.integers(cfg.min_length, cfg.max_length + 1))
    fail = rng.random() < cfg.failure_rate
    r = rng.random()
    kind = "stall" if r < cfg.stall_share else "start" if r < cfg.stall_share + cfg.start_share else "drift"
    length = int(cfg.timeout_factor * cfg.max_length) if fail else t_success
    phi = np.minimum(np.arange(1, length + 1) / t_success, 1.0)
    offset_t = 0.0 * phi
    if fail and kind == "stall":
        phi = np.minimum(phi, rng.uniform(0.15, 0.4))
    elif fail and kind == "start":
        phi = np.minimum(phi, 0.9)
    elif fail:
        phi0 = rng.uniform(0.2, 0.6)
        offset_t = np.maximum(np.arange(1, length + 1) / length - phi0, 0.0) / (1 - phi0)
    b = _basis(phi)
    vis = b @ task.visual.T + rng.normal(0, cfg.variant_spread, cfg.visual_dim)
    joints = b @ task.joints.T + rng.normal(0, cfg.variant_spread, cfg.proprio_dim - 1)
    if fail and kind == "start":
        vis = vis + rng.normal(0, cfg.start_spread, cfg.visual_dim)
        joints = joints + rng.normal(0, cfg.start_spread, cfg.proprio_dim - 1)
    if fail and kind == "drift":
        direction = rng.normal(0, 1, cfg.visual_dim + cfg.proprio_dim - 1)
        direction *= cfg.drift_scale / np.linalg.norm(direction) * np.sqrt(cfg.visual_dim)
        vis = vis + offset_t[:, None] * direction[None, : cfg.visual_dim]
        joints = joints + offset_t[:, None] * direction[None, cfg.visual_dim :]
    gripper = 1.0 / (1.0 + np.exp((phi - 0.5) * 40.0))
    proprio = np.concatenate([joints, gripper[:, None]], axis=1)
    lang = np.repeat(task.language[None, :], length, axis=0)

    def noisy(x: np.ndarray) -> np.ndarray:
        out: np.ndarray = (x + rng.normal(0, cfg.noise, x.shape)).astype(np.float32)
        return out

    return {
        "uid": f"synth-{cfg.seed}-{idx}",
        "success": not fail,
        "first_success_step": None if fail else t_success,
        "visual": noisy(vis),
        "language": noisy(lang),
        "proprio": noisy(proprio),
        "failure": "" if not fail else kind,
    }


def generate(cfg: SynthConfig) -> tuple[list[Episode], list[str]]:
    """Episodes and, per episode, its failure kind ('' success, 'stall', 'drift', 'start')."""
    rng = np.random.default_rng(cfg.seed)
    tasks = _tasks(cfg, np.random.default_rng(10_000 + cfg.tasks))
    weights = np.ones(cfg.tasks) if cfg.task_weights is None else np.asarray(cfg.task_weights)
    choice = rng.choice(cfg.tasks, size=cfg.episodes, p=weights / weights.sum())
    episodes, kinds = [], []
    for i, t in enumerate(choice):
        d = _episode(cfg, tasks[int(t)], i, rng)
        kinds.append(str(d.pop("failure")))
        episodes.append(Episode(task=f"task{int(t)}", **d))  # type: ignore[arg-type]
    return episodes, kinds
