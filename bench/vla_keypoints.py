"""Built-in VLA: can the keypoint path alone learn to place the key points, and does it generalise?

    python bench/vla_keypoints.py --demos DIR [DIR ...] [--layouts FILE ...] \
        --eval-demos DIR [DIR ...] [--eval-layouts FILE ...] [--steps 800] [--batch 64] \
        [--dilations 1] [--coarse-dilations 1 2 4] [--no-train-demos] [--seed 0] [--threads 1]

Trains a fresh model's keypoint stem, maps and auxiliary head only (`VLAModel.locate`, no
trunk, no flow head) with `key_point_loss` on the training demos' frames and/or rendered
layouts (`vlaconf-policy layouts`), `--batch` of each per step, then prints per evaluation
source, task and key point `keypoints_<source>_<task>_<point>_cm=<median error [cm]>` and
`keypoints_<source>_<task>_<point>_spread_cm=` (the median distance of the point from its
mean over those frames: the error of predicting the mean, so an error at the spread means
nothing was learnt). Sources: `train_layouts` (the layouts it trained on), `eval_layouts`,
`eval_demos`. The demos fit the normaliser (as in training) even with `--no-train-demos`.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch
from rich.progress import Progress

from vlaconf.policies.vla_data import load_demos
from vlaconf.policies.vla_layouts import LayoutBatcher, Layouts
from vlaconf.policies.vla_model import VLAConfig, VLAModel, key_point_loss
from vlaconf.policies.vla_targets import ChunkSpace, Normaliser, image_tensor
from vlaconf.policies.vla_train import chunk_kinematics, native_bf16
from vlaconf.sim.key_points import POINT_NAMES


@torch.inference_mode()
def report(model: VLAModel, norm: Normaliser, name: str, frames: npt.NDArray[np.uint8],
           env: npt.NDArray[np.float32], tasks: npt.NDArray[np.str_]) -> None:
    assert norm.env_mean is not None and norm.env_std is not None
    pred = torch.cat([model.locate(image_tensor(frames[i: i + 128])).float()
                      for i in range(0, len(frames), 128)]).numpy()
    pred = (pred * norm.env_std + norm.env_mean).reshape(len(frames), -1, 3)
    truth = env.reshape(len(frames), -1, 3)
    for task in sorted(set(tasks.tolist())):
        rows = tasks == task
        for j, point in enumerate(POINT_NAMES[task]):
            t = truth[rows, j]
            err = np.median(np.linalg.norm(pred[rows, j] - t, axis=1)) * 100
            spread = np.median(np.linalg.norm(t - t.mean(0), axis=1)) * 100
            print(f"keypoints_{name}_{task}_{point}_cm={err:.2f}")
            print(f"keypoints_{name}_{task}_{point}_spread_cm={spread:.2f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--demos", type=Path, nargs="+", required=True)
    p.add_argument("--layouts", type=Path, nargs="*", default=[])
    p.add_argument("--eval-demos", type=Path, nargs="*", default=[])
    p.add_argument("--eval-layouts", type=Path, nargs="*", default=[])
    p.add_argument("--no-train-demos", action="store_true", help="train on the layouts alone")
    p.add_argument("--steps", type=int, default=800)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--dilations", type=int, nargs="+", default=[1])
    p.add_argument("--coarse-dilations", type=int, nargs="+", default=[],
                   help="the keypoint stem's half-size branch (VLAConfig.keypoint_coarse_dilations)")
    p.add_argument("--every", type=int, default=4, help="evaluate every N-th demo frame")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    if a.no_train_demos and not a.layouts:
        raise SystemExit("--no-train-demos needs --layouts (nothing to train on)")
    if a.steps < 1 or a.batch < 1 or a.every < 1:
        raise SystemExit("--steps, --batch and --every must be >= 1")
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    cfg = VLAConfig(keypoint_dilations=tuple(a.dilations),
                    keypoint_coarse_dilations=tuple(a.coarse_dilations))
    demos = load_demos(a.demos, cfg.input_size)
    if demos.env is None or not np.isfinite(demos.env).any():
        raise SystemExit(f"{a.demos}: no observation.environment_state key points to train on")
    norm = Normaliser.fit(demos, cfg.chunk, space=ChunkSpace(demos, cfg.chunk,
                                                              chunk_kinematics(cfg, demos.robot)))
    lay = Layouts.concat([Layouts.load(f) for f in a.layouts]) if a.layouts else None
    extra = sorted(set(lay.tasks.tolist()) - set(demos.tasks)) if lay is not None else []
    if extra:
        raise SystemExit(f"layouts of tasks the demos lack: {extra} (the normaliser has no "
                         "statistics for their key points)")
    layer = None if lay is None else LayoutBatcher(lay, norm.norm_env(lay.env),
                                                   input_size=cfg.input_size)
    model = VLAModel(cfg)
    assert model.keypoint_stem is not None and model.keypoint_maps is not None
    assert model.aux_head is not None
    params = [*model.keypoint_stem.parameters(), *model.keypoint_maps.parameters(),
              *model.aux_head.parameters(),
              *(model.keypoint_coarse.parameters() if model.keypoint_coarse is not None else ())]
    opt = torch.optim.AdamW(params, lr=1e-3)
    rng = np.random.default_rng(a.seed)
    bf16 = native_bf16()  # as training decides it
    t0 = time.perf_counter()
    with Progress() as bar:
        job = bar.add_task("keypoint path", total=a.steps)
        for _ in range(a.steps):
            loss = torch.zeros(())
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                if not a.no_train_demos:
                    idx = rng.integers(0, len(demos), a.batch)
                    env = torch.from_numpy(norm.norm_env(demos.env[idx]))
                    loss = loss + key_point_loss(model.locate(image_tensor(demos.frames[idx])), env)
                if layer is not None:
                    img, env = layer.batch(rng, a.batch)
                    loss = loss + key_point_loss(model.locate(img), env)
            opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            bar.update(job, advance=1, description=f"keypoint path loss {float(loss.detach()):.3f}")
    print(f"keypoints_train_s={time.perf_counter() - t0:.0f} keypoints_final_loss={float(loss.detach()):.4f}")
    model.eval()
    if lay is not None:
        report(model, norm, "train_layouts", lay.frames[::4], lay.env[::4], lay.tasks[::4])
    if a.eval_layouts:
        ev = Layouts.concat([Layouts.load(f) for f in a.eval_layouts])
        report(model, norm, "eval_layouts", ev.frames, ev.env, ev.tasks)
    if a.eval_demos:
        held = load_demos(a.eval_demos, cfg.input_size)
        assert held.env is not None
        idx = np.arange(0, len(held), a.every)
        report(model, norm, "eval_demos", held.frames[idx], held.env[idx], held.step_tasks()[idx])


if __name__ == "__main__":
    main()
