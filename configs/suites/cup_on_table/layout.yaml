# Object layout: the cup starts in a wider and shifted area (closer to the robot and to the
# region, farther out to the left) than the demos cover.
cup:
  x_range: [0.32, 0.70]
  y_range: [-0.02, 0.38]
