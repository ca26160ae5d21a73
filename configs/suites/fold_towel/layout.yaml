# Object layout: the towel starts farther from its standard area and turned more.
towel:
  x_range: [0.40, 0.60]
  y_range: [-0.14, 0.14]
  yaw_range: [-0.6, 0.6]
