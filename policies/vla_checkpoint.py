"""Checkpoints of the built-in VLA: one safetensors file whose metadata holds a JSON header.

Header (JSON string under metadata key "vlaconf"):
  format: "vlaconf-vla"; format_version: 1; model: every `VLAConfig` field;
  vocab: the word list (ids in order); normalisation: `Normaliser` fields;
  camera: the dataset video key the model was trained on; record_size: [W, H] frames were
  stored at before the resize to image_size; control_hz; robot: the demos' robot_type
  (default "fr3"); train: provenance (command, seed, demos, steps, samples, minutes).
Tensors: the `VLAModel` state dict (float32).
Training state for `--resume` lives beside it in `<ckpt>.train.safetensors` (AdamW moments
under "exp_avg/<param>", "exp_avg_sq/<param>", the optimiser's own weights under
"param/<param>", header {"step", "samples", "elapsed_s", "ema_updates"}). With weight
averaging (`TrainConfig.ema`) the checkpoint holds the averaged weights and the train state
the raw ones; `raw_checkpoint` writes the raw ones as a checkpoint of their own.
Every load error names the field (header key or tensor name) that is wrong.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from .vla_model import VLAConfig, VLAModel
from .vla_targets import Normaliser
from .vla_vocab import Vocab

FORMAT = "vlaconf-vla"
FORMAT_VERSION = 1
_META_KEY = "vlaconf"


class VLACheckpointError(ValueError):
    """A checkpoint that cannot be loaded; the message names the offending field."""


@dataclass
class VLACheckpoint:
    model: VLAModel
    vocab: Vocab
    norm: Normaliser
    camera: str
    record_size: tuple[int, int]
    control_hz: float
    train: dict[str, Any] = field(default_factory=dict)
    # The demos' robot_type: the arm whose kinematics a tcp_delta model's chunks need.
    robot: str = "fr3"


def save(ckpt: VLACheckpoint, path: str | Path) -> None:
    """Write atomically (temporary file, then rename)."""
    path = Path(path)
    header = {"format": FORMAT, "format_version": FORMAT_VERSION,
              "model": ckpt.model.cfg.to_json(), "vocab": ckpt.vocab.words,
              "normalisation": ckpt.norm.to_json(), "camera": ckpt.camera,
              "record_size": list(ckpt.record_size), "control_hz": ckpt.control_hz,
              "robot": ckpt.robot, "train": ckpt.train}
    state = {k: v.detach().float().contiguous().clone()
             for k, v in ckpt.model.state_dict().items()}
    tmp = path.with_name(path.name + ".tmp")
    save_file(state, str(tmp), metadata={_META_KEY: json.dumps(header)})
    tmp.replace(path)


def _header(path: Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    if not path.is_file():
        raise VLACheckpointError(f"{path}: field '<file>': does not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    except Exception as exc:  # safetensors raises its own error types for a bad file
        raise VLACheckpointError(f"{path}: field '<file>': not a safetensors file ({exc})"
                                 ) from exc
    if _META_KEY not in meta:
        raise VLACheckpointError(f"{path}: field 'metadata.{_META_KEY}': missing")
    try:
        header = json.loads(meta[_META_KEY])
    except json.JSONDecodeError as exc:
        raise VLACheckpointError(f"{path}: field 'metadata.{_META_KEY}': bad JSON") from exc
    if not isinstance(header, dict):
        raise VLACheckpointError(f"{path}: field 'metadata.{_META_KEY}': not an object")
    return header, tensors


def _need(header: dict[str, Any], name: str, path: Path) -> Any:
    if name not in header:
        raise VLACheckpointError(f"{path}: field {name!r}: missing")
    return header[name]


def load(path: str | Path) -> VLACheckpoint:
    """Read and validate a checkpoint; the model is returned in eval mode."""
    path = Path(path)
    header, tensors = _header(path)
    if _need(header, "format", path) != FORMAT:
        raise VLACheckpointError(f"{path}: field 'format': {header['format']!r}, "
                                 f"expected {FORMAT!r}")
    if _need(header, "format_version", path) != FORMAT_VERSION:
        raise VLACheckpointError(f"{path}: field 'format_version': "
                                 f"{header['format_version']!r}, expected {FORMAT_VERSION}")
    try:
        cfg = VLAConfig.from_json(_need(header, "model", path))
    except (TypeError, ValueError) as exc:
        raise VLACheckpointError(f"{path}: field 'model': {exc}") from exc
    try:
        vocab = Vocab(list(_need(header, "vocab", path)))
    except ValueError as exc:
        raise VLACheckpointError(f"{path}: field 'vocab': {exc}") from exc
    if len(vocab) > cfg.vocab_size:
        raise VLACheckpointError(f"{path}: field 'vocab': {len(vocab)} words, model.vocab_size "
                                 f"is {cfg.vocab_size}")
    try:
        norm = Normaliser.from_json(_need(header, "normalisation", path), cfg.chunk,
                                    state_dim=cfg.state_dim, action_dim=cfg.action_dim)
    except ValueError as exc:
        raise VLACheckpointError(f"{path}: {exc}") from exc
    record = _need(header, "record_size", path)
    if not (isinstance(record, list) and len(record) == 2):
        raise VLACheckpointError(f"{path}: field 'record_size': {record!r}, expected [W, H]")
    model = VLAModel(cfg)
    expected = model.state_dict()
    for name, ref in expected.items():
        if name not in tensors:
            raise VLACheckpointError(f"{path}: field 'tensor {name}': missing")
        if tensors[name].shape != ref.shape:
            raise VLACheckpointError(f"{path}: field 'tensor {name}': shape "
                                     f"{tuple(tensors[name].shape)}, expected {tuple(ref.shape)}")
        if not torch.isfinite(tensors[name]).all():
            raise VLACheckpointError(f"{path}: field 'tensor {name}': non-finite values")
    extra = sorted(set(tensors) - set(expected))
    if extra:
        raise VLACheckpointError(f"{path}: field 'tensor {extra[0]}': unexpected")
    model.load_state_dict(tensors)
    model.eval()
    return VLACheckpoint(model=model, vocab=vocab, norm=norm,
                         camera=str(_need(header, "camera", path)),
                         record_size=(int(record[0]), int(record[1])),
                         control_hz=float(_need(header, "control_hz", path)),
                         train=dict(header.get("train", {})),
                         robot=str(header.get("robot", "fr3")))


def train_state_path(path: str | Path) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".train.safetensors")


def save_train_state(path: str | Path, opt: torch.optim.AdamW, model: VLAModel,
                     progress: dict[str, Any]) -> None:
    """AdamW moments and the values of every parameter of `model` (the optimised weights,
    not the average), by parameter name, plus `progress` as the header with each moment's
    AdamW step count (`adam_steps`: parameters trained in one stage of a two-stage run have
    their own, and those not updated yet have none)."""
    names = {id(p): n for n, p in model.named_parameters()}
    tensors: dict[str, torch.Tensor] = {f"param/{n}": p.detach().float().contiguous().clone()
                                        for n, p in model.named_parameters()}
    steps: dict[str, float] = {}
    for group in opt.param_groups:
        for p in group["params"]:
            st = opt.state.get(p, {})
            if "step" not in st:
                continue
            for key in ("exp_avg", "exp_avg_sq"):
                tensors[f"{key}/{names[id(p)]}"] = st[key].detach().contiguous().clone()
            steps[names[id(p)]] = float(st["step"])
    # adam_step: the one count that states before two-stage runs held, for older readers.
    progress = {**progress, "adam_steps": steps, "adam_step": max(steps.values(), default=0.0)}
    out = train_state_path(path)
    tmp = out.with_name(out.name + ".tmp")
    save_file(tensors, str(tmp), metadata={_META_KEY: json.dumps(progress)})
    tmp.replace(out)


def load_train_state(path: str | Path, opt: torch.optim.AdamW, model: VLAModel
                     ) -> dict[str, Any]:
    """Restore AdamW moments saved by `save_train_state`, and `model`'s optimised weights
    where the state has them (states written before weight averaging do not: there the
    checkpoint's weights are the optimised ones); returns the progress header."""
    src = train_state_path(path)
    progress, tensors = _header(src)
    _load_params(model, tensors, src)
    steps = progress.get("adam_steps")  # absent in states before two-stage runs: one count
    for name, p in model.named_parameters():
        if steps is not None and name not in steps:
            continue  # never updated (the trunk during stage one): AdamW starts it afresh
        step = torch.tensor(float(steps[name] if steps is not None
                                  else progress.get("adam_step", 0.0)))
        for key in ("exp_avg", "exp_avg_sq"):
            t = tensors.get(f"{key}/{name}")
            if t is None or t.shape != p.shape:
                raise VLACheckpointError(f"{src}: field 'tensor {key}/{name}': missing or "
                                         f"wrong shape")
        opt.state[p] = {"step": step.clone(), "exp_avg": tensors[f"exp_avg/{name}"].clone(),
                        "exp_avg_sq": tensors[f"exp_avg_sq/{name}"].clone()}
    return progress


def _load_params(model: VLAModel, tensors: dict[str, torch.Tensor], src: Path) -> bool:
    """Copy the `param/<name>` tensors into `model`; False where the state holds none."""
    if not any(k.startswith("param/") for k in tensors):
        return False
    with torch.no_grad():
        for name, p in model.named_parameters():
            t = tensors.get(f"param/{name}")
            if t is None or t.shape != p.shape:
                raise VLACheckpointError(f"{src}: field 'tensor param/{name}': missing or "
                                         f"wrong shape")
            p.copy_(t)
    return True


def raw_checkpoint(path: str | Path, out: str | Path) -> VLACheckpoint:
    """Write the optimised (not averaged) weights of the run that wrote `path` to `out`,
    from its train state, with the same header; `train.weights` says "raw"."""
    path, out = Path(path), Path(out)
    if out.resolve() == path.resolve():  # would replace the averaged weights it reads
        raise VLACheckpointError(f"{out}: --out is the checkpoint being read; give another path")
    ckpt = load(path)
    src = train_state_path(path)
    _, tensors = _header(src)
    if not _load_params(ckpt.model, tensors, src):
        raise VLACheckpointError(f"{src}: field 'tensor param/*': missing (a train state "
                                 f"from before weight averaging: its checkpoint is raw)")
    ckpt.train = {**ckpt.train, "weights": "raw"}
    save(ckpt, out)
    return ckpt
