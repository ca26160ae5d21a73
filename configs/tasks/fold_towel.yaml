# Deformable: fold the towel in half, corner onto corner, by pinching it (friction only).
name: fold_towel
instruction: fold the towel in half
paraphrases:
  - fold the cloth corner to corner
  - fold the towel into a triangle
  - bring one corner of the towel onto the opposite corner
# A scripted fold takes about 15 s; 40 s leaves room for a slow policy or a handoff.
time_limit_s: 40.0
start_pose_noise: 0.0
towel:
  # 10 x 10 vertices, 0.27 m side: about half the step cost of 13 x 13 (FACTS.md).
  count: 10
  spacing: 0.03
  radius: 0.004
  mass: 0.1
  friction: 0.6
  selfcollide: true
  edge_damping: 0.001
  # The towel's centre, in front of the robot; yaw about the home hand's orientation.
  x_range: [0.45, 0.55]
  y_range: [-0.08, 0.08]
  yaw_range: [-0.35, 0.35]
  colors:
    - [0.85, 0.20, 0.20, 1.0]
    - [0.20, 0.45, 0.85, 1.0]
    - [0.95, 0.85, 0.30, 1.0]
    - [0.30, 0.70, 0.40, 1.0]
    - [0.92, 0.92, 0.95, 1.0]
grasp:
  pad_solref: 0.004
  gripper_kp: 2000.0
physics:
  # Cloth settings that fold by friction (FACTS.md): Newton, 50 iterations, elliptic cones.
  timestep: 0.002
  integrator: implicitfast
  solver: Newton
  iterations: 50
  tolerance: 1.0e-8
  cone: elliptic
  impratio: 10.0
cameras:
  # The L515 on its tripod across the table (see cup_on_table.yaml): 1280 x 720 at 30 fps,
  # rendered at 320 x 180 and resized.
  scene:
    pos: [1.35, 0.0, 0.65]
    lookat: [0.45, 0.0, 0.05]
    fovy_deg: 43.0
    width: 1280
    height: 720
    render_width: 320
    render_height: 180
    depth: true
    fps: 30.0
    latency_s: 0.035
  wrist:
    enabled: false
success:
  max_mirror_frac: 0.15
  max_corner_frac: 0.25
  area_ratio: [0.35, 0.65]
  max_height: 0.04
  area_cell: 0.005
