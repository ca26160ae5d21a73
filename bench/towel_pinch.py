"""Built-in VLA on fold_towel: where each episode's first pinch lands, against the expert's.

    python bench/towel_pinch.py --checkpoint CKPT [--seeds 0 8] [--workers 2]

Runs seeds [a, b) of the standard suite through `bench/vla_trace.py`'s traced loop and
prints, per seed, the first inference at which the gripper is commanded closed: the TCP
minus the scripted expert's grasp point (`ScriptedTowelExpert`: the grasped corner moved
`grasp_inset` along the diagonal towards the fold line's midpoint), split along that
diagonal and across it [mm]; the TCP height [mm] (the expert closes at `press_z`); the
width 5 inferences later (about 0 on air, a few mm on cloth); the grasped corner's key-point
error [mm] at the close and at the first frame; the TCP minus the grasp point the VLA's
own key points imply (what it aimed at); how far its chunks parted from the expert's
(`dev_m`, max over the approach's last 3 inferences); and the episode's outcome. Then the
medians. The expert tolerates about +-5 mm (its `xy_tol` docstring).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from vla_trace import add_seed_args, map_seeds

CORNERS = ("corner00", "corner0n", "cornern0", "cornernn")
# The two corners the expert may grasp (`ScriptedTowelExpert._fold`) and the fold line's.
GRASPABLE = ("cornern0", "corner0n")
FOLD_LINE = ("corner00", "cornernn")


def _grasp(corners: dict[str, np.ndarray], g: str, inset: float) -> tuple[np.ndarray, np.ndarray]:
    """(grasp point xy, unit diagonal towards the fold line) of corner `g`."""
    mid = (corners[FOLD_LINE[0]][:2] + corners[FOLD_LINE[1]][:2]) / 2
    u = mid - corners[g][:2]
    u = u / max(float(np.linalg.norm(u)), 1e-9)
    return corners[g][:2] + inset * u, u


def _split(d: np.ndarray, u: np.ndarray) -> tuple[float, float]:
    """(along, across) [mm] of an xy offset in the frame of diagonal `u`."""
    return float(d @ u) * 1e3, float(d @ np.array([-u[1], u[0]])) * 1e3


def first_pinch(rows: list[dict[str, Any]], inset: float) -> dict[str, Any] | None:
    """The measures of the first close command in a trace (None if the hand never closed)."""
    i = next((k for k in range(1, len(rows)) if rows[k]["command"] >= 0.99
              and rows[k - 1]["command"] < 0.99), None)
    if i is None:
        return None
    r = rows[i]
    tcp = np.asarray(r["tcp"])
    truth = {c: tcp - np.asarray(r[f"tcp-{c}"]) for c in CORNERS}
    pred = {c: truth[c] + np.asarray(r[f"err-{c}"]) for c in CORNERS}
    g = min(GRASPABLE, key=lambda c: float(np.linalg.norm((tcp - truth[c])[:2])))
    grasp, u = _grasp(truth, g, inset)
    aim, pu = _grasp(pred, g, inset)
    devs = [rows[k]["dev_m"] for k in range(max(0, i - 3), i) if rows[k].get("dev_m") is not None]
    return {"step": r["step"], "corner": g, "off": _split(tcp[:2] - grasp, u),
            "aim": _split(tcp[:2] - aim, pu), "z_mm": tcp[2] * 1e3,
            "width_mm": rows[min(i + 5, len(rows) - 1)]["width"] * 1e3,
            "err_mm": float(np.linalg.norm(r[f"err-{g}"])) * 1e3,
            "err0_mm": float(np.linalg.norm(rows[0][f"err-{g}"])) * 1e3,
            "dev_mm": max(devs) * 1e3 if devs else float("nan")}


def _one(job: tuple[str, int]) -> tuple[int, dict[str, Any] | None, str]:
    import torch
    from vla_trace import run

    from vlaconf.policies.scripted_towel import TowelExpertConfig

    torch.set_num_threads(1)
    ckpt, seed = job
    rows, final = run(Path(ckpt), "fold_towel", seed)
    return seed, first_pinch(rows, TowelExpertConfig().grasp_inset), final


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True)
    add_seed_args(p, (0, 8))
    args = p.parse_args()
    results = map_seeds(p, args, _one)
    got = []
    for seed, m, final in results:
        ok = "success=True" in final
        if m is None:
            print(f"seed={seed} closed=never success={ok}")
            continue
        got.append(m)
        print(f"seed={seed} step={m['step']} corner={m['corner']} "
              f"along_mm={m['off'][0]:+.0f} across_mm={m['off'][1]:+.0f} z_mm={m['z_mm']:.0f} "
              f"width_after_mm={m['width_mm']:.1f} err_mm={m['err_mm']:.0f} "
              f"err_first_frame_mm={m['err0_mm']:.0f} aim_along_mm={m['aim'][0]:+.0f} "
              f"aim_across_mm={m['aim'][1]:+.0f} dev_m_mm={m['dev_mm']:.0f} success={ok}")
    if got:
        med = {k: float(np.median([abs(v) for v in vals])) for k, vals in {
            "along": [m["off"][0] for m in got], "across": [m["off"][1] for m in got],
            "z": [m["z_mm"] for m in got], "err": [m["err_mm"] for m in got],
            "aim_along": [m["aim"][0] for m in got], "aim_across": [m["aim"][1] for m in got],
            "dev": [m["dev_mm"] for m in got]}.items()}
        held = sum(m["width_mm"] > 2.0 for m in got)
        print(f"pinch_median_abs_along_mm={med['along']:.1f} "
              f"pinch_median_abs_across_mm={med['across']:.1f} pinch_median_z_mm={med['z']:.1f} "
              f"pinch_median_key_point_err_mm={med['err']:.1f} "
              f"pinch_median_abs_aim_along_mm={med['aim_along']:.1f} "
              f"pinch_median_abs_aim_across_mm={med['aim_across']:.1f} "
              f"pinch_median_dev_m_mm={med['dev']:.1f} pinch_on_cloth={held}/{len(got)}")
    print(f"success={sum('success=True' in f for _, _, f in results)}/{len(results)}")


if __name__ == "__main__":
    main()
