"""Rendered scene layouts: frames and key points per seed, the file format, the batcher."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vlaconf.policies.vla_layouts import LayoutBatcher, Layouts, LayoutsError, render_layouts
from vlaconf.sim.key_points import SIZE


@pytest.fixture(scope="module")
def cup_layouts() -> Layouts:
    return render_layouts("cup_on_table", [5, 6, 5], 64, progress=False)


def test_each_seed_renders_its_own_layout_and_replays(cup_layouts: Layouts) -> None:
    lay = cup_layouts
    assert lay.frames.shape == (3, 64, 64, 3) and lay.frames.dtype == np.uint8
    assert lay.env.shape == (3, SIZE) and list(lay.tasks) == ["cup_on_table"] * 3
    assert np.isfinite(lay.env[:, :3]).all() and np.isnan(lay.env[:, 3:]).all()  # the cup only
    assert 0.0 < lay.env[0, 2] < 0.2  # on the table, not at the origin
    np.testing.assert_array_equal(lay.frames[0], lay.frames[2])  # seed 5 twice: one layout
    np.testing.assert_array_equal(lay.env[0], lay.env[2])
    assert not np.array_equal(lay.env[0], lay.env[1])  # another seed moves the cup
    assert float(np.abs(lay.frames[0].astype(int) - lay.frames[1].astype(int)).mean()) > 1.0


def test_save_load_and_clear_errors(cup_layouts: Layouts, tmp_path: Path) -> None:
    path = tmp_path / "lay.npz"
    cup_layouts.save(path)
    back = Layouts.load(path)
    np.testing.assert_array_equal(back.frames, cup_layouts.frames)
    np.testing.assert_array_equal(back.seeds, [5, 6, 5])
    with pytest.raises(LayoutsError, match="no such layouts file"):
        Layouts.load(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(LayoutsError, match="not a layouts file"):
        Layouts.load(tmp_path / "junk.npz")
    np.savez(tmp_path / "short.npz", frames=cup_layouts.frames, env=cup_layouts.env[:2],
             tasks=cup_layouts.tasks, seeds=cup_layouts.seeds)
    with pytest.raises(LayoutsError, match="'env'"):
        Layouts.load(tmp_path / "short.npz")


def test_batcher_checks_the_input_size(cup_layouts: Layouts) -> None:
    env = cup_layouts.env[:, :3].copy()
    with pytest.raises(LayoutsError, match="64 px, the model takes 128 px"):
        LayoutBatcher(cup_layouts, env, input_size=128)
    img, e = LayoutBatcher(cup_layouts, env, input_size=64).batch(np.random.default_rng(0), 5)
    assert tuple(img.shape) == (5, 3, 64, 64) and float(img.max()) <= 1.0
    assert tuple(e.shape) == (5, 3)


def test_cli_renders_a_file_and_names_bad_arguments(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from vlaconf.policies.vla_cli import main

    out = tmp_path / "l.npz"
    assert main(["layouts", "--tasks", "cup_on_table", "--count", "2", "--size", "64",
                 "--out", str(out)]) == 0
    assert "layouts=2" in capsys.readouterr().out and len(Layouts.load(out)) == 2
    assert main(["layouts", "--tasks", "nope", "--count", "2", "--out", str(out)]) == 2
    assert "no tasks config named 'nope'" in capsys.readouterr().err
    assert main(["layouts", "--tasks", "cup_on_table", "--count", "0", "--out", str(out)]) == 2
    assert "--count must be >= 1" in capsys.readouterr().err
    assert main(["layouts", "--tasks", "cup_on_table", "--count", "2",
                 "--articulated-share", "1.5", "--out", str(out)]) == 2
    assert "--articulated-share must be in [0, 1], got 1.5" in capsys.readouterr().err


def test_articulated_share_opens_the_duck_lid_and_keeps_the_layout() -> None:
    seeds = [11, 12, 13]
    closed = render_layouts("duck_into_cooker", seeds, 64, progress=False)
    opened = render_layouts("duck_into_cooker", seeds, 64, articulated_share=1.0, progress=False)
    again = render_layouts("duck_into_cooker", seeds, 64, articulated_share=1.0, progress=False)
    duck, knob, pot = slice(0, 3), slice(3, 6), slice(6, 9)
    np.testing.assert_array_equal(closed.env[:, duck], opened.env[:, duck])  # same layout
    np.testing.assert_array_equal(closed.env[:, pot], opened.env[:, pot])
    moved = np.linalg.norm(opened.env[:, knob] - closed.env[:, knob], axis=1)
    assert (moved > 0.005).all()  # the knob swings with the lid
    assert (opened.env[:, 5] > closed.env[:, 5]).all()  # the knob rises as the lid swings up
    assert not np.array_equal(opened.frames, closed.frames)  # and the frame shows it
    np.testing.assert_array_equal(opened.frames, again.frames)  # seeded: it replays
    with pytest.raises(LayoutsError, match="articulated share must be in"):
        render_layouts("duck_into_cooker", seeds, 64, articulated_share=-0.1, progress=False)


def test_articulated_share_changes_nothing_for_the_cup(cup_layouts: Layouts) -> None:
    same = render_layouts("cup_on_table", [5, 6, 5], 64, articulated_share=1.0, progress=False)
    np.testing.assert_array_equal(same.frames, cup_layouts.frames)
    np.testing.assert_array_equal(same.env, cup_layouts.env)


def test_near_share_hovers_the_hand_over_a_key_point_and_keeps_the_layout(
        cup_layouts: Layouts) -> None:
    from vlaconf.drivers.description import load_robot
    from vlaconf.policies.ik import PoseIK
    from vlaconf.policies.vla_layouts import NEAR_HEIGHT, NEAR_RADIUS, _pose
    from vlaconf.sim.task_config import load_task
    from vlaconf.sim.world import SimWorld

    near = render_layouts("cup_on_table", [5, 6, 5], 64, near_share=1.0, progress=False)
    np.testing.assert_array_equal(near.env, cup_layouts.env)  # the arm does not move the cup
    assert not np.array_equal(near.frames[1], cup_layouts.frames[1])  # the hand does move
    np.testing.assert_array_equal(near.frames[0], near.frames[2])  # seeded: it replays
    same = render_layouts("cup_on_table", [5, 6], 64, near_share=0.0, progress=False)
    np.testing.assert_array_equal(same.frames, cup_layouts.frames[:2])  # share 0: as before
    robot = load_robot("fr3")
    world = SimWorld(robot.sim_asset(), load_task("cup_on_table"))
    ik = PoseIK(robot.build_pinocchio(), robot.tcp_frame, rest=robot.home)
    down = ik.fk(robot.home)[1]
    for seed, env in zip([5, 6], near.env[:2], strict=True):
        tcp = ik.fk(_pose(world, ik, robot.home, down, seed, 1.0, [0]))[0]
        assert np.linalg.norm(tcp[:2] - env[:2]) < NEAR_RADIUS + 1e-3
        assert NEAR_HEIGHT[0] - 1e-3 < tcp[2] - env[2] < NEAR_HEIGHT[1] + 1e-3
    with pytest.raises(LayoutsError, match="near share must be in"):
        render_layouts("cup_on_table", [5], 64, near_share=1.5, progress=False)
    with pytest.raises(LayoutsError, match=r"near points \['duck'\] are not key points of cup"):
        render_layouts("cup_on_table", [5], 64, near_share=1.0, near_points=["duck"],
                       progress=False)
