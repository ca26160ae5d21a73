"""Tap a Hugging Face transformers backbone's hidden states in-process, as a `FeatureTap`.

A forward hook on one decoder (or encoder) block keeps that block's output: the residual
stream after block `layer` (1-based; 0 = the embeddings entering block 1, as in
`VLAConfig.tap_layer` and transformers' `hidden_states[layer]`; the last block's output
is before any final norm). Only the first forward inside `record()` is kept, the prefill
of `generate()`, which sees the whole prompt; later decode steps see one token each. So
the tap costs no extra forward pass: the policy's own forward fills it.

Image tokens are told from text tokens by a mask over the tapped sequence:
- `ImageTokenId`: input_ids == the image placeholder id (LLaVA, PaliGemma, Qwen-VL: the
  processor repeats the placeholder once per patch and the model fills those positions);
- `ImageTokenType`: an inputs[key] == value mask the processor returns (token-type ids);
- `ImageSpan`: the model splices `length` patch embeddings in at position `start` of the
  text sequence (OpenVLA / Prismatic: after BOS, start 1, 256 patches), so the tapped
  sequence is `length` longer than input_ids.
Language tokens are the remaining positions; the mask marks those the attention mask
keeps and `exclude_token_ids` / `exclude_ids_from` do not drop (e.g. OpenVLA's action-bin
ids, the last 256 of the Llama vocabulary). Batch size must be 1 (one observation).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from vlaconf.confidence.tap import BoolArray, FeatureTap, FloatArray

# Where the blocks of common backbones live, text models first (a VLM's vision tower has
# block lists too; the language model's are the ones VLAConf reads).
LAYER_PATHS = (
    "model.language_model.layers",  # LLaVA-style VLMs in transformers >= 4.52
    "language_model.model.layers",  # OpenVLA / Prismatic (a LlamaForCausalLM inside)
    "model.layers",  # Llama, Qwen, Mistral, Gemma causal LMs
    "layers",  # their bare base models
    "transformer.h",  # GPT-2
    "h",
    "encoder.layer",  # BERT / MiniLM
    "model.decoder.layers",
)


class HFTapError(RuntimeError):
    """The tap could not produce features for this forward (the message says why)."""


@dataclass(frozen=True, kw_only=True)
class ImageTokenId:
    token_id: int


@dataclass(frozen=True, kw_only=True)
class ImageTokenType:
    key: str  # e.g. "token_type_ids" or "mm_token_type_ids"
    value: int = 1


@dataclass(frozen=True, kw_only=True)
class ImageSpan:
    start: int
    length: int

    def __post_init__(self) -> None:
        if self.start < 0 or self.length < 1:
            raise ValueError(f"ImageSpan needs start >= 0 and length >= 1, got {self}")


ImageTokens = ImageTokenId | ImageTokenType | ImageSpan


@dataclass(frozen=True, kw_only=True)
class HFTapConfig:
    """layer: 0..n_blocks (0 = embeddings); layers_path: dotted path to the nn.ModuleList of
    blocks, None = the first of LAYER_PATHS the model has; image: None for a text-only model
    (the tap then has language states only)."""

    layer: int
    layers_path: str | None = None
    image: ImageTokens | None = None
    exclude_token_ids: tuple[int, ...] = ()
    exclude_ids_from: int | None = None


def find_layers(model: nn.Module, path: str | None) -> tuple[str, nn.ModuleList]:
    """The block list at `path`, or at the first known path; errors list what the model has."""
    for candidate in (path,) if path is not None else LAYER_PATHS:
        module: Any = model
        for part in candidate.split("."):
            module = getattr(module, part, None)
        if isinstance(module, nn.ModuleList):
            return candidate, module
    lists = [n for n, m in model.named_modules() if isinstance(m, nn.ModuleList)]
    wanted = repr(path) if path is not None else f"any of {', '.join(LAYER_PATHS)}"
    raise ValueError(f"{type(model).__name__} has no block list at {wanted}; its ModuleLists: "
                     f"{', '.join(lists) or 'none'} (set layers_path)")


def _hidden(value: Any) -> Tensor:
    """A block's output is a tensor (transformers 5) or a tuple starting with one."""
    out = value[0] if isinstance(value, tuple | list) else value
    if not isinstance(out, Tensor):
        raise HFTapError(f"the tapped block returned {type(out).__name__}, not hidden states")
    return out


class Recording:
    """Filled by the first forward inside `HiddenStateTap.record`; `features` reads it."""

    def __init__(self, tap: HiddenStateTap, inputs: Mapping[str, Any]):
        self._tap, self._inputs = tap, inputs
        self.hidden: Tensor | None = None
        self.forwards = 0

    @property
    def features(self) -> FeatureTap:
        if self.hidden is None:
            raise HFTapError("no forward pass of the model ran inside record()")
        return self._tap.split(self.hidden, self._inputs)


class HiddenStateTap:
    """Hooks `model`'s block `cfg.layer` once; use `record(inputs)` around each forward."""

    def __init__(self, model: nn.Module, cfg: HFTapConfig):
        self.cfg = cfg
        self.path, blocks = find_layers(model, cfg.layers_path)
        if not 0 <= cfg.layer <= len(blocks):
            raise ValueError(f"layer {cfg.layer} not in 0..{len(blocks)} ({self.path})")
        self._current: Recording | None = None
        if cfg.layer == 0:  # the embeddings: what enters the first block
            self._handle = blocks[0].register_forward_pre_hook(self._pre_hook, with_kwargs=True)
        else:
            self._handle = blocks[cfg.layer - 1].register_forward_hook(self._hook)

    def close(self) -> None:
        self._handle.remove()

    def _keep(self, hidden: Tensor) -> None:
        rec = self._current
        if rec is not None:
            rec.forwards += 1
            if rec.hidden is None:
                rec.hidden = hidden.detach()

    def _hook(self, _m: nn.Module, _args: Any, output: Any) -> None:
        self._keep(_hidden(output))

    def _pre_hook(self, _m: nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> None:
        self._keep(_hidden(args[0] if args else kwargs["hidden_states"]))

    @contextmanager
    def record(self, inputs: Mapping[str, Any]) -> Iterator[Recording]:
        """inputs: the model's keyword inputs (input_ids, attention_mask, and the key an
        `ImageTokenType` names). Not re-entrant: one recording at a time."""
        if self._current is not None:
            raise HFTapError("record() is already active")
        rec = Recording(self, inputs)
        self._current = rec
        try:
            yield rec
        finally:
            self._current = None

    def split(self, hidden: Tensor, inputs: Mapping[str, Any]) -> FeatureTap:
        """(1, T, D) states -> FeatureTap(visual (N_v, D), language (N_l, D), masks)."""
        ids = inputs.get("input_ids")
        if not isinstance(ids, Tensor) or ids.ndim != 2 or ids.shape[0] != 1:
            raise HFTapError("inputs need input_ids of shape (1, T): one observation per forward")
        if hidden.ndim != 3 or hidden.shape[0] != 1:
            raise HFTapError(f"tapped states have shape {tuple(hidden.shape)}, expected (1, T, D)")
        attn = inputs.get("attention_mask")
        ids = ids[0].cpu()
        valid = attn[0].bool().cpu() if isinstance(attn, Tensor) else torch.ones_like(ids, dtype=torch.bool)
        image, valid, excluded = self._align(ids, valid, self._excluded(ids), inputs, hidden.shape[1])
        states = hidden[0].float().cpu()
        lang = ~image
        has_image = bool(image.any())
        try:
            return FeatureTap(
                visual=states[image].numpy().copy() if has_image else None,
                visual_mask=valid[image].numpy().copy() if has_image else None,
                language=states[lang].numpy().copy(),
                language_mask=(valid & ~excluded)[lang].numpy().copy(), layer=self.cfg.layer)
        except ValueError as exc:
            raise HFTapError(f"tapped layer {self.cfg.layer}: {exc}") from exc

    def _excluded(self, ids: Tensor) -> Tensor:
        out = torch.zeros_like(ids, dtype=torch.bool)
        if self.cfg.exclude_token_ids:
            out |= torch.isin(ids, torch.tensor(self.cfg.exclude_token_ids))
        if self.cfg.exclude_ids_from is not None:
            out |= ids >= self.cfg.exclude_ids_from
        return out

    def _align(self, ids: Tensor, valid: Tensor, excluded: Tensor, inputs: Mapping[str, Any],
               t: int) -> tuple[Tensor, Tensor, Tensor]:
        """(image, valid, excluded) masks over the tapped sequence of length t; exclusions
        apply to text tokens only."""
        spec, n = self.cfg.image, ids.shape[0]
        if isinstance(spec, ImageSpan):
            if t != n + spec.length or spec.start > n:
                raise HFTapError(f"ImageSpan({spec.start}, {spec.length}): tapped sequence has {t} "
                                 f"tokens, input_ids {n}: the model did not splice "
                                 f"{spec.length} patches in")
            image = torch.zeros(t, dtype=torch.bool)
            image[spec.start: spec.start + spec.length] = True
            a, k = spec.start, spec.length
            return (image, torch.cat([valid[:a], torch.ones(k, dtype=torch.bool), valid[a:]]),
                    torch.cat([excluded[:a], torch.zeros(k, dtype=torch.bool), excluded[a:]]))
        if t != n:
            raise HFTapError(f"tapped sequence has {t} tokens, input_ids {n} (a model that "
                             "splices patches in needs ImageSpan)")
        if spec is None:
            image = torch.zeros(t, dtype=torch.bool)
        elif isinstance(spec, ImageTokenId):
            image = ids == spec.token_id
        else:
            types = inputs.get(spec.key)
            if not isinstance(types, Tensor) or tuple(types.shape) != (1, t):
                raise HFTapError(f"ImageTokenType needs inputs[{spec.key!r}] of shape (1, {t})")
            image = types[0].cpu() == spec.value
        return image, valid, excluded & ~image


def mean_pool(states: FloatArray, mask: BoolArray | None) -> FloatArray:
    """Masked mean over tokens: (N, D) -> (D,) float32 (a sentence encoder's embedding)."""
    m = np.ones(len(states), bool) if mask is None else mask
    return np.asarray(states[m].mean(axis=0), np.float32)
