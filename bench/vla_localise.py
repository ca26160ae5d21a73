"""Built-in VLA: how far its auxiliary head places each task's key points, on recorded frames.

    python bench/vla_localise.py --checkpoint CKPT --demos DIR [DIR ...] [--every 4]
    python bench/vla_localise.py --checkpoint CKPT --layouts FILE [FILE ...]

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

`--layouts` reads rendered layout files (`vlaconf-policy layouts`, e.g. held-out seeds with
`--near-share 1`: the hand hovering near a point) instead of demos, through the keypoint
path alone (`VLAModel.locate`), and prints `localise_layouts_<task>_<point>_cm=`.

`--context-probe` asks whether the head's learned context (pooled visual tokens, proprio
token, keypoint projection: what it acts on, where an `aux_in_context` head ignores its
points) carries each key point relative to the hand: a ridge probe to the point minus the
TCP [m], two folds by episode, `localise_context_probe_<task>_<point>_cm=` overall and with
the hand within 10 cm (`near_cm=`), beside the auxiliary estimate's error there.

`--by-hand` bins each key point's error by how far the TCP is from it in xy (the hand over
a point hides it from the scene camera): `localise_hand_<task>_<point> <lo>-<hi>cm=<median
|error| [cm]> (n=<frames>)` for the bins HAND_BINS.
"""

from __future__ import annotations

import argparse
import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from sklearn.linear_model import Ridge
from sklearn.model_selection import GroupKFold

from vlaconf.configs.loader import builtin_path
from vlaconf.policies.vla_checkpoint import load
from vlaconf.policies.vla_data import load_demos
from vlaconf.policies.vla_targets import Batcher, ChunkSpace, image_tensor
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
    learned: np.ndarray  # (M, C) the head's learned context (pooled visual, proprio token, keypoint projection)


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
    preds, xys, states, learned = [], [], [], []
    n_learned = model.context_dim - (k + cfg.state_dim if cfg.aux_in_context else 0)
    with torch.inference_mode():
        for lo in range(0, len(idx), batch):
            b = batcher.batch(idx[lo: lo + batch], None)
            out = model.trunk(b["image"], b["words"], b["word_mask"], b["state"])
            assert out.key_points is not None and out.keypoint_xy is not None
            preds.append(out.key_points.float().numpy() * ck.norm.env_std[:k] + ck.norm.env_mean[:k])
            xys.append(out.keypoint_xy.float().numpy())
            learned.append(out.context[:, :n_learned].float().numpy())
            states.append(b["state"].float().numpy() * ck.norm.state_std + ck.norm.state_mean)
    assert demos.env is not None
    state = np.concatenate(states)
    if state.shape[1] < 11:
        raise SystemExit(f"{ckpt_path}: a {cfg.action_space} model has no TCP in its proprio")
    return Frames(pred=np.concatenate(preds).reshape(len(idx), -1, 3),
                  truth=demos.env[idx, :k].reshape(len(idx), -1, 3),
                  tasks=demos.step_tasks()[idx], xy=np.concatenate(xys),
                  tcp=state[:, 8:11].astype(np.float64), episode=demos.episode_end[idx],
                  learned=np.concatenate(learned))


def on_layouts(ckpt_path: Path, files: list[Path], batch: int = 128) -> None:
    """Print each task's and point's median error [cm] on rendered layout frames."""
    from vlaconf.policies.vla_layouts import Layouts

    ck = load(ckpt_path)
    model, k = ck.model.eval(), 3 * ck.model.cfg.aux_points
    if not k or ck.norm.env_mean is None or ck.norm.env_std is None:
        raise SystemExit(f"{ckpt_path}: no auxiliary key-point head with its normaliser")
    lay = Layouts.concat([Layouts.load(f) for f in files])
    if lay.frames.shape[1] != model.cfg.input_size:
        raise SystemExit(f"layouts of {lay.frames.shape[1]} px; the model reads "
                         f"{model.cfg.input_size} px")
    with torch.inference_mode():
        raw = np.concatenate([model.locate(image_tensor(lay.frames[lo: lo + batch])).float().numpy()
                              for lo in range(0, len(lay), batch)])
    pred = (raw * ck.norm.env_std[:k] + ck.norm.env_mean[:k]).reshape(len(lay), -1, 3)
    truth = lay.env[:, :k].reshape(len(lay), -1, 3)
    print(f"# {ckpt_path}: {len(lay)} layouts of {', '.join(map(str, files))}")
    for task in sorted(set(lay.tasks)):
        rows = lay.tasks == task
        for j, name in enumerate(POINT_NAMES.get(task, ())):
            err = np.linalg.norm(pred[rows, j] - truth[rows, j], axis=1)
            print(f"localise_layouts_{task}_{name}_cm={float(np.median(err)) * 100:.2f}")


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
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--demos", type=Path, nargs="+", help="held-out demo datasets")
    src.add_argument("--layouts", type=Path, nargs="+", help="held-out rendered layout files")
    p.add_argument("--every", type=int, default=4, help="use every N-th frame")
    p.add_argument("--hand-probe", action="store_true",
                   help="also fit a linear probe from the keypoint coordinates to the TCP")
    p.add_argument("--camera-axes", action="store_true",
                   help="also split each error along the scene camera's depth, right and up")
    p.add_argument("--context-probe", action="store_true",
                   help="also fit a ridge probe from the head's learned context to point - TCP")
    p.add_argument("--by-hand", action="store_true",
                   help="also bin each error by the TCP's xy distance to the point")
    args = p.parse_args()
    if args.every < 1:
        p.error(f"--every must be at least 1, got {args.every}")
    torch.set_num_threads(1)
    if args.layouts:
        on_layouts(args.checkpoint, args.layouts)
        return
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
        if args.by_hand:
            by_hand(task, pred[rows], truth[rows], frames.tcp[rows])
        if args.context_probe:
            context_probe(task, frames, rows)
    if args.hand_probe:
        for task, (err, spread) in hand_probe(frames).items():
            print(f"localise_hand_probe_{task}_cm={err:.2f} spread_cm={spread:.2f}")


HAND_BINS = (0.0, 0.03, 0.06, 0.10, 0.20, np.inf)  # [m] TCP to point, xy


def by_hand(task: str, pred: np.ndarray, truth: np.ndarray, tcp: np.ndarray) -> None:
    """Print each point's median error per bin of its xy distance to the TCP."""
    for j, name in enumerate(POINT_NAMES.get(task, ())):
        err = np.linalg.norm(pred[:, j] - truth[:, j], axis=1)
        dist = np.linalg.norm(tcp[:, :2] - truth[:, j, :2], axis=1)
        cells = []
        for lo, hi in itertools.pairwise(HAND_BINS):
            sel = np.isfinite(err) & (dist >= lo) & (dist < hi)
            label = f"{lo * 100:.0f}-{'' if np.isinf(hi) else f'{hi * 100:.0f}'}cm"
            value = f"{float(np.median(err[sel])) * 100:.2f}" if sel.any() else "nan"
            cells.append(f"{label}={value} (n={int(sel.sum())})")
        print(f"localise_hand_{task}_{name} " + " ".join(cells))


def context_probe(task: str, frames: Frames, rows: np.ndarray, alpha: float = 1.0) -> None:
    """Print, per key point, the median |error| [cm] of a ridge probe from the head's learned
    context (standardised) to the point minus the TCP, two folds by episode, overall and with
    the TCP within 10 cm of the point in xy; beside it the auxiliary estimate's error there."""
    x = frames.learned[rows]
    x = (x - x.mean(0)) / (x.std(0) + 1e-6)
    ep, tcp = frames.episode[rows], frames.tcp[rows]
    for j, name in enumerate(POINT_NAMES.get(task, ())):
        y = frames.truth[rows, j] - tcp
        ok = np.isfinite(y).all(axis=1)
        err = np.full(len(y), np.nan)
        for train, test in GroupKFold(n_splits=2).split(x[ok], y[ok], ep[ok]):
            fit = Ridge(alpha=alpha).fit(x[ok][train], y[ok][train])
            err[np.flatnonzero(ok)[test]] = np.linalg.norm(fit.predict(x[ok][test]) - y[ok][test], axis=1)
        aux = np.linalg.norm(frames.pred[rows, j] - frames.truth[rows, j], axis=1)
        near = ok & (np.linalg.norm(y[:, :2], axis=1) < 0.10)
        print(f"localise_context_probe_{task}_{name}_cm={np.nanmedian(err) * 100:.2f} "
              f"near_cm={np.nanmedian(err[near]) * 100:.2f} aux_near_cm="
              f"{np.nanmedian(aux[near]) * 100:.2f} (n_near={int(near.sum())})")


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
