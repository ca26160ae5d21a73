"""The `Task` protocol: what a task adds to the scene, how it randomises and how it is judged.

A task is built in two phases: `build` adds its bodies to the `MjSpec` before
compilation; `bind` looks up ids in the compiled model. `randomize` runs at every
reset with the episode's seeded generator, `evaluate` every control step (so the
first-success step is known), `privileged` gives scripted experts the object
state they read (copied, so it can leave the lock). `layout_variant` sets, for a rendered
layout only (`policies/vla_layouts.py`), a seeded articulated state that episodes pass
through but a reset never draws (the duck's open lid), positions only, no physics.
"""

from __future__ import annotations

from typing import Protocol

import mujoco
import numpy as np

from vlaconf.sim.scene_handles import SceneHandles
from vlaconf.sim.task_config import BaseTaskConfig


class TaskStatus(Protocol):
    @property
    def success(self) -> bool: ...


class Task(Protocol):
    @property
    def config(self) -> BaseTaskConfig: ...

    def build(self, spec: mujoco.MjSpec) -> None: ...

    def bind(self, model: mujoco.MjModel, handles: SceneHandles) -> None: ...

    def randomize(self, data: mujoco.MjData, rng: np.random.Generator) -> None: ...

    def evaluate(self, data: mujoco.MjData) -> TaskStatus: ...

    def privileged(self, data: mujoco.MjData) -> dict[str, np.ndarray]: ...

    def layout_variant(self, data: mujoco.MjData, rng: np.random.Generator) -> None: ...
