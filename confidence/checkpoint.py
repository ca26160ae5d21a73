"""Estimator checkpoints: one safetensors file whose metadata holds a JSON header.

Header (JSON string under the metadata key "vlaconf"):
  format: "vlaconf-estimator"; format_version: 1;
  head: every HeadConfig field (feature dims, K = step_horizon, d = coin_dim, ...);
  train: every TrainConfig field; feature_layer: trunk layer of the tap or null;
  normalisation: {"input_mean": [D], "input_std": [D], "prior_mean": [d] | null,
                  "prior_std": [d] | null};
  calibration: {"pre": {"a", "b"} | null, "online": {"a", "b"} | null,
                "aggregate": "mean" | "max"}.
Tensors: the state dict of `VLAConfNet` without its normalisation buffers.
Every load error names the field (header key or tensor name) that is wrong.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from .config import Calibration, HeadConfig, PlattParams, TrainConfig
from .model import VLAConfNet

FORMAT = "vlaconf-estimator"
FORMAT_VERSION = 1
_META_KEY = "vlaconf"
_NORM_BUFFERS = {
    "in_mean": "input_mean",
    "in_std": "input_std",
    "prior_mean": "prior_mean",
    "prior_std": "prior_std",
}


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded; the message names the offending field."""


@dataclass(frozen=True, kw_only=True)
class Checkpoint:
    """A loaded estimator: network (eval mode), configs and calibration."""

    net: VLAConfNet
    train: TrainConfig
    calibration: Calibration
    feature_layer: int | None = None


def save(ckpt: Checkpoint, path: str | Path) -> None:
    """Write `ckpt` to `path` (one .safetensors file)."""
    net = ckpt.net
    state = {
        k: v.detach().contiguous().clone()
        for k, v in net.state_dict().items()
        if k not in _NORM_BUFFERS
    }
    norm: dict[str, Any] = {name: None for name in _NORM_BUFFERS.values()}
    for buf, name in _NORM_BUFFERS.items():
        if hasattr(net, buf):
            norm[name] = [float(x) for x in getattr(net, buf).tolist()]
    header = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "head": asdict(net.cfg),
        "train": asdict(ckpt.train),
        "feature_layer": ckpt.feature_layer,
        "normalisation": norm,
        "calibration": asdict(ckpt.calibration),
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(path), metadata={_META_KEY: json.dumps(header)})


def _require(obj: dict[str, Any], key: str, where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise CheckpointError(f"checkpoint header is missing field '{where}{key}'")
    return obj[key]


def _dataclass_from(cls: Any, obj: Any, where: str) -> Any:
    if not isinstance(obj, dict):
        raise CheckpointError(f"checkpoint header field '{where}' must be an object")
    kwargs = {}
    for f in fields(cls):
        if f.name not in obj:
            raise CheckpointError(f"checkpoint header is missing field '{where}.{f.name}'")
        kwargs[f.name] = obj[f.name]
    unknown = set(obj) - set(kwargs)
    if unknown:
        raise CheckpointError(f"checkpoint header has unknown field '{where}.{sorted(unknown)[0]}'")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint header field '{where}': {exc}") from exc


def _platt(obj: Any, where: str) -> PlattParams | None:
    if obj is None:
        return None
    return _dataclass_from(PlattParams, obj, where)  # type: ignore[no-any-return]


def read_header(path: str | Path) -> dict[str, Any]:
    """The JSON header of a checkpoint, with format and version checked."""
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
    except FileNotFoundError:
        raise
    except Exception as exc:  # safetensors raises its own error types
        raise CheckpointError(f"{path}: not a safetensors checkpoint ({exc})") from exc
    if _META_KEY not in meta:
        raise CheckpointError(
            f"{path}: checkpoint header is missing field '{_META_KEY}' (metadata)"
        )
    header: dict[str, Any] = json.loads(meta[_META_KEY])
    if _require(header, "format", "") != FORMAT:
        raise CheckpointError(
            f"{path}: field 'format' is {header['format']!r}, expected {FORMAT!r}"
        )
    version = _require(header, "format_version", "")
    if version != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: field 'format_version' is {version!r}, this build reads {FORMAT_VERSION}"
        )
    return header


def _load_norm(net: VLAConfNet, norm: Any) -> None:
    for buf, name in _NORM_BUFFERS.items():
        if not hasattr(net, buf):
            continue
        values = _require(norm, name, "normalisation.")
        target = getattr(net, buf)
        if not isinstance(values, list) or len(values) != target.numel():
            got = len(values) if isinstance(values, list) else type(values).__name__
            raise CheckpointError(
                f"checkpoint field 'normalisation.{name}' has length {got}, "
                f"expected {target.numel()}"
            )
        target.copy_(torch.tensor(values, dtype=torch.float32))


def load(path: str | Path) -> Checkpoint:
    """Load and validate a checkpoint; raises CheckpointError naming the bad field."""
    header = read_header(path)
    head = _dataclass_from(HeadConfig, _require(header, "head", ""), "head")
    train = _dataclass_from(TrainConfig, _require(header, "train", ""), "train")
    cal = _require(header, "calibration", "")
    calibration = Calibration(
        pre=_platt(_require(cal, "pre", "calibration."), "calibration.pre"),
        online=_platt(_require(cal, "online", "calibration."), "calibration.online"),
        aggregate=_require(cal, "aggregate", "calibration."),
    )
    if calibration.aggregate not in ("mean", "max"):
        raise CheckpointError(
            f"checkpoint field 'calibration.aggregate' is {calibration.aggregate!r}"
        )
    net = VLAConfNet(head)
    expected = {k: v for k, v in net.state_dict().items() if k not in _NORM_BUFFERS}
    with safe_open(str(path), framework="pt") as f:
        present = set(f.keys())
        for name, ref in expected.items():
            if name not in present:
                raise CheckpointError(f"{path}: tensor '{name}' is missing")
            t = f.get_tensor(name)
            if tuple(t.shape) != tuple(ref.shape):
                raise CheckpointError(
                    f"{path}: tensor '{name}' has shape {tuple(t.shape)}, expected "
                    f"{tuple(ref.shape)} from the header's 'head' fields"
                )
            expected[name] = t
        extra = present - set(expected)
        if extra:
            raise CheckpointError(
                f"{path}: unexpected tensor '{sorted(extra)[0]}' for this 'head' config"
            )
    with torch.no_grad():
        net.load_state_dict(expected, strict=False)
        _load_norm(net, _require(header, "normalisation", ""))
    net.eval()
    layer = header.get("feature_layer")
    return Checkpoint(net=net, train=train, calibration=calibration, feature_layer=layer)
