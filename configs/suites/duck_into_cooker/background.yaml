# Background and table texture: a checker-textured table in shifted tints, other floors.
table:
  checker: true
  colors:
    - [0.55, 0.60, 0.75, 1.0]
    - [0.75, 0.55, 0.50, 1.0]
    - [0.50, 0.70, 0.55, 1.0]
  floor_colors:
    - [0.15, 0.12, 0.10, 1.0]
    - [0.70, 0.70, 0.72, 1.0]
