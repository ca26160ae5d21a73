# Unseen object colours: duck colours none of the standard episodes use.
duck:
  colors:
    - [0.55, 0.20, 0.70, 1.0]
    - [0.20, 0.75, 0.70, 1.0]
    - [0.15, 0.15, 0.18, 1.0]
    - [0.55, 0.35, 0.20, 1.0]
