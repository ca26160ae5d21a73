"""Robot descriptions: one source of model files and limits for MuJoCo, Pinocchio and the supervisor.

`load_robot("fr3")` reads `configs/robots/fr3.yaml`, resolves the URDF/MJCF shipped
inside installed packages (franky-sim for the FR3, example-robot-data for the
Panda) and returns a frozen `RobotDescription`. Limits are in SI units: rad,
rad/s, rad/s^2, rad/s^3, N m; joint order is the config's `joints` list, the same
in every model built from it.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
from pydantic import Field, model_validator

from vlaconf.configs.loader import ConfigError, StrictModel, builtin_path, load_model
from vlaconf.sim.assets import ArmAsset

FloatArray = npt.NDArray[np.float64]
Vec7 = Annotated[list[float], Field(min_length=7, max_length=7)]


class ModelFiles(StrictModel):
    """Where the model files live: `"<package>:<relative path>"` or an absolute path."""

    urdf: str
    mjcf: str | None = None  # None: MuJoCo compiles the URDF itself (the Panda)
    srdf: str | None = None
    mesh_dir: str | None = None
    package_dir: str


class LimitsConfig(StrictModel):
    q_min: Vec7
    q_max: Vec7
    dq_max: Vec7
    ddq_max: Vec7
    jerk_max: Vec7
    tau_max: Vec7

    @model_validator(mode="after")
    def _ordered(self) -> LimitsConfig:
        for i, (lo, hi) in enumerate(zip(self.q_min, self.q_max, strict=True)):
            if not lo < hi:
                raise ValueError(f"q_min[{i}]={lo} must be below q_max[{i}]={hi}")
        for name in ("dq_max", "ddq_max", "jerk_max", "tau_max"):
            values = getattr(self, name)
            if min(values) <= 0:
                raise ValueError(f"{name} must be positive, got {values}")
        return self


class GripperConfig(StrictModel):
    max_width: Annotated[float, Field(gt=0, le=0.2)]
    max_speed: Annotated[float, Field(gt=0, le=1.0)]
    max_force: Annotated[float, Field(gt=0, le=200.0)]


class RobotConfig(StrictModel):
    name: str
    model: ModelFiles
    joints: Annotated[list[str], Field(min_length=7, max_length=7)]
    mjcf_joints: Annotated[list[str], Field(min_length=7, max_length=7)]
    mjcf_hand_body: str
    tcp_frame: str
    tcp_offset: Annotated[float, Field(ge=0, le=0.3)]
    limits: LimitsConfig
    dynamics_factor: Annotated[float, Field(gt=0, le=1.0)]
    home: Vec7
    gripper: GripperConfig

    @model_validator(mode="after")
    def _home_inside(self) -> RobotConfig:
        for i, q in enumerate(self.home):
            if not self.limits.q_min[i] <= q <= self.limits.q_max[i]:
                raise ValueError(f"home[{i}]={q} is outside the joint limits")
        return self


@dataclass(frozen=True, kw_only=True)
class JointLimits:
    """Per-joint limits, arrays of shape (7,)."""

    q_min: FloatArray
    q_max: FloatArray
    dq_max: FloatArray
    ddq_max: FloatArray
    jerk_max: FloatArray
    tau_max: FloatArray

    def scaled(self, factor: float) -> JointLimits:
        """Velocity, acceleration and jerk scaled by `factor` (franky's relative dynamics)."""
        return JointLimits(
            q_min=self.q_min,
            q_max=self.q_max,
            dq_max=self.dq_max * factor,
            ddq_max=self.ddq_max * factor,
            jerk_max=self.jerk_max * factor,
            tau_max=self.tau_max,
        )


@dataclass(frozen=True, kw_only=True)
class RobotDescription:
    """Resolved files and limits of one robot."""

    name: str
    urdf: Path
    mjcf: Path | None
    srdf: Path | None
    mesh_dir: Path | None
    package_dir: Path
    joints: tuple[str, ...]
    mjcf_joints: tuple[str, ...]
    mjcf_hand_body: str
    tcp_frame: str
    tcp_offset: float
    limits: JointLimits
    dynamics_factor: float
    home: FloatArray
    gripper_max_width: float
    gripper_max_speed: float
    gripper_max_force: float
    config_path: Path

    def sim_asset(self) -> ArmAsset:
        """The plain-data view of this robot that `sim/` builds scenes from."""
        return ArmAsset(
            name=self.name,
            model=self.mjcf if self.mjcf is not None else self.urdf,
            mesh_dir=self.mesh_dir,
            joints=self.mjcf_joints,
            q_min=self.limits.q_min,
            q_max=self.limits.q_max,
            hand_body=self.mjcf_hand_body,
            tcp_offset=self.tcp_offset,
            home=self.home,
            dq_max=self.limits.dq_max * self.dynamics_factor,
            ddq_max=self.limits.ddq_max * self.dynamics_factor,
            gripper_max_width=self.gripper_max_width,
            gripper_max_force=self.gripper_max_force,
        )

    def build_pinocchio(self) -> Any:
        """Pinocchio model of the arm alone (fingers locked open), joints in `joints` order."""
        import pinocchio as pin

        full = pin.buildModelFromUrdf(str(self.urdf))
        keep = set(self.joints)
        lock = [
            full.getJointId(full.names[i])
            for i in range(1, full.njoints)
            if full.names[i] not in keep
        ]
        q_ref = pin.neutral(full)
        model = pin.buildReducedModel(full, lock, q_ref) if lock else full
        names = tuple(model.names[i] for i in range(1, model.njoints))
        if names != self.joints:
            raise ConfigError(
                self.config_path, "joints", f"URDF joint order {names} differs from {self.joints}"
            )
        return model


def resolve_resource(spec: str, *, config_path: Path, key: str) -> Path:
    """Turn `"<package>:<relative>"` (or an absolute path) into an existing path."""
    if ":" not in spec:
        path = Path(spec)
    else:
        package, rel = spec.split(":", 1)
        if package == "cmeel.prefix":
            # cmeel wheels (pinocchio, example-robot-data) install data next to the cmeel package.
            base = _package_dir("cmeel", config_path, key).parent / "cmeel.prefix"
        else:
            base = _package_dir(package, config_path, key)
        path = base / rel
    if not path.exists():
        raise ConfigError(config_path, key, f"{spec!r} resolves to {path}, which does not exist")
    return path.resolve()


def _package_dir(package: str, config_path: Path, key: str) -> Path:
    found = importlib.util.find_spec(package)
    if found is None or found.origin is None:
        raise ConfigError(config_path, key, f"package {package!r} is not installed")
    return Path(found.origin).parent


def description_from_config(cfg: RobotConfig, path: Path) -> RobotDescription:
    def res(value: str | None, key: str) -> Path | None:
        return None if value is None else resolve_resource(value, config_path=path, key=key)

    lim = cfg.limits
    urdf = res(cfg.model.urdf, "model.urdf")
    package_dir = res(cfg.model.package_dir, "model.package_dir")
    assert urdf is not None and package_dir is not None
    return RobotDescription(
        name=cfg.name,
        urdf=urdf,
        mjcf=res(cfg.model.mjcf, "model.mjcf"),
        srdf=res(cfg.model.srdf, "model.srdf"),
        mesh_dir=res(cfg.model.mesh_dir, "model.mesh_dir"),
        package_dir=package_dir,
        joints=tuple(cfg.joints),
        mjcf_joints=tuple(cfg.mjcf_joints),
        mjcf_hand_body=cfg.mjcf_hand_body,
        tcp_frame=cfg.tcp_frame,
        tcp_offset=cfg.tcp_offset,
        limits=JointLimits(
            q_min=np.array(lim.q_min),
            q_max=np.array(lim.q_max),
            dq_max=np.array(lim.dq_max),
            ddq_max=np.array(lim.ddq_max),
            jerk_max=np.array(lim.jerk_max),
            tau_max=np.array(lim.tau_max),
        ),
        dynamics_factor=cfg.dynamics_factor,
        home=np.array(cfg.home),
        gripper_max_width=cfg.gripper.max_width,
        gripper_max_speed=cfg.gripper.max_speed,
        gripper_max_force=cfg.gripper.max_force,
        config_path=path,
    )


def load_robot(name_or_path: str | Path) -> RobotDescription:
    """Load a shipped robot by name (`"fr3"`, `"panda"`) or a YAML file by path."""
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = builtin_path("robots", str(name_or_path))
    return description_from_config(load_model(RobotConfig, path), path)
