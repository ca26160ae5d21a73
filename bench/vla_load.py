"""Built-in VLA: peak memory of loading demos for training, against the old way, same run.

    python bench/vla_load.py --demos DIR [DIR ...] [--size 128] [--episodes N]

Each way runs in a fresh child process, so neither inherits the other's heap, and
reports its peak resident set (`ru_maxrss`) above what the process held before loading:

- `loader`: `policies.vla_data.load_demos`, which allocates the frame array once from
  the metadata's episode lengths and decodes each episode into its slice;
- `concat` (the baseline, the loader before 2026-12-20): the same episodes decoded into
  one array each, then `np.concatenate`d, which holds two copies of the frames at its peak.

Prints `vla_load_frames_mb=`, `vla_load_peak_mb_<way>=`, `vla_load_peak_over_frames_<way>=`
and `vla_load_peak_ratio=<concat / loader>`.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child(way: str, roots: list[Path], size: int, episodes: int | None) -> dict[str, float]:
    from vlaconf.policies import vla_data

    before = _rss_mb()
    if way == "loader":
        frames = vla_data.load_demos(roots, size, max_episodes=episodes).frames
    else:
        picks, _ = vla_data._pick_episodes(roots, vla_data.SCENE_KEY, ())
        parts = []
        for p in picks[:episodes]:
            *_, f, ranges = vla_data._read_episode(p.root, p.info, p.index, p.length,
                                                   vla_data.SCENE_KEY, size, False)
            parts += [f[lo:hi] for lo, hi in ranges]
        frames = np.concatenate(parts)
    return {"peak_mb": _rss_mb() - before, "frames_mb": frames.nbytes / 2**20}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demos", type=Path, nargs="+", required=True)
    ap.add_argument("--size", type=int, default=128, help="frame side the loader resizes to [px]")
    ap.add_argument("--episodes", type=int, default=None, help="first N usable episodes")
    ap.add_argument("--child", choices=("loader", "concat"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.demos, args.size, args.episodes)))
        return
    out: dict[str, dict[str, float]] = {}
    for way in ("concat", "loader"):
        cmd = [sys.executable, __file__, "--child", way, "--size", str(args.size),
               "--demos", *map(str, args.demos)]
        if args.episodes is not None:
            cmd += ["--episodes", str(args.episodes)]
        res = subprocess.run(cmd, capture_output=True, text=True, check=True)
        out[way] = json.loads(res.stdout.strip().splitlines()[-1])
    frames = out["loader"]["frames_mb"]
    print(f"vla_load_frames_mb={frames:.0f}")
    for way, r in out.items():
        print(f"vla_load_peak_mb_{way}={r['peak_mb']:.0f}")
        print(f"vla_load_peak_over_frames_{way}={r['peak_mb'] / frames:.2f}")
    print(f"vla_load_peak_ratio={out['concat']['peak_mb'] / out['loader']['peak_mb']:.2f}")


if __name__ == "__main__":
    main()
