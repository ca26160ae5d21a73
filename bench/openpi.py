"""Cost of openpi's protocol around a policy: `OpenPIPolicy` -> `PolicyServer` on loopback.

    python bench/openpi.py [--checkpoint CKPT] [--iters 200] [--flow-steps 10]

Prints `openpi_overhead_p50_ms=` / `openpi_overhead_p99_ms=`: one remote `infer` minus the
server's `policy_timing.infer_ms` (client-side 1280x720 -> 320x180 area resize, msgpack
packing, loopback websocket, server decode and mapping, reply with 80 x 256 feature
states, decode and validation), and `openpi_round_trip_p50_ms=` / `_p99_ms=` for the
whole call. Client and server share this process (two threads); torch uses one thread.
Without a checkpoint the default-size built-in VLA with random weights is served.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from policy import random_checkpoint

from vlaconf.policies.base import Observation
from vlaconf.policies.builtin_vla import BuiltinVLA
from vlaconf.policies.openpi_policy import OpenPIConfig, OpenPIPolicy
from vlaconf.policies.serve import PolicyServer, ServeConfig, ServerThread
from vlaconf.policies.vla_checkpoint import load

INSTRUCTION = "put the cup on the black area of the table"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--flow-steps", type=int, default=10)
    args = p.parse_args()
    torch.set_num_threads(1)
    ck = load(args.checkpoint) if args.checkpoint else random_checkpoint()
    rng = np.random.default_rng(0)
    obs = Observation(q=np.zeros(7), dq=np.zeros(7), gripper_width=0.08, gripper_command=0.0,
                      instruction=INSTRUCTION, step=0, timestamp=0.0,
                      images={"scene": rng.integers(0, 255, (720, 1280, 3), dtype=np.uint8)})
    server = PolicyServer(lambda: BuiltinVLA(ck, flow_steps=args.flow_steps),
                          ServeConfig(port=0, image_mode="area", image_size=ck.record_size))
    with ServerThread(server) as th, OpenPIPolicy(OpenPIConfig(
            port=th.port, keys={"images": {"scene": "observation/exterior_image_1_left"}})) as remote:
        remote.reset(instruction=INSTRUCTION, seed=0)
        total, over = [], []
        for i in range(args.iters + 10):
            t0 = time.perf_counter()
            remote.infer(obs)
            ms = (time.perf_counter() - t0) * 1e3
            timing = remote.last_timing
            if i >= 10 and timing is not None and timing.policy_infer_ms is not None:
                total.append(ms)
                over.append(ms - timing.policy_infer_ms)
    print(f"openpi_overhead_p50_ms={np.percentile(over, 50):.2f}")
    print(f"openpi_overhead_p99_ms={np.percentile(over, 99):.2f}")
    print(f"openpi_round_trip_p50_ms={np.percentile(total, 50):.2f}")
    print(f"openpi_round_trip_p99_ms={np.percentile(total, 99):.2f}")


if __name__ == "__main__":
    main()
