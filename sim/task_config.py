"""Task configs (`configs/tasks/<name>.yaml`), validated on load.

Positions are in the world frame [m]: origin at the robot base on the table top,
x forward (away from the robot base), y to the robot's left, z up. Angles in rad
unless a key says deg. Times in s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, Field, model_validator

from vlaconf.configs.loader import StrictModel, builtin_path

Vec2 = Annotated[list[float], Field(min_length=2, max_length=2)]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Rgba = Annotated[list[Annotated[float, Field(ge=0, le=1)]], Field(min_length=4, max_length=4)]
def _ordered(r: list[float]) -> list[float]:
    if r[0] > r[1]:
        raise ValueError(f"must be [low, high] with low <= high, got {r}")
    return r


# A [low, high] interval, checked where it is declared, so every error names its own key.
Range = Annotated[list[float], Field(min_length=2, max_length=2), AfterValidator(_ordered)]
Positive = Annotated[float, Field(gt=0)]


class TableConfig(StrictModel):
    # Half extents of the table top [m]; the robot base stands on it at the origin.
    half_size: Vec2 = [0.75, 0.8]
    center: Vec2 = [0.35, 0.0]
    rgba: Rgba = [0.62, 0.55, 0.45, 1.0]
    # Per-episode appearance (shifted suites): the table and floor colours are drawn from
    # these lists when given; a checker texture on the table when `checker` is set.
    colors: list[Rgba] = []
    floor_colors: list[Rgba] = []
    checker: bool = False


class LightingConfig(StrictModel):
    """Two directional lights (key, fill). Per episode their brightness is scaled by a factor
    drawn from `scale_range` and their directions tilted by up to `tilt` [rad]."""

    key_diffuse: Annotated[float, Field(ge=0, le=2)] = 0.7
    fill_diffuse: Annotated[float, Field(ge=0, le=2)] = 0.35
    scale_range: Range = [1.0, 1.0]
    tilt: Annotated[float, Field(ge=0, le=1.2)] = 0.0


class RegionConfig(StrictModel):
    """The black target area on the table."""

    center: Vec2
    half_size: Annotated[list[Positive], Field(min_length=2, max_length=2)]
    rgba: Rgba = [0.02, 0.02, 0.02, 1.0]


class CupConfig(StrictModel):
    radius: Annotated[float, Field(gt=0.01, le=0.038)]  # the Franka Hand opens to 80 mm
    height: Annotated[float, Field(gt=0.02, le=0.2)]
    mass: Annotated[float, Field(gt=0, le=1.0)]
    friction: Annotated[float, Field(gt=0, le=3.0)] = 1.0
    x_range: Range
    y_range: Range
    yaw_range: Range = [-3.1416, 3.1416]
    # Colours the cup is drawn from; one per episode, chosen by the seed.
    colors: Annotated[list[Rgba], Field(min_length=1)]


class SensorNoiseConfig(StrictModel):
    """The simulated L515's noise (sim/l515_model.py). Defaults follow its datasheet:
    depth precision about 2.5 mm (1 sigma) at 1 m, a few missing returns."""

    rgb_std: Annotated[float, Field(ge=0, le=50)] = 2.0  # [counts of 255]
    depth_std_m: Annotated[float, Field(ge=0, le=0.05)] = 0.001  # [m]
    depth_std_rel: Annotated[float, Field(ge=0, le=0.05)] = 0.0015  # [m per m of range]
    dropout: Annotated[float, Field(ge=0, le=0.5)] = 0.005  # fraction of depth pixels


class StreamConfig(StrictModel):
    """What every simulated camera has: its stream, rendering, timing and noise."""

    enabled: bool = True
    # The L515's colour stream has a 70 x 43 deg field of view.
    fovy_deg: Annotated[float, Field(gt=5, lt=150)] = 43.0
    # Stream size [px]: the L515's colour default; depth is aligned to it.
    width: Annotated[int, Field(ge=16, le=1920)] = 1280
    height: Annotated[int, Field(ge=16, le=1080)] = 720
    # Internal render size [px], resized to the stream size. CPU rendering (llvmpipe) costs
    # about 30-40 ms per RGB-D frame at 320 x 180, several times that at full size.
    render_width: Annotated[int, Field(ge=16, le=1920)] = 320
    render_height: Annotated[int, Field(ge=16, le=1080)] = 180
    depth: bool = True
    # Capture cadence [Hz] (L515: 30) and capture-to-availability latency [s].
    fps: Annotated[float, Field(gt=0, le=120)] = 30.0
    latency_s: Annotated[float, Field(ge=0, le=1.0)] = 0.035
    noise: SensorNoiseConfig = SensorNoiseConfig()
    # Real time only: how often the render thread may render (the rest are dropped frames).
    max_render_hz: Annotated[float, Field(gt=0, le=120)] = 10.0
    # Which robot geometry the camera draws: "collision" meshes render 10-20x faster than the
    # detailed "visual" ones on llvmpipe (2 vs 25-38 ms at 128 px) and look alike at policy
    # resolution; objects and the table are the same in both.
    detail: Literal["visual", "collision"] = "collision"


class CameraConfig(StreamConfig):
    """The scene camera (the L515), looking from `pos` at `lookat` [m, world frame]."""

    pos: Vec3
    lookat: Vec3
    # Per-episode camera pose shift (shifted suites): position and look-at point moved by up
    # to these distances [m], uniformly per axis, seeded by the episode.
    pos_jitter: Annotated[float, Field(ge=0, le=0.5)] = 0.0
    lookat_jitter: Annotated[float, Field(ge=0, le=0.5)] = 0.0


class WristCameraConfig(StreamConfig):
    """An optional small camera on the hand, looking along the approach direction."""

    enabled: bool = False
    fovy_deg: Annotated[float, Field(gt=5, lt=150)] = 70.0
    width: Annotated[int, Field(ge=16, le=1920)] = 160
    height: Annotated[int, Field(ge=16, le=1080)] = 120
    render_width: Annotated[int, Field(ge=16, le=1920)] = 160
    render_height: Annotated[int, Field(ge=16, le=1080)] = 120
    depth: bool = False


class CamerasConfig(StrictModel):
    scene: CameraConfig
    wrist: WristCameraConfig = WristCameraConfig()


class PhysicsConfig(StrictModel):
    """Solver settings of a task's scene. The defaults suit rigid objects; cloth needs
    Newton with more iterations (FACTS.md: towel settings that fold by friction)."""

    timestep: Annotated[float, Field(gt=0.0002, le=0.01)] = 0.002
    integrator: Literal["implicitfast", "implicit", "Euler", "RK4"] = "implicitfast"
    solver: Literal["Newton", "CG", "PGS"] = "Newton"
    iterations: Annotated[int, Field(ge=1, le=1000)] = 100
    tolerance: Annotated[float, Field(gt=0, le=1e-3)] = 1e-8
    cone: Literal["elliptic", "pyramidal"] = "elliptic"
    impratio: Annotated[float, Field(ge=1, le=100)] = 10.0


class BaseTaskConfig(StrictModel):
    """What every task config has; a task adds its objects and success settings."""

    name: str
    instruction: str = Field(min_length=1)
    paraphrases: list[str] = []
    # Episode time limit [s]; the episode ends at success or here.
    time_limit_s: Annotated[float, Field(gt=0, le=600)] = 30.0
    # Joint noise added to the robot's start pose per episode [rad, uniform +-].
    start_pose_noise: Annotated[float, Field(ge=0, le=0.3)] = 0.0
    table: TableConfig = TableConfig()
    lighting: LightingConfig = LightingConfig()
    cameras: CamerasConfig
    physics: PhysicsConfig = PhysicsConfig()
    # "canonical": every episode gets `instruction`; "paraphrase": a paraphrase chosen by the
    # episode's seed (the instruction-shift suite).
    instruction_mode: Literal["canonical", "paraphrase"] = "canonical"

    @model_validator(mode="after")
    def _paraphrases_for_mode(self) -> BaseTaskConfig:
        if self.instruction_mode == "paraphrase" and not self.paraphrases:
            raise ValueError("instruction_mode 'paraphrase' needs a non-empty paraphrases list")
        return self

    def instruction_for(self, seed: int) -> str:
        """The episode's instruction."""
        if self.instruction_mode == "paraphrase":
            return self.paraphrases[seed % len(self.paraphrases)]
        return self.instruction


class CupSuccessConfig(StrictModel):
    # Upright: the cup's axis within this angle of vertical.
    max_tilt_deg: Annotated[float, Field(gt=0, le=90)] = 15.0
    # Released: no finger touches the cup and the cup rests on the table (z of its bottom).
    max_bottom_height: Annotated[float, Field(gt=0, le=0.1)] = 0.01
    # Inside: the cup's centre inside the region shrunk by this margin [m].
    region_margin: Annotated[float, Field(ge=0, le=0.1)] = 0.0


class CupOnTableConfig(BaseTaskConfig):
    name: Literal["cup_on_table"]
    region: RegionConfig
    cup: CupConfig
    success: CupSuccessConfig = CupSuccessConfig()


# Every task config is a BaseTaskConfig; `vlaconf.sim.tasks` maps names to the concrete model.
TaskConfig = BaseTaskConfig


def load_task(name_or_path: str | Path, suite: str | None = None) -> BaseTaskConfig:
    """Load a shipped task by name or a task YAML by path, validated as its task's model,
    optionally with a shifted suite (configs/suites/<task>/<suite>.yaml) applied."""
    from vlaconf.sim.tasks import load_task_config

    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = builtin_path("tasks", str(name_or_path))
    return load_task_config(path, suite)
