# Franka Emika Panda (FER), the second robot description. Files from example-robot-data.
name: panda
model:
  urdf: cmeel.prefix:share/example-robot-data/robots/panda_description/urdf/panda.urdf
  srdf: cmeel.prefix:share/example-robot-data/robots/panda_description/srdf/panda.srdf
  package_dir: cmeel.prefix:share
joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
mjcf_joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
mjcf_hand_body: panda_hand
tcp_frame: panda_hand_tcp
tcp_offset: 0.1034
limits:
  q_min: [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
  q_max: [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]
  dq_max: [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]
  ddq_max: [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]
  jerk_max: [7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]
  tau_max: [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]
dynamics_factor: 0.4
home: [0.0, -0.7854, 0.0, -2.3562, 0.0, 1.5708, 0.7854]
gripper:
  max_width: 0.08
  max_speed: 0.1
  max_force: 70.0
