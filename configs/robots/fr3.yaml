# Franka Research 3 (system version >= 5.9). Limits are the FCI datasheet values;
# the URDF shipped in franky-sim carries the same position limits (a test checks it),
# and the MuJoCo joint ranges are overwritten from here so both simulators and the
# supervisor read one source.
name: fr3
model:
  # "<python package>:<path inside it>": the files ship inside franky-sim, nothing downloads.
  urdf: franky_sim:assets/fr3.urdf
  mjcf: franky_sim:assets/fr3.xml
  mesh_dir: franky_sim:assets/meshes
  package_dir: franky_sim:assets
joints: [fr3_joint1, fr3_joint2, fr3_joint3, fr3_joint4, fr3_joint5, fr3_joint6, fr3_joint7]
# MuJoCo names of the same joints (franky-sim's MJCF keeps the URDF names for the arm).
mjcf_joints: [fr3_joint1, fr3_joint2, fr3_joint3, fr3_joint4, fr3_joint5, fr3_joint6, fr3_joint7]
mjcf_hand_body: hand
tcp_frame: fr3_hand_tcp
# Offset of the TCP from the hand frame along its z axis [m] (URDF fr3_hand_tcp_joint).
tcp_offset: 0.1034
limits:
  q_min: [-2.9007, -1.8361, -2.9007, -3.0770, -2.8763, 0.4398, -3.0508]
  q_max: [2.9007, 1.8361, 2.9007, -0.1169, 2.8763, 4.6216, 3.0508]
  # The FR3 velocity limit is position dependent; this is its rectangular safe set,
  # which holds everywhere inside the position limits.
  dq_max: [2.0, 1.0, 1.5, 1.25, 3.0, 1.5, 3.0]
  ddq_max: [10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0]
  jerk_max: [5000.0, 5000.0, 5000.0, 5000.0, 5000.0, 5000.0, 5000.0]
  tau_max: [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]
# Fraction of the limits above that trajectories may use (franky's relative_dynamics_factor).
# 0.4 keeps the sim arm well inside the FR3's envelope while letting a scripted pick and
# place finish in about 10 s; raise it only with the supervisor's limits in mind.
dynamics_factor: 0.4
# The ready pose Franka Desk uses, elbow up, hand pointing down.
home: [0.0, -0.7854, 0.0, -2.3562, 0.0, 1.5708, 0.7854]
gripper:
  max_width: 0.08   # [m] Franka Hand stroke
  max_speed: 0.1    # [m/s] Franka Hand datasheet
  max_force: 70.0   # [N] continuous grasp force
