"""Built-in VLA: one training step on CPU, per attention backend, measured in the same run.

    python bench/vla_train.py [--steps 15] [--threads 1] [--batch 64] [--rounds 3]

One step = the default model's loss on a batch of the training shapes (128 px image, 16
words, the tcp_delta proprio, a 16-row chunk, key points; bf16 autocast, 4 flow samples as
`TrainConfig`), backward, gradient clip and AdamW. Random data: the cost does not depend
on the values. The backends alternate in `--rounds` rounds of `--steps` steps (after a
warm-up step each), so load from other jobs falls on both alike.

Prints `vla_train_step_ms_<backend>=<median ms>` for `default` (torch's SDPA dispatch; on
CPU its fused flash kernel) and `math` (`SDPBackend.MATH`), and
`vla_train_math_speedup=<default / math>`; `TrainConfig.attention` picks the backend.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from vlaconf.policies.vla_model import VLAConfig, VLAModel
from vlaconf.policies.vla_train import attention_context


def batch(cfg: VLAConfig, b: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {"image": torch.rand(b, 3, cfg.input_size, cfg.input_size, generator=g),
            "words": torch.randint(0, cfg.vocab_size, (b, cfg.max_words), generator=g),
            "word_mask": torch.arange(cfg.max_words)[None].expand(b, -1) < 9,
            "state": torch.randn(b, cfg.state_dim, generator=g),
            "actions": torch.randn(b, cfg.chunk, cfg.action_dim, generator=g),
            "action_valid": torch.ones(b, cfg.chunk, dtype=torch.bool),
            "env": torch.randn(b, 3 * cfg.aux_points, generator=g)}


def step_ms(model: VLAModel, opt: torch.optim.Optimizer, data: dict[str, torch.Tensor],
            backend: str) -> float:
    t0 = time.perf_counter()
    with attention_context(backend), torch.autocast("cpu", dtype=torch.bfloat16):
        loss = model.loss(data["image"], data["words"], data["word_mask"], data["state"],
                          data["actions"], data["action_valid"], flow_samples=4, env=data["env"])
    opt.zero_grad(set_to_none=True)
    loss.backward()  # type: ignore[no-untyped-call]  # the forward's kernel picks its backward
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    return (time.perf_counter() - t0) * 1e3


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=15)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--batch", type=int, default=64)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    cfg = VLAConfig()
    model = VLAModel(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    data = batch(cfg, a.batch)
    times: dict[str, list[float]] = {"default": [], "math": []}
    for _ in range(a.rounds):
        for backend, out in times.items():
            step_ms(model, opt, data, backend)  # warm-up: first call per backend
            out += [step_ms(model, opt, data, backend) for _ in range(a.steps)]
    med = {k: statistics.median(v) for k, v in times.items()}
    for k, v in med.items():
        print(f"vla_train_step_ms_{k}={v:.1f}")
    print(f"vla_train_math_speedup={med['default'] / med['math']:.3f}")
    print(f"# {a.rounds} rounds x {a.steps} steps per backend, batch {a.batch}, "
          f"{a.threads} thread(s), bf16 autocast, default VLAConfig")


if __name__ == "__main__":
    main()
