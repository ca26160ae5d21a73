"""EstimatorConfidence with PreparingPolicy: prepare on the inference thread, same readings."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from vlaconf.confidence.checkpoint import Checkpoint
from vlaconf.confidence.config import Calibration, HeadConfig, PlattParams, TrainConfig
from vlaconf.confidence.estimator import Estimator
from vlaconf.confidence.model import VLAConfNet
from vlaconf.confidence.tap import FeatureTap
from vlaconf.policies.base import Observation, PolicyMetadata, PolicyOutput
from vlaconf.runtime.sources import EstimatorConfidence, PreparingPolicy


def _estimator() -> Estimator:
    torch.manual_seed(0)
    cfg = HeadConfig(visual_dim=16, language_dim=8, proprio_dim=8)
    net = VLAConfNet(cfg).eval()
    net.set_input_stats(torch.zeros(cfg.input_dim), torch.ones(cfg.input_dim))
    n = 64
    net.set_prior_stats(torch.randn(n, 16), torch.randn(n, 8), torch.randn(n, 8),
                        torch.randint(1, 100, (n,)))
    cal = Calibration(pre=PlattParams(a=0.2, b=1.0), online=PlattParams(a=0.2, b=1.0))
    return Estimator(Checkpoint(net=net, train=TrainConfig(), calibration=cal))


class TapPolicy:
    """Emits a fresh random tap per chunk and records the thread it ran on."""

    def __init__(self) -> None:
        self.rng = np.random.default_rng(0)
        self.thread = ""

    @property
    def metadata(self) -> PolicyMetadata:
        return PolicyMetadata(name="taps", chunk=16, control_hz=15.0, uses_images=False)

    def reset(self, *, instruction: str, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def infer(self, obs: Observation) -> PolicyOutput:
        self.thread = threading.current_thread().name
        tap = FeatureTap(visual=self.rng.standard_normal((6, 16)).astype(np.float32), visual_mask=None,
                         language=self.rng.standard_normal((4, 8)).astype(np.float32),
                         language_mask=np.array([True, True, True, False]))
        return PolicyOutput(actions=np.zeros((16, 8)), features=tap)


def _obs(step: int) -> Observation:
    q = np.full(7, 0.01 * step)
    return Observation(q=q, dq=np.zeros(7), gripper_width=0.04, gripper_command=0.0,
                       instruction="", step=step, timestamp=0.0)


def _run(wrap: bool) -> tuple[list[float | None], EstimatorConfidence, str]:
    source = EstimatorConfidence(_estimator())
    inner = TapPolicy()
    policy = PreparingPolicy(inner, source) if wrap else inner
    policy.reset(instruction="x", seed=3)
    source.reset()
    readings: list[float | None] = []
    with ThreadPoolExecutor(1, thread_name_prefix="policy") as pool:
        for step in range(40):
            if step % 8 == 0:  # the loop installs a chunk every execute_steps
                source.on_chunk(pool.submit(policy.infer, _obs(step)).result())
            readings.append(source.reading(_obs(step)))
    return readings, source, inner.thread


def test_prepared_off_the_loop_gives_the_same_readings() -> None:
    wrapped, src_w, thread = _run(wrap=True)
    plain, src_p, _ = _run(wrap=False)
    assert wrapped == plain and all(p is not None for p in wrapped)
    assert src_w.prepared_off_loop == 5 and src_p.prepared_off_loop == 0
    assert thread.startswith("policy")
