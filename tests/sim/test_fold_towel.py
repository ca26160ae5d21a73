"""fold_towel: config errors, seeded randomisation, the folded-in-half predicate on synthetic
and qpos-set vertex sets, and physical (not kinematic) grasping."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest
import yaml

from vlaconf.configs.loader import ConfigError, builtin_path
from vlaconf.drivers.description import load_robot
from vlaconf.sim import towel_metrics as tm
from vlaconf.sim.fold_towel import FoldTowel, FoldTowelConfig, judge
from vlaconf.sim.task_config import load_task
from vlaconf.sim.world import SimWorld


@pytest.fixture(scope="module")
def cfg() -> FoldTowelConfig:
    c = load_task("fold_towel")
    assert isinstance(c, FoldTowelConfig)
    return c


@pytest.fixture(scope="module")
def world(cfg: FoldTowelConfig) -> SimWorld:
    return SimWorld(load_robot("fr3").sim_asset(), cfg)


def _task(world: SimWorld) -> FoldTowel:
    assert isinstance(world.task, FoldTowel)
    return world.task


def folded_half(n: int, spacing: float, *, center: tuple[float, float] = (0.5, 0.0),
                yaw: float = 0.2, radius: float = 0.004) -> np.ndarray:
    """The flat towel with its (i < j) half laid on the other across the main diagonal."""
    v = tm.flat_grid(n, spacing, center=center, yaw=yaw, z=radius)
    i, j = np.divmod(np.arange(n * n), n)
    top = j > i
    v[top] = v[j[top] * n + i[top]]
    v[top, 2] = 3 * radius  # one thickness above the bottom layer
    return v


# --- config ----------------------------------------------------------------------------


def _write(tmp_path: Path, edit: dict[str, object]) -> Path:
    data = yaml.safe_load(builtin_path("tasks", "fold_towel").read_text())
    for dotted, value in edit.items():
        node = data
        *parents, last = dotted.split(".")
        for p in parents:
            node = node[p]
        node[last] = value
    path = tmp_path / "towel.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize(("edit", "key"), [
    ({"towel.count": 2}, "towel.count"),
    ({"towel.spacing": -0.01}, "towel.spacing"),
    ({"towel.colors": []}, "towel.colors"),
    ({"towel.stiffness": 1.0}, "towel.stiffness"),
    ({"success.area_ratio": [0.7, 0.3]}, "success.area_ratio"),
    ({"success.area_ratio": [0.0, 0.5]}, "success"),
    ({"towel.yaw_range": [0.5, -0.5]}, "towel.yaw_range"),
    ({"grasp.gripper_kp": 0}, "grasp.gripper_kp"),
])
def test_config_errors_name_file_and_key(tmp_path: Path, edit: dict[str, object],
                                         key: str) -> None:
    path = _write(tmp_path, edit)
    with pytest.raises(ConfigError) as err:
        load_task(path)
    assert err.value.path == str(path)
    assert err.value.key == key, str(err.value)
    assert str(path) in str(err.value)


def test_shipped_config(cfg: FoldTowelConfig) -> None:
    assert cfg.towel.side == pytest.approx(0.27)
    assert cfg.physics.solver == "Newton" and cfg.physics.cone == "elliptic"


# --- scene ---------------------------------------------------------------------------


def test_no_kinematic_attachment(world: SimWorld) -> None:
    m = world.model
    task = _task(world)
    flex = task._flex
    # The only equality constraints are the towel's own edge constraints.
    for e in range(m.neq):
        if int(m.eq_type[e]) == mujoco.mjtEq.mjEQ_FLEX:
            assert int(m.eq_obj1id[e]) == flex
        else:  # other constraints (another task's) never touch the towel or the fingers
            bodies = {int(m.eq_obj1id[e]), int(m.eq_obj2id[e])}
            assert not bodies & set(task._bodies.tolist())
    assert any(int(m.eq_type[e]) == mujoco.mjtEq.mjEQ_FLEX for e in range(m.neq))
    # Vertices hang off the towel root in the world, never off a finger or the hand.
    fingers = {m.body(b).id for b in world.handles.finger_bodies}
    for b in task._bodies:
        chain, p = set(), int(b)
        while p != 0:
            chain.add(p)
            p = int(m.body_parentid[p])
        assert not chain & fingers
    # No adhesion actuators (they give no force on flex contacts anyway).
    assert all(int(m.actuator_trntype[a]) != mujoco.mjtTrn.mjTRN_BODY for a in range(m.nu))


def test_scene_changes_for_cloth(world: SimWorld, cfg: FoldTowelConfig) -> None:
    m = world.model
    assert m.geom_contype[m.geom("table").id] == 0  # the plane takes the contacts
    assert m.geom_type[m.geom("towel_table").id] == mujoco.mjtGeom.mjGEOM_PLANE
    assert m.actuator_gainprm[world.gripper_act][0] == cfg.grasp.gripper_kp
    assert m.flex_selfcollide[_task(world)._flex] != 0
    assert m.opt.iterations == cfg.physics.iterations


def test_seeded_randomisation(world: SimWorld, cfg: FoldTowelConfig) -> None:
    task = _task(world)
    world.reset(7)
    a, color_a = task.vertices(world.data), task.color_index
    world.reset(8)
    b = task.vertices(world.data)
    world.reset(7)
    np.testing.assert_array_equal(task.vertices(world.data), a)
    assert task.color_index == color_a
    assert np.abs(a - b).max() > 1e-3
    t = cfg.towel
    center = a.mean(axis=0)
    assert t.x_range[0] - 1e-9 <= center[0] <= t.x_range[1] + 1e-9
    assert t.y_range[0] - 1e-9 <= center[1] <= t.y_range[1] + 1e-9
    assert np.allclose(a[:, 2], t.radius)  # flat on the table
    edges = np.linalg.norm(a[1:t.count] - a[: t.count - 1], axis=1)  # along row 0
    np.testing.assert_allclose(edges, t.spacing, atol=1e-9)


def test_same_seed_same_trajectory(world: SimWorld) -> None:
    runs = []
    for _ in range(2):
        world.reset(3)
        world.step(100)
        runs.append(world.data.qpos.copy())
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-9, rtol=0)


# --- success predicate -------------------------------------------------------------------


def test_metrics_flat_folded_crumpled(cfg: FoldTowelConfig) -> None:
    n, s, side = cfg.towel.count, cfg.towel.spacing, cfg.towel.side
    cell = cfg.success.area_cell
    ref = tm.flat_area(n, s, cell)
    flat = tm.flat_grid(n, s, center=(0.5, 0.0), yaw=0.3, z=0.004)
    d = tm.mirror_distances(flat, n)
    assert min(d.values()) > 0.4 * side  # FACTS: flat 0.165 m for L = 0.3
    assert tm.projected_area(flat, n, cell) / ref == pytest.approx(1.0, abs=0.05)
    folded = folded_half(n, s)
    d = tm.mirror_distances(folded, n)
    assert d["diagonal"] < 0.05 * side
    assert 0.45 < tm.projected_area(folded, n, cell) / ref < 0.6
    rng = np.random.default_rng(0)
    crumpled = flat.copy()
    crumpled[:, :2] = 0.55 * (flat[:, :2] - flat[:, :2].mean(0)) + flat[:, :2].mean(0)
    crumpled[:, 2] += rng.uniform(0, 0.01, n * n)
    assert tm.projected_area(crumpled, n, cell) / ref < 0.35  # FACTS: 0.25-0.33


def test_judge(cfg: FoldTowelConfig) -> None:
    n, s = cfg.towel.count, cfg.towel.spacing
    ok = judge(folded_half(n, s), cfg, released=True)
    assert ok.success and ok.fold == "diagonal" and ok.corner_dist <= 2 * cfg.towel.radius + 1e-9
    assert 0.35 <= ok.area_ratio <= 0.65
    assert not judge(folded_half(n, s), cfg, released=False).success
    high = folded_half(n, s)
    high[-1, 2] = cfg.success.max_height + 0.01  # a corner still in the air
    assert not judge(high, cfg, released=True).success
    flat = judge(tm.flat_grid(n, s, z=0.004), cfg, released=True)
    assert not flat.success and not flat.folded
    # Folded in half along the diagonal but the top half shifted: corners apart.
    shifted = folded_half(n, s)
    top = np.divmod(np.arange(n * n), n)[1] > np.divmod(np.arange(n * n), n)[0]
    shifted[top, 0] += 0.3 * cfg.towel.side
    assert not judge(shifted, cfg, released=True).success


def _set_vertices(world: SimWorld, verts: np.ndarray) -> None:
    task = _task(world)
    world.data.qpos[task._qadr] = verts - task._rest - [0.0, 0.0, cfg_radius(world)]
    mujoco.mj_forward(world.model, world.data)


def cfg_radius(world: SimWorld) -> float:
    """The towel root's height: vertex rest positions are relative to it."""
    return float(world.model.body_pos[world.model.body("towel_root").id][2])


def test_predicate_on_qpos_set_towel(world: SimWorld, cfg: FoldTowelConfig) -> None:
    n, s = cfg.towel.count, cfg.towel.spacing
    world.reset(0)
    flat = world.status()
    assert not flat.success and flat.released and flat.low
    assert flat.mirror_dist > 0.4 * cfg.towel.side
    target = folded_half(n, s, center=(0.5, 0.05), yaw=-0.2, radius=cfg.towel.radius)
    _set_vertices(world, target)
    np.testing.assert_allclose(_task(world).vertices(world.data), target, atol=1e-9)
    status = world.status()
    assert status.success, status
    priv = world.privileged_state()
    assert priv["towel_verts"].shape == (n * n, 3) and priv["towel_corners"].shape == (4, 3)
    assert priv["towel_touched"][0] == 0.0
