"""The safety filter: each rule's predicate and response, the episode log, the hook, the config."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest
import yaml

from vlaconf.configs.loader import ConfigError
from vlaconf.drivers.description import load_robot
from vlaconf.runtime.episode import Command
from vlaconf.supervisor.config import SafetyConfig, default_config_path, load_supervisor_config
from vlaconf.supervisor.gen_disabled_pairs import main as gen_main
from vlaconf.supervisor.safety import SafetyFilter, SafetyFilterHook

DT = 1 / 15
Z = np.zeros(7)
# Found by sampling (seed 1): each collides under the named rule, the home pose under none.
SELF_COLLIDING = np.array([-1.93, 1.68, 0.09, -2.7, 0.7, 3.66, 0.68])  # link0 / link5
# A finger's hull a few mm under the table: allowed (workspace.contact_links, cloth grasps).
FINGER_TOUCHES_TABLE = np.array([-1.38, 0.94, 1.13, -2.66, -0.7, 2.21, 0.99])
BELOW_TABLE = np.array([-1.27, 0.76, 0.76, -3.027, -0.45, 2.54, 1.08])  # the hand under the table
FINGER_DEEP = np.array([-1.07, 0.95, 1.01, -2.26, -0.85, 1.96, 1.29])  # a finger well under it
OUTSIDE_BOX = np.array([-0.52, 0.18, -2.69, -0.87, 0.22, 1.84, 1.73])  # hand behind x_min
# Both ends free; halfway link5 hits the hand.
SWEEP_A = np.array([-2.12, -1.3, -1.11, -1.82, -2.55, 0.5, 0.96])
SWEEP_B = np.array([-0.12, 0.04, 1.82, -0.49, 0.56, 0.66, -2.53])


@pytest.fixture(scope="module")
def fr3():
    return load_robot("fr3")


@pytest.fixture(scope="module")
def cfg() -> SafetyConfig:
    return load_supervisor_config().safety


def make(robot, cfg: SafetyConfig, period_s: float = DT, **safety) -> SafetyFilter:
    return SafetyFilter(robot, cfg.model_copy(update=safety), period_s=period_s)


def check(f: SafetyFilter, q, *, at=None, dq=Z, grip=0.0, step=0):
    """One check with the arm measured at `at` (default: at the target, so the step is zero)."""
    q = np.asarray(q, dtype=float)
    return f.check(q, grip, measured_q=q if at is None else np.asarray(at, float), measured_dq=dq, step=step)


def test_home_passes_unchanged(fr3, cfg):
    res = check(make(fr3, cfg), fr3.home)
    assert res.action == "pass" and res.violations == ()
    np.testing.assert_array_equal(res.q, fr3.home)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_safe_stops_and_latches_until_reset(fr3, cfg, bad):
    f = make(fr3, cfg)
    q = fr3.home.copy()
    q[3] = bad
    res = check(f, q, at=fr3.home)
    assert res.action == "safe_stop" and res.q is None and res.gripper is None
    assert check(f, fr3.home).action == "safe_stop"  # latched: a good target is not sent either
    f.reset()
    assert check(f, fr3.home).action == "pass"


def test_wrong_shape_is_non_finite_rule(fr3, cfg):
    res = make(fr3, cfg).check(np.zeros(6), 0.0, measured_q=fr3.home, measured_dq=Z, step=0)
    assert [v.rule for v in res.violations] == ["non_finite"]


def test_position_clamped_to_limit_minus_margin(fr3, cfg):
    q = fr3.home.copy()
    q[0] = fr3.limits.q_max[0] + 0.05
    res = check(make(fr3, cfg, jump_max_rad=1.0), q, at=q - np.eye(7)[0] * 0.02)
    assert res.action == "clamp" and [v.rule for v in res.violations] == ["position"]
    assert res.q[0] == pytest.approx(fr3.limits.q_max[0] - cfg.position_margin_rad)


def test_position_reject_response_holds(fr3, cfg):
    rules = cfg.rules.model_copy(update={"position": cfg.rules.position.model_copy(
        update={"response": "reject_and_hold"})})
    q = fr3.home.copy()
    q[0] = fr3.limits.q_max[0]
    res = check(make(fr3, cfg, rules=rules), q)
    assert res.action == "hold" and res.q is None


def test_jump_clipped(fr3, cfg):
    # A long period makes the velocity box wider than the jump box: only the jump binds.
    f = make(fr3, cfg, period_s=1.0)
    target = fr3.home + 0.4
    res = check(f, target, at=fr3.home)
    assert [v.rule for v in res.violations] == ["jump"]
    np.testing.assert_allclose(res.q - fr3.home, np.full(7, cfg.jump_max_rad))


def test_velocity_clipped_at_control_period(fr3, cfg):
    f = make(fr3, cfg, jump_max_rad=1.0)
    target = fr3.home.copy()
    target[1] += 0.1  # 1.5 rad/s on joint 2 (limit 1.0)
    res = check(f, target, at=fr3.home, dq=np.eye(7)[1] * 1.0)
    assert [v.rule for v in res.violations] == ["velocity"]
    assert (res.q[1] - fr3.home[1]) / DT == pytest.approx(fr3.limits.dq_max[1])


def test_acceleration_clipped_from_rest(fr3, cfg):
    f = make(fr3, cfg)
    target = fr3.home.copy()
    target[0] += 0.06  # 0.9 rad/s from rest in one period: 13.5 rad/s^2 > 10
    res = check(f, target, at=fr3.home)
    assert [v.rule for v in res.violations] == ["acceleration"]
    v = (res.q[0] - fr3.home[0]) / DT
    assert v / DT == pytest.approx(fr3.limits.ddq_max[0])
    # The next step is judged from the sent target and its implied velocity.
    nxt = check(f, res.q + (res.q - fr3.home), at=fr3.home)
    assert nxt.action == "pass"


def test_gripper_clamped_and_nan_gripper_unchanged(fr3, cfg):
    f = make(fr3, cfg)
    assert check(f, fr3.home, grip=1.5).gripper == 1.0
    res = check(f, fr3.home, grip=float("nan"))
    assert res.gripper is None and res.q is not None and [v.rule for v in res.violations] == ["gripper"]


@pytest.mark.parametrize(("q", "rule"), [(SELF_COLLIDING, "self_collision"), (BELOW_TABLE, "table"),
                                         (OUTSIDE_BOX, "workspace")])
def test_geometric_rules_hold(fr3, cfg, q, rule):
    res = check(make(fr3, cfg), q)
    assert res.action == "hold" and res.q is None
    assert [v.rule for v in res.violations] == [rule]


def test_fingertips_may_touch_the_table_but_not_dig_in(fr3, cfg):
    assert check(make(fr3, cfg), FINGER_TOUCHES_TABLE).action == "pass"
    deep = check(make(fr3, cfg), FINGER_DEEP)
    assert deep.action == "hold" and "fr3_leftfinger / table_contact" in deep.violations[0].detail
    # Without contact links the touching finger is refused like any other link.
    ws = cfg.workspace.model_copy(update={"contact_links": {}})
    strict = check(make(fr3, cfg, workspace=ws), FINGER_TOUCHES_TABLE)
    assert [v.rule for v in strict.violations] == ["table"]


def test_swept_path_catches_a_collision_between_free_endpoints(fr3, cfg):
    # model_copy skips validation: a test-only unbounded jump; B is near singular (w = 0.0005).
    wide = {"jump_max_rad": 10.0, "manipulability_min": 0.0}
    assert check(make(fr3, cfg, period_s=100.0, swept_points=1, **wide), SWEEP_B, at=SWEEP_A).action == "pass"
    res = check(make(fr3, cfg, period_s=100.0, swept_points=2, **wide), SWEEP_B, at=SWEEP_A)
    assert res.action == "hold" and res.violations[0].rule == "self_collision"
    assert "50%" in res.violations[0].detail


def test_manipulability_floor(fr3, cfg):
    res = check(make(fr3, cfg, manipulability_min=0.5), fr3.home)  # home: about 0.08
    assert res.action == "hold" and [v.rule for v in res.violations] == ["manipulability"]


def test_violation_logged_once_per_episode_and_counted(fr3, cfg, caplog):
    f = make(fr3, cfg)
    caplog.set_level(logging.WARNING, logger="vlaconf.supervisor.safety")
    for k in range(3):
        check(f, fr3.home, grip=2.0, step=k)
    assert f.log.counts == {"gripper": 3}
    assert len(f.log.events) == 1 and len(caplog.records) == 1
    ev = f.log.events[0]
    assert ev.step == 0 and ev.commanded == pytest.approx(fr3.home.tolist()) and ev.sent == ev.filtered
    f.check(None, None, measured_q=SELF_COLLIDING, measured_dq=Z, step=4)  # a hold: judged from measured
    held = check(f, SELF_COLLIDING, step=5)
    ev = f.log.events[1]
    assert held.q is None and ev.sent is None and ev.filtered == pytest.approx(SELF_COLLIDING.tolist())
    assert f.report()["safety_counts"] == {"gripper": 3, "self_collision": 1}
    f.reset()
    assert f.report() == {"safety_counts": {}, "safe_stopped": False, "safety_events": []}


def test_hook_replaces_runtime_commands(fr3, cfg):
    from vlaconf.policies.base import Observation

    hook = SafetyFilterHook(make(fr3, cfg))
    hook.on_episode_start(None)
    obs = Observation(q=fr3.home, dq=Z, gripper_width=0.08, gripper_command=0.0, instruction="", step=0,
                      timestamp=0.0)
    ok = hook.on_step(obs, Command(q=fr3.home, gripper=0.3, source="teleop"))
    assert isinstance(ok, Command) and ok.source == "teleop" and ok.gripper == 0.3
    held = hook.on_step(obs, Command(q=None, gripper=None, source="hold"))
    assert held.q is None
    # After the hold the next step is judged from the measured state: here a colliding one.
    at_bad = dataclasses.replace(obs, q=SELF_COLLIDING, step=1)
    bad = hook.on_step(at_bad, Command(q=SELF_COLLIDING, gripper=0.3, source="policy"))
    assert (bad.q, bad.gripper, bad.source) == (None, None, "hold")
    hook.on_episode_end(None)
    assert hook.episodes[0]["safety_counts"] == {"self_collision": 1}


def test_panda_uses_its_srdf():
    f = SafetyFilter(load_robot("panda"), load_supervisor_config().safety, period_s=DT)
    names = {frozenset(p) for p in f.geometry.pair_names}
    assert frozenset(("panda_link0", "panda_link1")) not in names
    assert check(f, load_robot("panda").home).action == "pass"


def test_config_refuses_clamp_where_undefined(tmp_path: Path):
    data = yaml.safe_load(default_config_path().read_text())
    data["safety"]["rules"]["self_collision"] = {"response": "clamp"}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match="cannot clamp"):
        load_supervisor_config(path)
    data["safety"]["rules"]["self_collision"] = {"response": "reject_and_hold", "extra": 1}
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"safety\.rules\.self_collision\.extra"):
        load_supervisor_config(path)


def test_committed_disabled_pairs_match_a_fresh_generation(tmp_path: Path):
    out = tmp_path / "fr3.yaml"
    assert gen_main(["--robot", "fr3", "--samples", "300", "--seed", "3", "--out", str(out)]) == 0
    fresh = yaml.safe_load(out.read_text())["disabled"]
    committed = yaml.safe_load((default_config_path().parent / "collision" / "fr3.yaml").read_text())
    assert "gen_disabled_pairs" in (default_config_path().parent / "collision" / "fr3.yaml").read_text()
    assert {(tuple(p["links"]), p["reason"]) for p in fresh} == \
        {(tuple(p["links"]), p["reason"]) for p in committed["disabled"]}
