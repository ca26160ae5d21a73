"""Shifted suites: overlays load, shift only what they name, and stay seeded."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vlaconf.configs.loader import ConfigError
from vlaconf.drivers.description import load_robot
from vlaconf.sim.task_config import CupOnTableConfig, load_task
from vlaconf.sim.tasks import STANDARD_SUITE, suite_names, task_names
from vlaconf.sim.world import SimWorld

FAMILIES = {"camera_pose", "lighting", "background", "robot_init", "layout", "sensor_noise",
            "unseen_colors", "paraphrase"}


def world(suite: str) -> SimWorld:
    return SimWorld(load_robot("fr3").sim_asset(), load_task("cup_on_table", suite))


@pytest.mark.parametrize("task", task_names())
def test_every_family_is_a_named_suite_of_every_task(task: str) -> None:
    names = suite_names(task)
    assert names[0] == STANDARD_SUITE and set(names[1:]) == FAMILIES
    std = load_task(task).model_dump()
    for name in names[1:]:
        shifted = load_task(task, name)
        assert shifted.name == task
        assert shifted.model_dump() != std, f"{task}/{name} changes nothing"


def test_unknown_suite_lists_the_known_ones() -> None:
    with pytest.raises(ConfigError, match="no suite 'fog'.*camera_pose"):
        load_task("cup_on_table", "fog")


def test_layout_is_the_same_across_appearance_suites() -> None:
    poses = {}
    for suite in ("standard", "camera_pose", "lighting", "background", "sensor_noise"):
        w = world(suite)
        w.reset(11)
        poses[suite] = w.task.privileged(w.data)["cup_pos"]
    for suite, pos in poses.items():
        np.testing.assert_array_equal(pos, poses["standard"], err_msg=suite)


def test_camera_pose_suite_moves_the_camera_within_its_jitter() -> None:
    w = world("camera_pose")
    base = np.asarray(w.task_config.cameras.scene.pos)
    cam = w.model.camera("scene").id
    seen = []
    for seed in range(6):
        w.reset(seed)
        offset = w.model.cam_pos[cam] - base
        assert np.all(np.abs(offset) <= 0.08 + 1e-12)
        seen.append(w.model.cam_pos[cam].copy())
    assert len({tuple(np.round(p, 6)) for p in seen}) == 6


def test_lighting_and_background_vary_per_episode() -> None:
    w = world("lighting")
    base = w.appearance._light_diffuse.copy()
    scales = []
    for seed in range(6):
        w.reset(seed)
        scales.append(float(w.model.light_diffuse[0, 0] / base[0, 0]))
    assert min(scales) >= 0.35 - 1e-9 and max(scales) <= 1.6 + 1e-9
    assert max(scales) - min(scales) > 0.2
    b = world("background")
    tints = set()
    for seed in range(8):
        b.reset(seed)
        rgba = b.model.mat_rgba[b.model.geom_matid[b.model.geom("table").id]]
        tints.add(tuple(float(v) for v in np.round(rgba.astype(np.float64), 3)))
    allowed = {tuple(float(v) for v in np.round(c, 3)) for c in b.task_config.table.colors}
    assert tints <= allowed and len(tints) > 1


def test_layout_and_colour_suites_leave_the_demo_support() -> None:
    std = load_task("cup_on_table")
    lay = load_task("cup_on_table", "layout")
    assert isinstance(std, CupOnTableConfig) and isinstance(lay, CupOnTableConfig)
    w = world("layout")
    outside = 0
    for seed in range(30):
        w.reset(seed)
        x, y, _ = w.task.privileged(w.data)["cup_pos"]
        assert lay.cup.x_range[0] - 1e-6 <= x <= lay.cup.x_range[1] + 1e-6
        outside += not (std.cup.x_range[0] <= x <= std.cup.x_range[1]
                        and std.cup.y_range[0] <= y <= std.cup.y_range[1])
    assert outside >= 5
    col = load_task("cup_on_table", "unseen_colors")
    assert isinstance(col, CupOnTableConfig)
    assert not {tuple(c) for c in col.cup.colors} & {tuple(c) for c in std.cup.colors}


def test_paraphrase_suite_draws_paraphrases_by_seed() -> None:
    t = load_task("cup_on_table", "paraphrase")
    got = {t.instruction_for(s) for s in range(10)}
    assert got == set(t.paraphrases)
    assert load_task("cup_on_table").instruction_for(3) == t.instruction


def test_robot_init_suite_perturbs_the_start_pose() -> None:
    w = world("robot_init")
    w.reset(4)
    q = w.data.qpos[w.arm_qpos]
    assert 0.01 < np.max(np.abs(q - w.arm.home)) <= 0.15 + 1e-9


def test_bad_value_in_a_suite_names_the_suite_file(tmp_path: Path) -> None:
    from vlaconf.configs.loader import builtin_path
    from vlaconf.sim.tasks import load_task_config

    (tmp_path / "cup_on_table").mkdir()
    bad = tmp_path / "cup_on_table" / "broken.yaml"
    bad.write_text("lighting:\n  scale_range: [2.0, 0.5]\n")
    with pytest.raises(ConfigError, match=r"broken.yaml: lighting.scale_range: .*low <= high"):
        load_task_config(builtin_path("tasks", "cup_on_table"), "broken", suites_root=tmp_path)
    (tmp_path / "cup_on_table" / "rename.yaml").write_text("name: fold_towel\n")
    with pytest.raises(ConfigError, match="may not change the task name"):
        load_task_config(builtin_path("tasks", "cup_on_table"), "rename", suites_root=tmp_path)
