"""Per-step column schema of a VLAConf recording (LeRobotDataset v3 compatible).

A :class:`StepSchema` is the single description of every per-step column: name,
dtype, shape, element names, unit and meaning. The recorder, the reader,
``meta/info.json`` (``features``) and ``docs/dataset.md`` all follow it. Later
issues add columns (confidence, supervisor state, feature taps) with
:meth:`StepSchema.with_columns`; a dataset keeps the schema it was created with.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, get_args

import numpy as np
import pyarrow as pa

DType = Literal["float32", "int64", "bool", "string"]
DTYPES: tuple[str, ...] = get_args(DType)

#: Columns the writer fills itself (LeRobot's default features); a row must not carry them.
BOOKKEEPING: tuple[str, ...] = ("timestamp", "frame_index", "episode_index", "index", "task_index")

#: Values allowed in ``command_source``.
COMMAND_SOURCES: tuple[str, ...] = ("policy", "teleop", "transition", "hold")

_ARROW_SCALAR = {
    "float32": pa.float32(), "int64": pa.int64(), "bool": pa.bool_(), "string": pa.string(),
}


@dataclass(frozen=True, kw_only=True)
class Column:
    """One per-step column.

    ``shape`` is ``(1,)`` for a scalar (stored as a plain parquet value) or ``(n,)``
    for a fixed-size vector (stored as ``fixed_size_list<dtype>[n]``). ``names``
    labels the vector elements, ``unit`` is the physical unit (SI, "1" for
    dimensionless), ``choices`` restricts a string column to a closed set.
    """

    name: str
    dtype: DType
    shape: tuple[int, ...] = (1,)
    names: tuple[str, ...] | None = None
    unit: str = ""
    description: str = ""
    choices: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name:
            raise ValueError(f"column name {self.name!r}: must be non-empty and contain no '/'")
        if self.dtype not in DTYPES:
            raise ValueError(f"column {self.name!r}: dtype {self.dtype!r} not in {DTYPES}")
        if len(self.shape) != 1 or not all(isinstance(s, int) and s > 0 for s in self.shape):
            raise ValueError(f"column {self.name!r}: shape {self.shape} must be (n,) with n > 0")
        if self.dtype == "string" and self.shape != (1,):
            raise ValueError(f"column {self.name!r}: string columns must have shape (1,)")
        if self.names is not None and len(self.names) != self.shape[0]:
            raise ValueError(f"column {self.name!r}: {len(self.names)} names "
                             f"for shape {self.shape}")
        if self.choices is not None and self.dtype != "string":
            raise ValueError(f"column {self.name!r}: choices need dtype 'string'")

    @property
    def is_vector(self) -> bool:
        """True when stored as a fixed-size list rather than a scalar."""
        return self.shape != (1,)

    def arrow_type(self) -> Any:
        """The pyarrow type this column has in the data parquet files."""
        scalar = _ARROW_SCALAR[self.dtype]
        return pa.list_(scalar, self.shape[0]) if self.is_vector else scalar

    def feature(self) -> dict[str, Any]:
        """The LeRobot ``features`` entry for ``meta/info.json``."""
        names = list(self.names) if self.names is not None else None
        return {"dtype": self.dtype, "shape": list(self.shape), "names": names}

    def doc(self) -> dict[str, Any]:
        """The project-side description kept in ``meta/vlaconf.json``."""
        choices = list(self.choices) if self.choices is not None else None
        return {"unit": self.unit, "description": self.description, "choices": choices}


@dataclass(frozen=True, kw_only=True)
class VideoKey:
    """One camera stream, recorded as H.264 mp4: ``height`` x ``width`` x 3 uint8 RGB [px]."""

    name: str
    height: int
    width: int

    def __post_init__(self) -> None:
        if not self.name or "/" in self.name:
            raise ValueError(f"video key {self.name!r}: must be non-empty and contain no '/'")
        for label, size in (("height", self.height), ("width", self.width)):
            if not isinstance(size, int) or size < 2 or size % 2:
                raise ValueError(f"video key {self.name!r}: {label} {size} "
                                 "must be an even int >= 2")

    @property
    def shape(self) -> tuple[int, int, int]:
        """Frame shape (H, W, 3) [px, px, channel]."""
        return (self.height, self.width, 3)


@dataclass(frozen=True, kw_only=True)
class StepSchema:
    """The ordered per-step columns of a recording, bookkeeping columns included."""

    columns: tuple[Column, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        names = [c.name for c in self.columns]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"duplicate columns: {duplicates}")
        for name in BOOKKEEPING:
            if name not in names:
                raise ValueError(f"schema lacks bookkeeping column {name!r}")
            expected = "float32" if name == "timestamp" else "int64"
            column = self.column(name)
            if column.dtype != expected or column.is_vector:
                raise ValueError(f"bookkeeping column {name!r} must be a {expected} scalar")

    @property
    def names(self) -> tuple[str, ...]:
        """All column names, in storage order."""
        return tuple(c.name for c in self.columns)

    @property
    def recorded(self) -> tuple[Column, ...]:
        """The columns a row passed to ``add_step`` must carry (all but bookkeeping)."""
        return tuple(c for c in self.columns if c.name not in BOOKKEEPING)

    def column(self, name: str) -> Column:
        """The column called ``name``; ``KeyError`` when absent."""
        for c in self.columns:
            if c.name == name:
                return c
        raise KeyError(name)

    def with_columns(self, *extra: Column) -> StepSchema:
        """A new schema with ``extra`` appended (names must be new)."""
        return StepSchema(columns=self.columns + tuple(extra))

    def arrow_schema(self) -> Any:
        """The pyarrow schema of the data files (non-nullable columns)."""
        return pa.schema([pa.field(c.name, c.arrow_type(), nullable=False) for c in self.columns])


_JOINTS = tuple(f"q{i}" for i in range(1, 8))


def base_schema() -> StepSchema:
    """The columns every VLAConf episode records (issue 2)."""
    return StepSchema(columns=(
        Column(name="observation.state", dtype="float32", shape=(8,),
               names=(*_JOINTS, "gripper_width"), unit="rad x7, m",
               description="measured joint positions q1..q7 and gripper opening width"),
        Column(name="action", dtype="float32", shape=(8,),
               names=(*_JOINTS, "gripper"), unit="rad x7, 1",
               description="commanded absolute joint targets q1..q7 and gripper command "
                           "in [0, 1] (1 = closed)"),
        Column(name="timestamp", dtype="float32", unit="s",
               description="nominal step time since episode start, frame_index / fps "
                           "(LeRobot syncs video frames on it)"),
        Column(name="frame_index", dtype="int64", unit="1", description="step within the episode"),
        Column(name="episode_index", dtype="int64", unit="1", description="episode number"),
        Column(name="index", dtype="int64", unit="1", description="global step number"),
        Column(name="task_index", dtype="int64", unit="1",
               description="row of meta/tasks.parquet holding the instruction"),
        Column(name="elapsed_s", dtype="float32", unit="s",
               description="measured step time since episode start on the loop's clock"),
        Column(name="command_source", dtype="string", choices=COMMAND_SOURCES,
               description="who produced the action: policy, teleop, transition or hold"),
        Column(name="cycle_time_ms", dtype="float32", unit="ms",
               description="measured duration of the control cycle that produced this step"),
        Column(name="starved", dtype="bool",
               description="true when no fresh action was queued and the loop reused or held"),
        Column(name="intervention", dtype="bool",
               description="true while a human operator (teleop) is in control"),
    ))


#: Per-step estimator output; NaN when no estimate exists for the step.
CONFIDENCE = Column(name="confidence", dtype="float32", unit="1",
                    description="estimated probability of task success, NaN when absent")

#: Sim demos only: task key points (`vlaconf.sim.key_points`), for the VLA's auxiliary loss.
ENVIRONMENT_STATE = Column(name="observation.environment_state", dtype="float32", shape=(12,),
                           unit="m", description="world (x, y, z) of up to 4 task key points "
                           "(sim demos only; NaN = no such point), see sim/key_points.py")

#: Noise-injected demos only (DART, `vlaconf-sim collect --noise`): the expert's own row for
#: this step, before the injected joint offset; `action` holds what was sent.
ACTION_EXPERT = Column(name="action.expert", dtype="float32", shape=(8,),
                       names=(*_JOINTS, "gripper"), unit="rad x7, 1",
                       description="the scripted expert's target joints q1..q7 and gripper "
                       "closure for this step before the injected offset (NaN on a hold)")

#: Supervisor state name per step (a later issue).
SUPERVISOR_STATE = Column(name="supervisor_state", dtype="string",
                          description="state of the safety supervisor at this step")


def feature_column(name: str, size: int, *, description: str = "") -> Column:
    """A fixed-size float32 feature-tap column, e.g. ``features.backbone`` of ``size`` floats."""
    return Column(name=name, dtype="float32", shape=(size,), unit="1",
                  description=description or f"policy feature vector ({size} floats)")


#: Pooled policy features per step, the VLAConf estimator's input (`runtime/features.py`).
FEATURES_VISUAL, FEATURES_LANGUAGE = "features.visual", "features.language"
#: frame_index of the observation the step's features were computed from.
FEATURES_ORIGIN = "features.origin"


def policy_feature_columns(visual: int, language: int) -> tuple[Column, Column, Column]:
    """The feature columns of a recording with features: pooled visual (``visual`` floats) and
    language (``language`` floats) token states of the chunk installed at the step, and its
    origin step (-1 and NaN features when none was installed yet)."""
    return (
        feature_column(FEATURES_VISUAL, visual, description="masked mean of the policy's visual "
                       "token states at its tap layer (newest installed chunk)"),
        feature_column(FEATURES_LANGUAGE, language, description="masked mean of the policy's "
                       "language token states at its tap layer (newest installed chunk)"),
        Column(name=FEATURES_ORIGIN, dtype="int64", unit="1",
               description="frame_index of the observation the features were computed from; "
                           "-1 = no features yet"),
    )


def table_columns(table: Any, schema: StepSchema) -> dict[str, Any]:
    """The columns of a pyarrow ``table`` as numpy arrays.

    Vectors become (T, n) arrays of their dtype, scalars (T,) arrays, strings (T,)
    arrays of ``str``. ``table`` must have every column of ``schema``.
    """
    out: dict[str, Any] = {}
    for column in schema.columns:
        data = table.column(column.name).combine_chunks()
        if column.dtype == "string":
            out[column.name] = np.array(data.to_pylist(), dtype=np.str_)
        elif column.is_vector:
            flat = data.flatten().to_numpy(zero_copy_only=False)
            out[column.name] = flat.reshape(len(data), column.shape[0])
        else:
            out[column.name] = data.to_numpy(zero_copy_only=False)
    return out
