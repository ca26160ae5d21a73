# Unseen object colours: cup colours none of the standard episodes use.
cup:
  colors:
    - [0.55, 0.20, 0.70, 1.0]
    - [1.00, 0.50, 0.05, 1.0]
    - [0.10, 0.10, 0.12, 1.0]
    - [0.45, 0.30, 0.15, 1.0]
