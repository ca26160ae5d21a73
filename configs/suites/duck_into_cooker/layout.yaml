# Object layout: the duck starts in a wider area and the cooker sits farther out and turned
# more than in the demos.
duck:
  x_range: [0.34, 0.66]
  y_range: [0.06, 0.34]
cooker:
  x_range: [0.42, 0.60]
  y_range: [-0.28, -0.14]
  yaw_range: [-0.5, 0.5]
