"""Built-in VLA: how far its auxiliary head places each task's key points, on recorded frames.

    python bench/vla_localise.py --checkpoint CKPT --demos DIR [DIR ...] [--every 4]

The auxiliary head regresses the task key points (`sim/key_points.py`: cup; duck, knob,
pot; the towel's four corners) from the keypoint coordinates. It is trained with the
policy, so its error on held-out demo frames says whether the visual stem can place what
the chunks must reach, without running an episode. Prints, per task and key point,
`localise_<task>_<point>_cm=<median |error| [cm]>` (3-D Euclidean, world frame) over every
`--every`-th frame of the demos, and `localise_<task>_cm=` the median over the task's points;
for the duck also by the task's stage, `localise_duck_into_cooker_duck_<stage>_cm=` with its
90th percentile (stages `lid_closed`, `lid_open`, `lifted`).

`--hand-probe` also asks whether the keypoint coordinates (the 2K spatial-softmax means the
head reads) carry the hand: a ridge regression from them to the TCP position [m], fitted on
half the demo episodes and scored on the other half and back (two folds by episode), prints
`localise_hand_probe_<task>_cm=<median |error|>` with `spread_cm=`, the error of predicting
the fitting half's mean. Nothing in the key-point loss names the hand, so whether a path
carries it is a question of how it was trained (docs/policy_runs.md, "Unfreezing the path").

`--camera-axes` splits each key point's error along the scene camera's axes (the task's
standard-suite camera, `configs/tasks/<task>.yaml`): `localise_axes_<task>_<point>
depth_cm= right_cm= up_cm=`, the median |component| [cm] along the optical axis and the
image's horizontal and vertical, so a monocular depth error shows as depth above the two
others.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from sklearn.linear_model import Ridge
from sklearn.model_selection import GroupKFold

from vlaconf.configs.loader import builtin_path
from vlaconf.policies.vla_checkpoint import load
from vlaconf.policies.vla_data import load_demos
from vlaconf.policies.vla_targets import Batcher, ChunkSpace
from vlaconf.policies.vla_train import chunk_kinematics
from vlaconf.sim.key_points import POINT_NAMES
from vlaconf.sim.scene import look_at_xyaxes
from vlaconf.sim.tasks import load_task_config


@dataclass(frozen=True)
class Frames:
    """Per sampled frame: predicted and recorded key points (M, P, 3) [m], task (M,), the
    keypoint coordinates (M, 2K) in [-1, 1], the TCP position (M, 3) [m] and episode (M,)."""

    pred: np.ndarray
    truth: np.ndarray
    tasks: np.ndarray
    xy: np.ndarray
    tcp: np.ndarray
    episode: np.ndarray


def predicted_points(ckpt_path: Path, demo_dirs: list[Path], every: int,
                     batch: int = 128) -> Frames:
    """Run the trunk over every `every`-th frame of the demos (see `Frames`)."""
    ck = load(ckpt_path)
    model, cfg = ck.model.eval(), ck.model.cfg
    if not cfg.aux_points:
        raise SystemExit(f"{ckpt_path}: the model has no auxiliary key-point head (aux_points 0)")
    if ck.norm.env_mean is None or ck.norm.env_std is None:
        raise SystemExit(f"{ckpt_path}: field 'normalisation.env_mean': missing (trained "
                         f"without key points, so its head's output cannot be read in metres)")
    demos = load_demos(demo_dirs, cfg.input_size)
    space = ChunkSpace(demos, cfg.chunk, chunk_kinematics(cfg, demos.robot))
    batcher = Batcher(demos, ck.norm, ck.vocab, horizon=cfg.chunk, max_words=cfg.max_words,
                      shift=0, space=space, aux_points=cfg.aux_points)
    idx = np.arange(0, len(demos), every)
    k = 3 * cfg.aux_points
    preds, xys, states = [], [], []
    with torch.inference_mode():
        for lo in range(0, len(idx), batch):
            b = batcher.batch(idx[lo: lo + batch], None)
            out = model.trunk(b["image"], b["words"], b["word_mask"], b["state"])
            assert out.key_points is not None and out.keypoint_xy is not None
            preds.append(out.key_points.float().numpy() * ck.norm.env_std[:k] + ck.norm.env_mean[:k])
            xys.append(out.keypoint_xy.float().numpy())
            states.append(b["state"].float().numpy() * ck.norm.state_std + ck.norm.state_mean)
    assert demos.env is not None
    state = np.concatenate(states)
    if state.shape[1] < 11:
        raise SystemExit(f"{ckpt_path}: a {cfg.action_space} model has no TCP in its proprio")
    return Frames(pred=np.concatenate(preds).reshape(len(idx), -1, 3),
                  truth=demos.env[idx, :k].reshape(len(idx), -1, 3),
                  tasks=demos.step_tasks()[idx], xy=np.concatenate(xys),
                  tcp=state[:, 8:11].astype(np.float64), episode=demos.episode_end[idx])


def hand_probe(frames: Frames, alpha: float = 1e-3) -> dict[str, tuple[float, float]]:
    """Per task: (median |error| [cm] of a ridge probe keypoint_xy -> TCP, two folds by
    episode; the same of predicting the fitting fold's mean)."""
    out = {}
    for task in sorted(set(frames.tasks)):
        rows = frames.tasks == task
        x, y, ep = frames.xy[rows], frames.tcp[rows], frames.episode[rows]
        err, spread = [], []
        for train, test in GroupKFold(n_splits=2).split(x, y, ep):
            fit = Ridge(alpha=alpha).fit(x[train], y[train])
            err.append(np.linalg.norm(fit.predict(x[test]) - y[test], axis=1))
            spread.append(np.linalg.norm(y[test] - y[train].mean(0), axis=1))
        out[task] = (float(np.median(np.concatenate(err))) * 100,
                     float(np.median(np.concatenate(spread))) * 100)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--checkpoint", type=Path, required=True)
    p.add_argument("--demos", type=Path, nargs="+", required=True, help="held-out demo datasets")
    p.add_argument("--every", type=int, default=4, help="use every N-th frame")
    p.add_argument("--hand-probe", action="store_true",
                   help="also fit a linear probe from the keypoint coordinates to the TCP")
    p.add_argument("--camera-axes", action="store_true",
                   help="also split each error along the scene camera's depth, right and up")
    args = p.parse_args()
    if args.every < 1:
        p.error(f"--every must be at least 1, got {args.every}")
    torch.set_num_threads(1)
    frames = predicted_points(args.checkpoint, args.demos, args.every)
    pred, truth, tasks = frames.pred, frames.truth, frames.tasks
    print(f"# {args.checkpoint}: {len(tasks)} frames of {', '.join(map(str, args.demos))}")
    for task in sorted(set(tasks)):
        rows = tasks == task
        medians = []
        for j, name in enumerate(POINT_NAMES.get(task, ())):
            err = np.linalg.norm(pred[rows, j] - truth[rows, j], axis=1)
            err = err[np.isfinite(err)]
            if len(err):
                medians.append(float(np.median(err)) * 100)
                print(f"localise_{task}_{name}_cm={medians[-1]:.2f}")
        if medians:
            print(f"localise_{task}_cm={float(np.median(medians)):.2f}")
        if task == "duck_into_cooker":
            by_stage(pred[rows], truth[rows])
        if args.camera_axes:
            by_camera_axis(task, pred[rows], truth[rows])
    if args.hand_probe:
        for task, (err, spread) in hand_probe(frames).items():
            print(f"localise_hand_probe_{task}_cm={err:.2f} spread_cm={spread:.2f}")


def camera_basis(task: str) -> np.ndarray:
    """Rows: the scene camera's optical axis, image right and image up (unit, world frame),
    from the task's standard-suite camera pose, as the renderer places it (`look_at_xyaxes`)."""
    cam = load_task_config(builtin_path("tasks", task)).cameras.scene
    xyaxes = np.asarray(look_at_xyaxes(cam.pos, cam.lookat))
    right, up = xyaxes[:3], xyaxes[3:]
    return np.stack([np.cross(up, right), right, up])


def by_camera_axis(task: str, pred: np.ndarray, truth: np.ndarray) -> None:
    """Per key point: median |error| [cm] along the camera's depth, right and up axes."""
    basis = camera_basis(task)
    for j, name in enumerate(POINT_NAMES.get(task, ())):
        err = (pred[:, j] - truth[:, j]) @ basis.T * 100
        err = np.abs(err[np.isfinite(err).all(axis=1)])
        if len(err):
            depth, right, up = np.median(err, axis=0)
            print(f"localise_axes_{task}_{name} depth_cm={depth:.2f} right_cm={right:.2f} "
                  f"up_cm={up:.2f}")


def by_stage(pred: np.ndarray, truth: np.ndarray) -> None:
    """The duck's error by the task's stage, told from the true key points: lid closed (the
    knob within 2 cm of its lowest height over the frames), lid open with the duck on the
    table, duck lifted (more than 3 cm up, in the hand); median and 90th percentile [cm]."""
    knob_z, duck_z = truth[:, 1, 2], truth[:, 0, 2]
    opened = knob_z > np.nanmin(knob_z) + 0.02
    lifted = duck_z > 0.03
    err = np.linalg.norm(pred[:, 0] - truth[:, 0], axis=1) * 100
    for name, rows in (("lid_closed", ~opened & ~lifted), ("lid_open", opened & ~lifted),
                       ("lifted", lifted)):
        if rows.any():
            print(f"localise_duck_into_cooker_duck_{name}_cm={np.median(err[rows]):.2f} "
                  f"p90={np.percentile(err[rows], 90):.2f} frames={int(rows.sum())}")


if __name__ == "__main__":
    main()
