# Sensor noise: four times the colour and depth noise, ten times the depth dropout.
cameras:
  scene:
    noise:
      rgb_std: 8.0
      depth_std_m: 0.004
      depth_std_rel: 0.006
      dropout: 0.05
