# Armadillo with equal forces on both hands, no gravity; Young's modulus rises from left (-x)
# to right (+x), so the left (softer) arm stretches more (paper, Fig. 9). Takes the mesh:
#   tet-adaptive build config/scenes/armadillo.yaml --mesh ../shared/data/models/armadillo_7k.obj --out armadillo.tree.npz
name: armadillo
body:
  kind: mesh
  path: ${mesh}
  up: y
  fit_size: 0.2              # m (about 20 cm tall)
  on_ground: true            # feet at z = 0, centred in x and y (the hand positions below assume it)
  cells_along_longest: 10
levels: 1
stiffness:
  kind: gradient
  axis: x                    # start/end default to the body's bounds along x
  youngs_start: 2.0e4        # Pa, left
  youngs_end: 2.0e5          # Pa, right
  interpolation: log
  poisson: 0.35
  density: 1000.0
simulation:
  gravity: [0.0, 0.0, 0.0]
  fixed:
    - name: feet
      box: {min: [-1.0, -1.0, -1.0], max: [1.0, 1.0, 0.01]}    # z <= 1 cm
  handles:                   # equal and opposite pulls on the two fists (fit_size 0.2, on_ground)
    - name: left_hand
      sphere: {center: [-0.074, -0.030, 0.164], radius: 0.015}
      force: [-0.5, 0.0, 0.0]                                   # N, spread over the region's vertices
    - name: right_hand
      sphere: {center: [0.074, -0.035, 0.158], radius: 0.015}
      force: [0.5, 0.0, 0.0]
