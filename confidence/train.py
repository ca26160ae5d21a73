"""Training the CFN head on the steps of successful demonstrations (paper Sec. IV-C).

Each step sample (episode i, step k) regresses its own fixed Rademacher code
c_{i,k} (hash-derived, `codes.py`) with MSE; AdamW; seeded; rich progress bar.
Before training, the input normalisation and the frozen prior's output
statistics are fixed on the training steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

from .checkpoint import Checkpoint
from .codes import rademacher_codes
from .config import Calibration, HeadConfig, TrainConfig
from .model import VLAConfNet

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True, kw_only=True)
class StepSamples:
    """N step samples of successful demos: visual (N, D_v), language (N, D_l),
    proprio (N, D_p) float32; steps (N,) 1-based int64; episode_ids (N,) str."""

    visual: F32
    language: F32
    proprio: F32
    steps: npt.NDArray[np.int64]
    episode_ids: list[str]

    def __post_init__(self) -> None:
        n = len(self.steps)
        for name in ("visual", "language", "proprio"):
            arr = getattr(self, name)
            if arr.ndim != 2 or arr.shape[0] != n:
                raise ValueError(f"StepSamples.{name} must be (N={n}, D), got {arr.shape}")
        if len(self.episode_ids) != n:
            raise ValueError(
                f"StepSamples.episode_ids has {len(self.episode_ids)} entries, expected {n}"
            )
        if n == 0:
            raise ValueError("StepSamples is empty: no successful demonstration steps")

    def __len__(self) -> int:
        return len(self.steps)


def input_stats(samples: StepSamples, floor: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(D,) mean and std (floored) of the concatenated [visual; language; proprio]."""
    x = np.concatenate([samples.visual, samples.language, samples.proprio], axis=1).astype(
        np.float64
    )
    return torch.as_tensor(x.mean(0), dtype=torch.float32), torch.as_tensor(
        np.maximum(x.std(0), floor), dtype=torch.float32
    )


def train(
    samples: StepSamples,
    head: HeadConfig,
    cfg: TrainConfig,
    *,
    progress: bool = True,
    feature_layer: int | None = None,
) -> Checkpoint:
    """Train a VLAConf (or NoStep, per `head.use_step`) head; returns an uncalibrated checkpoint."""
    torch.manual_seed(cfg.seed)
    net = VLAConfNet(head)
    vis, lang, prop = (
        torch.as_tensor(a, dtype=torch.float32)
        for a in (samples.visual, samples.language, samples.proprio)
    )
    steps = torch.as_tensor(samples.steps, dtype=torch.int64)
    codes = torch.as_tensor(rademacher_codes(samples.episode_ids, samples.steps, head.coin_dim))
    net.set_input_stats(*input_stats(samples, cfg.std_floor))
    net.set_prior_stats(vis, lang, prop, steps)
    opt = torch.optim.AdamW(net.head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    n = len(samples)
    net.train()
    with Progress(
        TextColumn("training CFN head"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total} loss {task.fields[loss]:.4f}"),
        TimeRemainingColumn(),
        disable=not progress,
        transient=True,
    ) as bar:
        task = bar.add_task("train", total=cfg.steps, loss=float("nan"))
        perm = torch.randperm(n, generator=gen)
        pos = 0
        for it in range(cfg.steps):
            if pos + cfg.batch_size > n:
                perm, pos = torch.randperm(n, generator=gen), 0
            idx = perm[pos : pos + cfg.batch_size]
            pos += cfg.batch_size
            v = net.coin(vis[idx], lang[idx], prop[idx], steps[idx])
            loss = ((v - codes[idx]) ** 2).sum(dim=1).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            if it % 50 == 0 or it == cfg.steps - 1:
                bar.update(task, completed=it + 1, loss=float(loss.item()))
    net.eval()
    return Checkpoint(net=net, train=cfg, calibration=Calibration(), feature_layer=feature_layer)
