"""Scripted experts by task name (each reads privileged sim state; see `Observation.sim_state`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from vlaconf.policies.base import Policy
from vlaconf.policies.retime import Retimed
from vlaconf.policies.scripted_cup import ScriptedCupExpert
from vlaconf.policies.scripted_duck import ScriptedDuckExpert
from vlaconf.policies.scripted_towel import ScriptedTowelExpert
from vlaconf.sim.world import SimWorld

ExpertFactory = Callable[[SimWorld, Any, str], Policy]

_EXPERTS: dict[str, ExpertFactory] = {
    "cup_on_table": ScriptedCupExpert,
    "fold_towel": ScriptedTowelExpert,
    "duck_into_cooker": ScriptedDuckExpert,
}


def expert_tasks() -> tuple[str, ...]:
    return tuple(_EXPERTS)


def build_expert(world: SimWorld, ik_model: Any, tcp_frame: str) -> Policy:
    """The scripted expert of the world's task, its chunks re-timed inside the speeds and
    accelerations the arm driver delivers; `ik_model` is the arm's Pinocchio model."""
    name = world.task_config.name
    factory = _EXPERTS.get(name)
    if factory is None:
        raise ValueError(f"no scripted expert for task {name!r} (have: {', '.join(_EXPERTS)})")
    # 0.95: a margin for the servo's tracking overshoot.
    return Retimed(factory(world, ik_model, tcp_frame), dq_max=0.95 * world.arm.dq_max,
                   ddq_max=0.95 * world.arm.ddq_max)
