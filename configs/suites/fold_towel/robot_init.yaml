# Robot initial state: the start pose perturbed by up to 0.15 rad per joint.
start_pose_noise: 0.15
