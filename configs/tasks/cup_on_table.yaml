# Rigid pick and place: put the cup, upright, on the black area of the table.
name: cup_on_table
instruction: put the cup on the black area of the table
paraphrases:
  - place the cup onto the black square
  - move the cup to the dark patch on the table
  - set the mug down on the black region
# A scripted pick and place takes about 10 s; 30 s leaves room for a slow policy or a handoff.
time_limit_s: 30.0
start_pose_noise: 0.0
region:
  center: [0.50, -0.25]
  half_size: [0.10, 0.10]
cup:
  radius: 0.03
  height: 0.09
  mass: 0.12
  friction: 1.0
  # Where the cup starts: in front of the robot, left of the target region.
  x_range: [0.40, 0.62]
  y_range: [0.05, 0.30]
  yaw_range: [-3.1416, 3.1416]
  colors:
    - [0.85, 0.15, 0.12, 1.0]
    - [0.15, 0.45, 0.85, 1.0]
    - [0.95, 0.80, 0.20, 1.0]
    - [0.20, 0.70, 0.35, 1.0]
    - [0.90, 0.90, 0.92, 1.0]
cameras:
  # Where a lab puts the L515: on a tripod across the table, looking back at the robot.
  # The stream is the L515's (1280 x 720 colour at 30 fps, depth aligned, ~35 ms latency);
  # it is rendered at 320 x 180 and resized, because CPU rendering costs 30-40 ms a frame.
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
  max_tilt_deg: 15.0
  max_bottom_height: 0.01
  region_margin: 0.0
