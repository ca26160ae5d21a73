# Articulated pick and place: open the cooker's hinged lid, then put the toy duck in the pot.
name: duck_into_cooker
instruction: open the cooker and put the duck inside
paraphrases:
  - lift the lid of the pot and drop the duck in
  - put the toy duck into the cooker
  - open the lid, then place the rubber duck in the pot
  - place the yellow toy inside the cooking pot after opening it
# The scripted expert opens the lid and places the duck in about 15-20 s; 40 s leaves
# room for a slow policy or a handoff.
time_limit_s: 40.0
start_pose_noise: 0.0
duck:
  body_half_size: [0.032, 0.022, 0.019]  # 64 x 44 x 38 mm body; 60 mm tall with the head
  head_radius: 0.015
  mass: 0.04
  friction: 1.0
  # Where the duck starts: in front of the robot, left of the cooker.
  x_range: [0.40, 0.60]
  y_range: [0.10, 0.28]
  yaw_range: [-3.1416, 3.1416]
  colors:
    - [0.98, 0.85, 0.10, 1.0]
    - [0.95, 0.60, 0.10, 1.0]
    - [0.90, 0.90, 0.92, 1.0]
    - [0.30, 0.60, 0.95, 1.0]
    - [0.90, 0.25, 0.30, 1.0]
cooker:
  inner_half_size: 0.07
  wall_height: 0.07
  wall_thickness: 0.008
  floor_thickness: 0.008
  lid_mass: 0.1
  lid_max_open_deg: 110.0
  hinge_damping: 0.05
  hinge_frictionloss: 0.02
  knob_radius: 0.012
  knob_height: 0.045
  # The pot stands right of the robot's centre line, its hinge on the far side.
  x_range: [0.45, 0.55]
  y_range: [-0.24, -0.16]
  yaw_range: [-0.3, 0.3]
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
  footprint_margin: 0.0
  max_speed: 0.05
