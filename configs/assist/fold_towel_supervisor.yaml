# The supervisor of fold_towel's assist profile (fold_towel.yaml): the shipped defaults with
# trigger.tau = 0.785, chosen by `python -m vlaconf.runtime.assist_tau --help-rate 0.3` on the 40
# calibration rollouts (seeds of split 0 of 100-179, NoisyExpert at 0.004 rad) that calibrated
# fold_towel_estimator.safetensors. Made by `bash bench/noisy_chain.sh fold_towel WORK 0.004`.
safety:
  position_margin_rad: 0.02
  dynamics_factor: 1.0
  jump_max_rad: 0.15
  swept_points: 5
  manipulability_min: 0.005
  workspace:
    box_min:
    - -0.4
    - -0.85
    - -0.05
    box_max:
    - 1.0
    - 0.85
    - 1.4
    table_z: 0.0
    table_margin: 0.005
    contact_links:
      fr3:
      - fr3_leftfinger
      - fr3_rightfinger
      panda:
      - panda_leftfinger
      - panda_rightfinger
    contact_depth: 0.006
  disabled_pairs:
    panda: srdf
    fr3: collision/fr3.yaml
  rules:
    non_finite:
      response: safe_stop
    position:
      response: clamp
    jump:
      response: clamp
    velocity:
      response: clamp
    acceleration:
      response: clamp
    gripper:
      response: clamp
    self_collision:
      response: reject_and_hold
    workspace:
      response: reject_and_hold
    table:
      response: reject_and_hold
    manipulability:
      response: reject_and_hold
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
  tau: 0.7852232402205233
  max_handoffs_per_episode: 2
  cooldown_steps: 30
  session_help_budget: 0.2
  budget_min_steps: 450
  min_step: 1
