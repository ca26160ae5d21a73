"""Hand a trained head the predicted key points and the raw proprio, without retraining it.

`VLAConfig.aux_in_context` appends the auxiliary head's key points (normalised, world frame)
and the normalised proprio (joints, width, TCP pose and lag) to the flow head's context, so
the head can form "key point minus TCP" from coordinates instead of recovering both from
embeddings. It widens the head's first linear layer, which a checkpoint trained without it
does not have. `add_context` writes a copy of such a checkpoint with that layer widened by
zero columns: the copy computes exactly what the original did (the new inputs are
multiplied by zero) until `vlaconf-policy train --resume` trains the new columns. Its train
state is padded the same way, AdamW moments of the new columns at zero, so the resume goes
on with the run's optimiser state and weight average.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import torch
from safetensors.torch import save_file

from .vla_checkpoint import (
    _META_KEY,
    VLACheckpoint,
    VLACheckpointError,
    _header,
    load,
    save,
    train_state_path,
)
from .vla_model import VLAModel

# The first linear layer of the flow head: input columns are [x_t | time | context].
_FIRST = "head.0.weight"


def _widened(t: torch.Tensor, extra: int) -> torch.Tensor:
    """(out, in) -> (out, in + extra): zero columns appended (the context's new tail)."""
    return torch.cat([t, t.new_zeros(t.shape[0], extra)], dim=1).contiguous()


def add_context(path: str | Path, out: str | Path) -> VLACheckpoint:
    """Write `out` (and its train state, where `path` has one): `path` with aux_in_context
    on and the head's first layer widened by zero columns. Raises `VLACheckpointError` for a
    model without key points, one that has the context already, or `out` == `path`."""
    path, out = Path(path), Path(out)
    if out.resolve() == path.resolve():
        raise VLACheckpointError(f"{out}: --out is the checkpoint being read; give another path")
    ckpt = load(path)
    cfg = ckpt.model.cfg
    if cfg.aux_in_context:
        raise VLACheckpointError(f"{path}: field 'model.aux_in_context': already true")
    if not cfg.aux_points:
        raise VLACheckpointError(f"{path}: field 'model.aux_points': 0, the head has no key "
                                 f"points to take (aux_in_context needs the auxiliary head)")
    extra = 3 * cfg.aux_points + cfg.state_dim
    wide = VLAModel(replace(cfg, aux_in_context=True))
    state = ckpt.model.state_dict()
    state[_FIRST] = _widened(state[_FIRST], extra)
    wide.load_state_dict(state)
    wide.eval()
    train = {**ckpt.train, "aux_in_context_from": {
        "checkpoint": str(path), "train_steps": ckpt.train.get("train_steps"),
        "columns": extra}}
    widened = VLACheckpoint(model=wide, vocab=ckpt.vocab, norm=ckpt.norm, camera=ckpt.camera,
                            record_size=ckpt.record_size, control_hz=ckpt.control_hz,
                            train=train, robot=ckpt.robot)
    src, dst = train_state_path(path), train_state_path(out)
    if src.is_file():
        _pad_train_state(src, dst, extra)
    else:  # a state left beside `out` by another run would not fit the copy's weights
        dst.unlink(missing_ok=True)
    save(widened, out)
    return widened


def _pad_train_state(src: Path, dst: Path, extra: int) -> None:
    """The train state at `src` with the head's first layer (optimised weights and both
    AdamW moments) widened by `extra` zero columns, written atomically to `dst`."""
    progress, tensors = _header(src)
    for key in ("param", "exp_avg", "exp_avg_sq"):
        name = f"{key}/{_FIRST}"
        if name in tensors:  # absent: a state from before weight averaging (no params)
            tensors[name] = _widened(tensors[name], extra)
    tmp = dst.with_name(dst.name + ".tmp")
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp),
              metadata={_META_KEY: json.dumps(progress)})
    tmp.replace(dst)
