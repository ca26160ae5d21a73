"""Per-episode appearance: camera pose, lighting, table and floor colours (shifted suites).

Applied at every reset from the compiled model's *base* values (so nothing drifts
across episodes), with its own random stream derived from the episode seed: the
same seed gives the same object layout whatever the appearance suite, so a shifted
suite differs from the standard one only in what it shifts.
"""

from __future__ import annotations

import mujoco
import numpy as np

from vlaconf.sim.scene import SCENE_CAMERA, look_at_xyaxes
from vlaconf.sim.task_config import BaseTaskConfig

APPEARANCE_STREAM = 0xA11CE  # mixed into the seed: independent of the task's layout stream


def _quat_from_xyaxes(xyaxes: list[float]) -> np.ndarray:
    right, up = np.asarray(xyaxes[:3]), np.asarray(xyaxes[3:])
    mat = np.column_stack([right, up, np.cross(right, up)])  # camera looks along -z
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, mat.reshape(9))
    return quat


def _tilt(direction: np.ndarray, angle: float, rng: np.random.Generator) -> np.ndarray:
    """`direction` rotated by `angle` [rad] about a random axis perpendicular to it."""
    d = direction / np.linalg.norm(direction)
    axis = np.cross(d, rng.normal(size=3))
    axis /= np.linalg.norm(axis)
    rotated: np.ndarray = (d * np.cos(angle) + np.cross(axis, d) * np.sin(angle)
                           + axis * np.dot(axis, d) * (1 - np.cos(angle)))
    return rotated


class Appearance:
    """Remembers the base appearance of a compiled scene and re-randomises it per episode."""

    def __init__(self, model: mujoco.MjModel, config: BaseTaskConfig):
        self._model = model
        self._config = config
        self._light_diffuse = model.light_diffuse.copy()
        self._light_dir = model.light_dir.copy()
        self._table = model.geom("table").id
        self._floor = model.geom("floor").id
        self._table_mat = int(model.geom_matid[self._table])
        self._cam = model.camera(SCENE_CAMERA).id if config.cameras.scene.enabled else None

    def apply(self, seed: int) -> None:
        rng = np.random.default_rng([seed, APPEARANCE_STREAM])
        self._lighting(rng)
        self._colours(rng)
        self._camera(rng)

    def _lighting(self, rng: np.random.Generator) -> None:
        li = self._config.lighting
        scale = rng.uniform(li.scale_range[0], li.scale_range[1])
        self._model.light_diffuse[:] = np.clip(self._light_diffuse * scale, 0.0, 1.0)
        for i in range(self._model.nlight):
            base = self._light_dir[i]
            self._model.light_dir[i] = _tilt(base, li.tilt, rng) if li.tilt > 0 else base

    def _colours(self, rng: np.random.Generator) -> None:
        t = self._config.table
        if t.colors:
            rgba = t.colors[int(rng.integers(len(t.colors)))]
            if self._table_mat >= 0:
                self._model.mat_rgba[self._table_mat] = rgba  # tints the checker
            else:
                self._model.geom_rgba[self._table] = rgba
        if t.floor_colors:
            self._model.geom_rgba[self._floor] = t.floor_colors[int(rng.integers(len(t.floor_colors)))]

    def _camera(self, rng: np.random.Generator) -> None:
        s = self._config.cameras.scene
        if self._cam is None or (s.pos_jitter == 0 and s.lookat_jitter == 0):
            return
        pos = np.asarray(s.pos) + rng.uniform(-s.pos_jitter, s.pos_jitter, size=3)
        lookat = np.asarray(s.lookat) + rng.uniform(-s.lookat_jitter, s.lookat_jitter, size=3)
        self._model.cam_pos[self._cam] = pos
        self._model.cam_quat[self._cam] = _quat_from_xyaxes(look_at_xyaxes(pos.tolist(),
                                                                           lookat.tolist()))
