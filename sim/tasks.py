"""Task registry: task name -> config model and task class.

One line per task in `_REGISTRY`; `load_task_config` validates a task YAML as
the model its `name` selects, `make_task` builds the task object for a world.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from vlaconf.configs.loader import ConfigError, read_yaml, validate
from vlaconf.sim.cup_on_table import CupOnTable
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
}


def task_names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def load_task_config(path: Path) -> BaseTaskConfig:
    data = read_yaml(path)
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
