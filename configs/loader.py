"""Load and validate the YAML configs shipped under `configs/` (or a user's file).

Every config is a frozen pydantic model with `extra="forbid"`: an unknown key, a
wrong type or an out-of-range value is refused once, at load, with a
`ConfigError` naming the file and the dotted key. The CLIs turn that into exit
status 2 before any simulation step or robot motion.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    """Base of every config model: frozen, keyword-only, unknown keys refused."""

    model_config = ConfigDict(frozen=True, extra="forbid", strict=False, validate_default=True)


class ConfigError(ValueError):
    """A config file that cannot be used; the message names the file and key."""

    def __init__(self, path: Path | str, key: str, message: str) -> None:
        self.path = str(path)
        self.key = key
        self.message = message
        where = f"{self.path}: {key}" if key else self.path
        super().__init__(f"{where}: {message}")


def builtin_path(kind: str, name: str) -> Path:
    """Path of a shipped config, e.g. `builtin_path("tasks", "cup_on_table")`."""
    root = resources.files("vlaconf.configs")
    path = Path(str(root.joinpath(kind, f"{name}.yaml")))
    if not path.is_file():
        known = sorted(p.stem for p in Path(str(root.joinpath(kind))).glob("*.yaml"))
        raise ConfigError(path, "", f"no {kind} config named {name!r} (known: {', '.join(known)})")
    return path


def read_yaml(path: Path) -> dict[str, Any]:
    """Parse a YAML mapping; a missing file, a parse error or a non-mapping is a ConfigError."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read: {exc.strerror or exc}") from exc
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}" if mark is not None else "parse"
        raise ConfigError(path, where, f"invalid YAML: {exc}") from exc
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(path, "", f"expected a mapping at top level, got {type(data).__name__}")
    return data


def _dotted(loc: tuple[int | str, ...]) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def validate(model: type[M], data: dict[str, Any], path: Path | str) -> M:
    """Validate `data` against `model`; the first error becomes a ConfigError."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        key = _dotted(tuple(err["loc"]))
        msg = "unknown key" if err["type"] == "extra_forbidden" else f"{err['msg']} (got {err.get('input')!r})"
        more = len(exc.errors()) - 1
        if more:
            msg += f" [and {more} more error{'s' if more > 1 else ''}]"
        raise ConfigError(path, key, msg) from None


def load_model(model: type[M], path: Path) -> M:
    """Read the YAML file at `path` and validate it as `model`."""
    return validate(model, read_yaml(path), path)
