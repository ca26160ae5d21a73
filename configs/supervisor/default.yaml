# Supervisor defaults (supervisor/config.py documents every key). Units: rad, rad/s, m, s;
# positions in the task's world frame (origin at the robot base on the table top, z up).
safety:
  position_margin_rad: 0.02
  # Step-implied velocity/acceleration may use this fraction of the robot's dq_max/ddq_max.
  # The driver's own Ruckig interpolation runs at robot.dynamics_factor below it.
  dynamics_factor: 1.0
  jump_max_rad: 0.15
  swept_points: 5
  # sqrt(det(J J^T)) at the target: 0.01 refused the towel fold (elbow folded near the table
  # edge, w = 0.0098), which is far from rank loss; 0.005 still refuses the singular set.
  manipulability_min: 0.005
  workspace:
    box_min: [-0.40, -0.85, -0.05]
    box_max: [1.00, 0.85, 1.40]
    table_z: 0.0
    table_margin: 0.005
    # The fingertips may touch the table (cloth grasps); their hulls may reach 6 mm below it.
    contact_links:
      fr3: [fr3_leftfinger, fr3_rightfinger]
      panda: [panda_leftfinger, panda_rightfinger]
    contact_depth: 0.006
  disabled_pairs:
    panda: srdf
    fr3: collision/fr3.yaml
  # predicate -> response (clamp | reject_and_hold | safe_stop); clamp only where a
  # nearest admissible target exists (position, jump, velocity, acceleration, gripper).
  rules:
    non_finite: {response: safe_stop}
    position: {response: clamp}
    jump: {response: clamp}
    velocity: {response: clamp}
    acceleration: {response: clamp}
    gripper: {response: clamp}
    self_collision: {response: reject_and_hold}
    workspace: {response: reject_and_hold}
    table: {response: reject_and_hold}
    manipulability: {response: reject_and_hold}
transitions:
  dynamics_factor: 0.3
  rate_hz: 1000.0
handoff:
  teleop_chunks: 4
  chunk_steps: 8
  engage_max_rad: 0.8
  converge_rad_per_step: 0.05
  aligned_rad: 0.02
  leader_stale_s: 0.5
  alert_timeout_s: 10.0
  engage_timeout_s: 10.0
trigger:
  tau: 0.5
  max_handoffs_per_episode: 2
  cooldown_steps: 30
  session_help_budget: 0.2
  budget_min_steps: 450  # the budget's denominator is at least one 30 s episode
  min_step: 1
