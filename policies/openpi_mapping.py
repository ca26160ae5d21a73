"""How a project `Observation` and `PolicyOutput` map onto openpi's request and reply maps.

Request (client -> server), the keys of openpi's DROID example (Franka, 15 Hz) by default:
  images[camera] -> e.g. "observation/exterior_image_1_left": (H, W, 3) uint8 RGB
  "observation/joint_position": (7,) float64 [rad], measured q
  "observation/gripper_position": (1,) float64 in [0, 1], 0 = open, 1 = closed
      (DROID's convention; = 1 - width / gripper_max_width_m for the Franka hand)
  "prompt": str, the instruction
  "vlaconf/observation" (optional): what DROID's keys lose, so a project policy served by
      `vlaconf-policy serve` sees the same Observation: dq (7,), gripper_width [m],
      gripper_command, step, timestamp [s], commanded_q (7,) or absent, seed, new_episode.
      A stock openpi server ignores it (its input transforms pick their own keys).
Reply (server -> client):
  "actions": (H, 8) float; columns q1..q7 and gripper closure in [0, 1]; the joint columns
      are absolute targets [rad] ("joint_position") or DROID's normalised joint velocities
      ("joint_velocity", integrated by the client, see `joint_targets`);
  "vlaconf/features" (the documented feature key): a map with "visual" (N_v, D) or (D,)
      float32, "visual_mask" (N_v,) bool, "language" (N_l, D) or (D,) float32,
      "language_mask" (N_l,) bool, "layer" int; each optional, at least one of
      visual/language; masks True = valid token;
  "server_timing", "policy_timing": openpi's timing maps (`openpi_wire.reply_timing`).
"""

from __future__ import annotations

from typing import Annotated, Any

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import Field

from vlaconf.confidence.tap import FeatureTap
from vlaconf.configs.loader import StrictModel

from .base import ACTION_DIM, Observation
from .openpi_wire import MalformedReplyError, MissingFeaturesError, RequestError

F64 = npt.NDArray[np.float64]

FEATURES_HELP = (
    "the server must add to every reply a map under {key!r} with the frozen backbone's "
    "token states of the same forward pass: 'visual' float32 (N_v, D) and 'language' float32 "
    "(N_l, D) (or pooled (D,)), optional 'visual_mask'/'language_mask' bool (N, ) with True = "
    "valid token, and 'layer' int (in openpi: return them from the model next to the actions "
    "and keep the key in the policy's output transform, e.g. DroidOutputs); or set "
    "require_features: false to run without the estimator"
)


class OpenPIKeys(StrictModel):
    """Key names of the request and reply maps (defaults: openpi's DROID example)."""

    # Project camera name -> request key. DROID feeds one exterior and the wrist camera.
    images: dict[str, str] = Field(default_factory=lambda: {
        "scene": "observation/exterior_image_1_left", "wrist": "observation/wrist_image_left"})
    joint_position: str = "observation/joint_position"
    gripper_position: str = "observation/gripper_position"
    prompt: str = "prompt"
    # The project's extra observation fields; None sends none (a strict server).
    extras: str | None = "vlaconf/observation"
    actions: str = "actions"
    features: str = "vlaconf/features"


class GripperConvention(StrictModel):
    # Franka hand: 0.08 m fully open. DROID's gripper_position is 0 open .. 1 closed.
    max_width_m: Annotated[float, Field(gt=0, le=0.5)] = 0.08


def resize_with_pad(img: npt.NDArray[np.uint8], width: int, height: int) -> npt.NDArray[np.uint8]:
    """Fit inside (width, height) keeping the aspect ratio (bilinear), zero-pad centred: what
    openpi's `image_tools.resize_with_pad` gives its DROID clients."""
    h, w = img.shape[:2]
    scale = min(width / w, height / h)
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    fitted = np.asarray(cv2.resize(img, (nw, nh), interpolation=cv2.INTER_LINEAR), np.uint8)
    out = np.zeros((height, width, 3), np.uint8)
    top, left = (height - nh) // 2, (width - nw) // 2
    out[top: top + nh, left: left + nw] = fitted
    return out


def prepare_image(img: npt.NDArray[np.uint8], mode: str, size: tuple[int, int]
                  ) -> npt.NDArray[np.uint8]:
    """mode "pad": `resize_with_pad`; "area": INTER_AREA to exactly size (aspect not kept, the
    built-in VLA's training path); "none": as captured. size = (W, H)."""
    if mode == "none" or img.shape[:2] == (size[1], size[0]):
        return np.ascontiguousarray(img)
    if mode == "pad":
        return resize_with_pad(img, *size)
    return np.asarray(cv2.resize(img, size, interpolation=cv2.INTER_AREA), np.uint8)


def gripper_position(width_m: float, grip: GripperConvention) -> float:
    return float(np.clip(1.0 - width_m / grip.max_width_m, 0.0, 1.0))


def to_request(obs: Observation, keys: OpenPIKeys, grip: GripperConvention, *, image_mode: str,
               image_size: tuple[int, int], seed: int, new_episode: bool) -> dict[str, Any]:
    """The request map for one observation; a camera the keys name must be in obs.images."""
    req: dict[str, Any] = {}
    for camera, key in keys.images.items():
        if camera not in obs.images:
            raise RequestError(f"openpi keys.images names camera {camera!r} for {key!r}, but the "
                               f"observation has {sorted(obs.images)}")
        req[key] = prepare_image(obs.images[camera], image_mode, image_size)
    req[keys.joint_position] = np.asarray(obs.q, np.float64)
    req[keys.gripper_position] = np.array([gripper_position(obs.gripper_width, grip)])
    req[keys.prompt] = obs.instruction
    if keys.extras is not None:
        extra: dict[str, Any] = {
            "dq": np.asarray(obs.dq, np.float64), "gripper_width": float(obs.gripper_width),
            "gripper_command": float(obs.gripper_command), "step": int(obs.step),
            "timestamp": float(obs.timestamp), "seed": int(seed), "new_episode": new_episode}
        if obs.commanded_q is not None:
            extra["commanded_q"] = np.asarray(obs.commanded_q, np.float64)
        req[keys.extras] = extra
    return req


def _vector(value: Any, n: int, where: str) -> F64:
    try:
        arr = np.asarray(value, dtype=np.float64) if isinstance(value, np.ndarray | list) else None
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != (n,) or not np.isfinite(arr).all():
        got = getattr(value, "shape", type(value).__name__)
        raise RequestError(f"request key {where!r}: expected {n} finite numbers, got {got}")
    return arr


def _image(value: Any, key: str) -> npt.NDArray[np.uint8]:
    if not (isinstance(value, np.ndarray) and value.dtype == np.uint8 and value.ndim == 3
            and value.shape[2] == 3):
        got = (value.dtype, value.shape) if isinstance(value, np.ndarray) else type(value).__name__
        raise RequestError(f"request key {key!r}: expected an (H, W, 3) uint8 RGB image, got {got}")
    return value


def _extras(req: dict[str, Any], keys: OpenPIKeys) -> dict[str, Any]:
    extra = req.get(keys.extras) if keys.extras is not None else None
    if extra is None:
        return {}
    if not isinstance(extra, dict):
        raise RequestError(f"request key {keys.extras!r}: expected a map, got {type(extra).__name__}")
    return extra


def from_request(req: Any, keys: OpenPIKeys, grip: GripperConvention, *, step: int,
                 timestamp: float) -> tuple[Observation, dict[str, Any]]:
    """The server side: a request map -> (Observation, its extras). Without extras, dq is zero,
    the width comes from gripper_position, and step/timestamp are the server's own counts."""
    if not isinstance(req, dict):
        raise RequestError(f"request: expected a map, got {type(req).__name__}")
    for key in (keys.joint_position, keys.gripper_position, keys.prompt):
        if key not in req:
            raise RequestError(f"request: key {key!r} missing (have {sorted(map(str, req))})")
    prompt = req[keys.prompt]
    prompt = prompt.decode() if isinstance(prompt, bytes) else prompt
    if not isinstance(prompt, str):
        raise RequestError(f"request key {keys.prompt!r}: expected a string")
    q = _vector(req[keys.joint_position], 7, keys.joint_position)
    gpos = float(_vector(np.atleast_1d(req[keys.gripper_position]), 1, keys.gripper_position)[0])
    extra = _extras(req, keys)
    xkey = f"{keys.extras}."
    images = {cam: _image(req[key], key) for cam, key in keys.images.items() if key in req}
    cq = extra.get("commanded_q")
    try:
        width = float(extra.get("gripper_width", (1.0 - gpos) * grip.max_width_m))
        command = float(extra.get("gripper_command", gpos))
        step, timestamp = int(extra.get("step", step)), float(extra.get("timestamp", timestamp))
    except (TypeError, ValueError) as exc:
        raise RequestError(f"request key {keys.extras!r}: a scalar field is not a number ({exc})"
                           ) from exc
    obs = Observation(
        q=q, dq=_vector(extra["dq"], 7, xkey + "dq") if "dq" in extra else np.zeros(7),
        gripper_width=width, gripper_command=command, instruction=prompt, step=step,
        timestamp=timestamp, images=images,
        commanded_q=None if cq is None else _vector(cq, 7, xkey + "commanded_q"))
    return obs, extra


def joint_targets(actions: F64, q: F64, action_space: str, velocity_delta_rad: float) -> F64:
    """(H, 8) reply rows -> absolute joint targets [rad] and closure. "joint_velocity" is
    DROID's: row i is a normalised velocity v_i (scaled down by max|v_i| when that exceeds
    1, keeping its direction) moving the joints by v_i * velocity_delta_rad in one control
    step, so target_i = q + sum_{k <= i} delta_k, integrated from the observed q."""
    out = actions.copy()
    if action_space == "joint_velocity":
        v = actions[:, :7]
        scale = np.maximum(1.0, np.abs(v).max(axis=1, keepdims=True))
        out[:, :7] = q[None, :] + np.cumsum(v / scale * velocity_delta_rad, axis=0)
    out[:, 7] = np.clip(out[:, 7], 0.0, 1.0)
    return out


def parse_actions(reply: dict[str, Any], key: str, rows: int) -> F64:
    """The first `rows` rows of the reply's (H >= rows, 8) action array, finite, as float64."""
    if key not in reply:
        raise MalformedReplyError(f"reply: key {key!r} missing (have {sorted(map(str, reply))})")
    a = reply[key]
    if not isinstance(a, np.ndarray) or a.dtype.kind not in "fiu":
        raise MalformedReplyError(f"reply key {key!r}: expected a numeric array, got "
                                  f"{getattr(a, 'dtype', type(a).__name__)}")
    if a.ndim != 2 or a.shape[1] != ACTION_DIM or a.shape[0] < rows:
        raise MalformedReplyError(f"reply key {key!r}: expected shape (H >= {rows}, {ACTION_DIM}), "
                                  f"got {a.shape}")
    out = a[:rows].astype(np.float64)
    if not np.isfinite(out).all():
        bad = np.argwhere(~np.isfinite(out))[0]
        raise MalformedReplyError(f"reply key {key!r}: non-finite value at row {bad[0]}, "
                                  f"column {bad[1]}")
    return out


def _states(section: dict[str, Any], name: str, key: str) -> Any:
    value = section.get(name)
    if value is None:
        return None
    if not isinstance(value, np.ndarray):
        raise MalformedReplyError(f"reply key {key}.{name}: expected an array, got "
                                  f"{type(value).__name__}")
    if name.endswith("_mask"):
        if value.dtype != np.bool_:
            raise MalformedReplyError(f"reply key {key}.{name}: expected bool, got {value.dtype}")
        return value
    if value.dtype.kind != "f" or not np.isfinite(value).all():
        raise MalformedReplyError(f"reply key {key}.{name}: expected finite floats")
    return value.astype(np.float32)


def parse_features(reply: dict[str, Any], key: str, required: bool) -> FeatureTap:
    """The reply's feature map as a FeatureTap; absent: MissingFeaturesError (the message says
    what the server must add) or, when not required, an empty tap."""
    section = reply.get(key)
    if section is None:
        if required:
            raise MissingFeaturesError(f"reply has no {key!r} (keys: {sorted(map(str, reply))}): "
                                       + FEATURES_HELP.format(key=key))
        return FeatureTap.empty()
    if not isinstance(section, dict):
        raise MalformedReplyError(f"reply key {key!r}: expected a map, got {type(section).__name__}")
    layer = section.get("layer")
    if layer is not None and (isinstance(layer, bool) or not isinstance(layer, int | np.integer)):
        raise MalformedReplyError(f"reply key {key}.layer: expected an int, got {layer!r}")
    try:
        tap = FeatureTap(**{n: _states(section, n, key) for n in
                            ("visual", "visual_mask", "language", "language_mask")},
                         layer=None if layer is None else int(layer))
    except ValueError as exc:
        raise MalformedReplyError(f"reply key {key!r}: {exc}") from exc
    if tap.is_empty:
        raise MalformedReplyError(f"reply key {key!r}: neither 'visual' nor 'language' states; "
                                  + FEATURES_HELP.format(key=key))
    return tap


def features_to_wire(tap: FeatureTap) -> dict[str, Any]:
    """The server side of `parse_features` (only the fields the tap has)."""
    out: dict[str, Any] = {n: getattr(tap, n) for n in
                           ("visual", "visual_mask", "language", "language_mask")
                           if getattr(tap, n) is not None}
    if tap.layer is not None:
        out["layer"] = int(tap.layer)
    return out
