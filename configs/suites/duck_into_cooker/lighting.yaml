# Lighting shift: brightness x0.35..1.6 and light directions tilted by up to 0.5 rad.
lighting:
  scale_range: [0.35, 1.6]
  tilt: 0.5
