"""Hash-derived Rademacher coin codes c_{i,k} = Gamma(i, k) in {-1, +1}^d.

The code of a sample depends only on (episode id, step) and d, through BLAKE2b,
never on Python's randomised `hash()`, the process, the epoch or the machine.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

_DOMAIN = b"vlaconf-cfn-code-v1"


def rademacher_code(episode_id: str, step: int, dim: int) -> npt.NDArray[np.float32]:
    """(dim,) float32 vector of +-1 for sample (episode_id, step); step is 1-based."""
    if dim < 1:
        raise ValueError(f"code dimension must be >= 1, got {dim}")
    n_bytes = (dim + 7) // 8
    stream = b""
    counter = 0
    key = f"{episode_id}\x00{int(step)}".encode()
    while len(stream) < n_bytes:
        h = hashlib.blake2b(
            key, digest_size=64, person=b"vlaconf-coin", salt=counter.to_bytes(16, "little")
        )
        h.update(_DOMAIN)
        stream += h.digest()
        counter += 1
    bits = np.unpackbits(np.frombuffer(stream[:n_bytes], dtype=np.uint8), bitorder="little")[:dim]
    return (bits.astype(np.float32) * 2.0 - 1.0).astype(np.float32)


def rademacher_codes(
    episode_ids: Sequence[str], steps: Sequence[int] | npt.NDArray[np.int64], dim: int
) -> npt.NDArray[np.float32]:
    """(N, dim) codes for N samples given their episode ids and 1-based steps."""
    if len(episode_ids) != len(steps):
        raise ValueError("episode_ids and steps must have the same length")
    out = np.empty((len(episode_ids), dim), dtype=np.float32)
    for n, (eid, k) in enumerate(zip(episode_ids, steps, strict=True)):
        out[n] = rademacher_code(eid, int(k), dim)
    return out
