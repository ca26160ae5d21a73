"""Geometry of duck_into_cooker, built from primitives with `mujoco.MjSpec`.

Frames and units: metres, world frame as in `task_config` (z up, table top at z = 0).

- Duck: a free body whose frame is the centre of its body ellipsoid; a flat base box
  under it keeps it from rocking, a head sphere on top, a beak and eyes drawn only.
- Cooker: a mocap body (so each episode can move and yaw it without a joint) whose
  frame is the centre of its floor's underside; a square open-top pot (floor and four
  box walls) and a lid on a hinge along the back (+x) top edge. The lid's frame is on
  the hinge axis (its local y); positive angles lift the front edge. A knob, a ball on
  a post near the lid's front edge, is what the gripper pinches: its contact uses
  condim 3 (no torsional friction), so the ball turns freely between the finger pads
  about the pinch axis while the hand follows the hinge arc without rotating.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco

if TYPE_CHECKING:
    from vlaconf.sim.duck_into_cooker import CookerConfig, DuckConfig

BOX = mujoco.mjtGeom.mjGEOM_BOX
SPHERE = mujoco.mjtGeom.mjGEOM_SPHERE
ELLIPSOID = mujoco.mjtGeom.mjGEOM_ELLIPSOID
CAPSULE = mujoco.mjtGeom.mjGEOM_CAPSULE

DUCK_BODY, DUCK_JOINT = "duck", "duck_free"
DUCK_TINTED = ("duck_body", "duck_head")  # geoms that take the episode's colour
COOKER_BODY, LID_BODY, LID_JOINT, KNOB_GEOM = "cooker", "cooker_lid", "lid_hinge", "lid_knob"
LID_THICKNESS = 0.006
KNOB_EDGE_GAP = 0.02  # [m] knob centre to the lid's front edge, along the lid
LID_OVERHANG = 0.008  # [m] the lid reaches past the front wall by this


def knob_offset(c: CookerConfig) -> tuple[float, float]:
    """Knob centre in the lid frame (x, z) [m]: near the front edge, `knob_height` above the lid."""
    outer = c.inner_half_size + c.wall_thickness
    lid_len = 2 * outer + LID_OVERHANG
    return -(lid_len - KNOB_EDGE_GAP), LID_THICKNESS + c.knob_height


def add_duck(spec: mujoco.MjSpec, d: DuckConfig) -> None:
    a, b, c = d.body_half_size
    body = spec.worldbody.add_body(name=DUCK_BODY, pos=[0.4, 0.2, c])
    body.add_freejoint(name=DUCK_JOINT)
    contact = {"friction": [d.friction, 0.01, 0.001], "condim": 4}
    body.add_geom(name="duck_body", type=ELLIPSOID, size=[a, b, c], mass=d.mass * 0.8,
                  rgba=d.colors[0], **contact)
    body.add_geom(name="duck_base", type=BOX, size=[0.55 * a, 0.55 * b, 0.003],
                  pos=[0, 0, -c + 0.003], mass=d.mass * 0.05, rgba=d.colors[0], **contact)
    hr = d.head_radius
    head_pos = [0.6 * a, 0.0, c + 0.4 * hr]
    body.add_geom(name="duck_head", type=SPHERE, size=[hr, 0, 0], pos=head_pos,
                  mass=d.mass * 0.15, rgba=d.colors[0], **contact)
    drawn = {"contype": 0, "conaffinity": 0, "mass": 0}
    body.add_geom(name="duck_beak", type=ELLIPSOID, size=[0.45 * hr, 0.3 * hr, 0.15 * hr],
                  pos=[head_pos[0] + hr, 0, head_pos[2] - 0.2 * hr],
                  rgba=[0.95, 0.5, 0.05, 1], **drawn)
    for side in (-1, 1):
        body.add_geom(name=f"duck_eye_{side + 1}", type=SPHERE, size=[0.12 * hr, 0, 0],
                      pos=[head_pos[0] + 0.6 * hr, side * 0.55 * hr, head_pos[2] + 0.3 * hr],
                      rgba=[0.02, 0.02, 0.02, 1], **drawn)


def add_cooker(spec: mujoco.MjSpec, c: CookerConfig) -> None:
    inner, t, ft = c.inner_half_size, c.wall_thickness, c.floor_thickness
    outer = inner + t
    rim = ft + c.wall_height
    pot = spec.worldbody.add_body(name=COOKER_BODY, pos=[0.5, -0.2, 0], mocap=True)
    # The pot stands still on the table: pot-table contacts would only cost time.
    spec.add_exclude(bodyname1="world", bodyname2=COOKER_BODY)
    solid = {"rgba": c.pot_rgba}
    # The floor box reaches 3 cm into the table (no pot-table contact): a thin box lets a
    # dropped duck sink past its mid-plane and be pushed out underneath.
    sink = 0.03
    pot.add_geom(name="pot_floor", type=BOX, size=[outer, outer, (ft + sink) / 2],
                 pos=[0, 0, (ft - sink) / 2], **solid)
    half_h = c.wall_height / 2
    z = ft + half_h
    for name, pos, size in (("pot_wall_back", [inner + t / 2, 0, z], [t / 2, outer, half_h]),
                            ("pot_wall_front", [-inner - t / 2, 0, z], [t / 2, outer, half_h]),
                            ("pot_wall_left", [0, inner + t / 2, z], [inner, t / 2, half_h]),
                            ("pot_wall_right", [0, -inner - t / 2, z], [inner, t / 2, half_h])):
        pot.add_geom(name=name, type=BOX, size=size, pos=pos, **solid)
    for side in (-1, 1):  # side handles, drawn only
        pot.add_geom(name=f"pot_handle_{side + 1}", type=CAPSULE, size=[0.006, 0, 0],
                     fromto=[-0.025, side * (outer + 0.012), rim - 0.015,
                             0.025, side * (outer + 0.012), rim - 0.015],
                     rgba=[0.1, 0.1, 0.1, 1], contype=0, conaffinity=0)
    _add_lid(pot, c, outer, rim)


def _add_lid(pot: mujoco.MjsBody, c: CookerConfig, outer: float, rim: float) -> None:
    lid_len = 2 * outer + LID_OVERHANG
    # The lid body is a child of the pot: MuJoCo filters parent-child contacts, so the
    # closed lid rests on its joint limit, not on the walls.
    lid = pot.add_body(name=LID_BODY, pos=[outer, 0, rim])
    lid.add_joint(name=LID_JOINT, type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 1, 0],
                  range=[0.0, c.lid_max_open_deg * 3.141592653589793 / 180], limited=True,
                  damping=c.hinge_damping, frictionloss=c.hinge_frictionloss, armature=1e-4)
    lid.add_geom(name="lid_plate", type=BOX, size=[lid_len / 2, outer + 0.004, LID_THICKNESS / 2],
                 pos=[-lid_len / 2, 0, LID_THICKNESS / 2], mass=c.lid_mass * 0.85,
                 rgba=c.lid_rgba)
    kx, kz = knob_offset(c)
    r = c.knob_radius
    lid.add_geom(name="lid_knob_post", type=CAPSULE, size=[0.005, 0, 0],
                 fromto=[kx, 0, LID_THICKNESS, kx, 0, kz - r], mass=c.lid_mass * 0.05,
                 rgba=[0.1, 0.1, 0.1, 1])
    # priority 3 beats the finger pads' 2: this contact uses the knob's condim and friction.
    lid.add_geom(name=KNOB_GEOM, type=SPHERE, size=[r, 0, 0], pos=[kx, 0, kz],
                 mass=c.lid_mass * 0.1, rgba=[0.1, 0.1, 0.1, 1], condim=3, priority=3,
                 friction=[1.5, 0.0, 0.0])
