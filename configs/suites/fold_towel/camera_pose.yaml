# Camera-pose shift: the tripod moved by up to 8 cm and re-aimed by up to 5 cm, per episode.
cameras:
  scene:
    pos_jitter: 0.08
    lookat_jitter: 0.05
