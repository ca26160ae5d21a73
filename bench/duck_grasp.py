"""Built-in VLA on duck_into_cooker: where each episode's first duck grasp lands.

    python bench/duck_grasp.py --checkpoint CKPT [--seeds 0 10] [--workers 2] [--point knob]

Runs seeds [a, b) of the standard suite through `bench/vla_trace.py`'s traced loop and
prints, per seed, the first close command with the TCP below `--below` (0.1 m, so not the
knob, whose ball stands higher): the duck's true position, the TCP there, the TCP minus the
duck [mm], the duck's key-point error at that close and at the first frame [mm], the TCP
minus where the VLA's own estimate put the duck (what it aimed at), the hand's yaw error
against the duck's narrow axis [deg] (`vla_trace.grasp_yaw_error`), the width 5 inferences
later (about 0 on air), and the outcome. Then the least-squares slope of the grasp's x and
y on the duck's: 1 is a grasp that follows the duck, 0 one that goes to the same place
whatever the layout (the demos' mean), between the two a pull towards the mean.
`--point knob` measures the first close at or above `--below` against the lid's knob
instead (its pinch; no yaw column).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from vla_trace import add_seed_args, map_seeds


def first_grasp(rows: list[dict[str, Any]], below: float,
                point: str = "duck") -> dict[str, Any] | None:
    """The measures of the first close command in a trace with the TCP below `below` [m]
    for the duck, at or above it for the knob (None if there is none); "duck" in the
    result is the measured point's position, and the yaw error is the duck's only."""
    low = point == "duck"
    i = next((k for k in range(1, len(rows)) if rows[k]["command"] >= 0.99
              and rows[k - 1]["command"] < 0.99 and (rows[k]["tcp"][2] < below) == low), None)
    if i is None:
        return None
    r = rows[i]
    tcp = np.asarray(r["tcp"])
    duck = tcp - np.asarray(r[f"tcp-{point}"])
    return {"step": r["step"], "tcp": tcp, "duck": duck, "off_mm": (tcp - duck) * 1e3,
            "err_mm": float(np.linalg.norm(r[f"err-{point}"][:2])) * 1e3,
            "err0_mm": float(np.linalg.norm(rows[0][f"err-{point}"][:2])) * 1e3,
            "aim_mm": (tcp - duck - np.asarray(r[f"err-{point}"])) * 1e3,
            "width_mm": rows[min(i + 5, len(rows) - 1)]["width"] * 1e3,
            "yaw_deg": float(np.degrees(r["yaw-duck"])) if low else float("nan")}


def _one(job: tuple[str, int, float, str]) -> tuple[int, dict[str, Any] | None, str]:
    import torch
    from vla_trace import run

    torch.set_num_threads(1)
    ckpt, seed, below, point = job
    rows, final = run(Path(ckpt), "duck_into_cooker", seed)
    return seed, first_grasp(rows, below, point), final


def slope(x: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of y on x (nan with fewer than 3 points or no spread)."""
    if len(x) < 3 or float(np.ptp(x)) == 0.0:
        return float("nan")
    return float(np.polyfit(x, y, 1)[0])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True)
    add_seed_args(p, (0, 10))
    p.add_argument("--below", type=float, default=0.1, help="TCP height [m] under which a close "
                   "counts as a duck grasp (at or above it, a knob grasp)")
    p.add_argument("--point", choices=("duck", "knob"), default="duck",
                   help="measure the first duck grasp (low) or the first knob pinch (high)")
    args = p.parse_args()
    results = map_seeds(p, args, _one, args.below, args.point)
    got = []
    for seed, m, final in results:
        ok = "success=True" in final
        if m is None:
            print(f"seed={seed} grasped=never success={ok}")
            continue
        got.append(m)
        d, t, o, a = m["duck"], m["tcp"], m["off_mm"], m["aim_mm"]
        print(f"seed={seed} step={m['step']} {args.point}_xy=({d[0]:.3f},{d[1]:.3f}) "
              f"tcp_xy=({t[0]:.3f},{t[1]:.3f}) off_mm=({o[0]:+.0f},{o[1]:+.0f},{o[2]:+.0f}) "
              f"err_mm={m['err_mm']:.0f} err_first_frame_mm={m['err0_mm']:.0f} "
              f"aim_mm=({a[0]:+.0f},{a[1]:+.0f}) yaw_err_deg={m['yaw_deg']:+.0f} "
              f"width_after_mm={m['width_mm']:.1f} success={ok}")
    if got:
        duck = np.array([m["duck"][:2] for m in got])
        tcp = np.array([m["tcp"][:2] for m in got])
        off = np.linalg.norm(np.array([m["off_mm"][:2] for m in got]), axis=1)
        print(f"grasp_median_xy_off_mm={float(np.median(off)):.1f} "
              f"grasp_median_key_point_err_mm={float(np.median([m['err_mm'] for m in got])):.1f} "
              f"grasp_median_first_frame_err_mm={float(np.median([m['err0_mm'] for m in got])):.1f} "
              f"grasp_median_abs_yaw_err_deg={float(np.median([abs(m['yaw_deg']) for m in got])):.1f} "
              f"grasp_slope_x={slope(duck[:, 0], tcp[:, 0]):.2f} "
              f"grasp_slope_y={slope(duck[:, 1], tcp[:, 1]):.2f} "
              f"grasp_on_{args.point}={sum(m['width_mm'] > 2.0 for m in got)}/{len(got)}")
    print(f"success={sum('success=True' in f for _, _, f in results)}/{len(results)}")


if __name__ == "__main__":
    main()
