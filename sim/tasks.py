"""Task registry: task name -> config model and task class.

One line per task in `_REGISTRY`; `load_task_config` validates a task YAML as
the model its `name` selects, `make_task` builds the task object for a world.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from vlaconf.configs.loader import ConfigError, read_yaml, validate
from vlaconf.sim.cup_on_table import CupOnTable
from vlaconf.sim.duck_into_cooker import DuckIntoCooker, DuckIntoCookerConfig
from vlaconf.sim.fold_towel import FoldTowel, FoldTowelConfig
from vlaconf.sim.task_base import Task
from vlaconf.sim.task_config import BaseTaskConfig, CupOnTableConfig


@dataclass(frozen=True)
class TaskEntry:
    config: type[BaseTaskConfig]
    factory: Callable[[BaseTaskConfig], Task]


def _cup(config: BaseTaskConfig) -> Task:
    assert isinstance(config, CupOnTableConfig)
    return CupOnTable(config)


_REGISTRY: dict[str, TaskEntry] = {
    "cup_on_table": TaskEntry(CupOnTableConfig, _cup),
    "duck_into_cooker": TaskEntry(DuckIntoCookerConfig, DuckIntoCooker.from_config),
    "fold_towel": TaskEntry(FoldTowelConfig, FoldTowel.from_config),
}


def task_names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


STANDARD_SUITE = "standard"


def suite_names(task: str) -> tuple[str, ...]:
    """The shifted suites shipped for `task` (configs/suites/<task>/<suite>.yaml), standard first."""
    root = _suites_root() / task
    return (STANDARD_SUITE, *sorted(p.stem for p in root.glob("*.yaml")))


def _merge(base: dict[str, Any], overlay: dict[str, Any]) -> dict[str, Any]:
    """Overlay onto base: mappings merge key by key, everything else (lists too) replaces."""
    out = dict(base)
    for key, value in overlay.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _suites_root() -> Path:
    return Path(str(resources.files("vlaconf.configs").joinpath("suites")))


def load_task_config(path: Path, suite: str | None = None, *,
                     suites_root: Path | None = None) -> BaseTaskConfig:
    """Validate a task YAML, with a shifted suite's overlay merged on first if one is named.

    suites_root: where `<task>/<suite>.yaml` overlays live (default: the shipped configs).
    """
    data = read_yaml(path)
    if suite is not None and suite != STANDARD_SUITE:
        name = data.get("name")
        overlay_path = (suites_root or _suites_root()) / str(name) / f"{suite}.yaml"
        if not overlay_path.is_file():
            known = ", ".join(suite_names(str(name)))
            raise ConfigError(overlay_path, "", f"no suite {suite!r} for task {name!r} "
                                                f"(known: {known})")
        overlay = read_yaml(overlay_path)
        if "name" in overlay:
            raise ConfigError(overlay_path, "name", "a suite may not change the task name")
        data = _merge(data, overlay)
        path = overlay_path  # errors in merged values point at the suite that set them
    name = data.get("name")
    if not isinstance(name, str):
        raise ConfigError(path, "name", f"a task name is required (one of {', '.join(_REGISTRY)})")
    entry = _REGISTRY.get(name)
    if entry is None:
        raise ConfigError(path, "name", f"unknown task {name!r} (known: {', '.join(_REGISTRY)})")
    return validate(entry.config, data, path)


def make_task(config: BaseTaskConfig) -> Task:
    entry = _REGISTRY.get(config.name)
    if entry is None:
        raise ValueError(f"unknown task {config.name!r} (known: {', '.join(_REGISTRY)})")
    return entry.factory(config)
