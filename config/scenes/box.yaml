# The paper's cantilever (Imai et al. 2013, section 6): a 0.4 x 0.1 x 0.1 m box of
# 16 x 4 x 4 cubes (6 tets each: 1536 base tets), 2 levels (98304 leaves), E = 1 MPa,
# fixed to a wall at x = 0 and sagging under gravity.
#   tet-adaptive build config/scenes/box.yaml --out box.tree.npz
name: box
body:
  kind: box
  size: [0.4, 0.1, 0.1]      # m
  cells: [16, 4, 4]
  origin: [0.0, 0.0, 0.0]
levels: 2
stiffness:
  kind: constant
  youngs: 1.0e6              # Pa
  poisson: 0.3
  density: 1000.0            # kg/m^3
estimation:
  T1: 1.0e-2
  T2: 1.0e-4
simulation:                  # read by the simulator (tet_adaptive_ros.sim), not by the builder
  gravity: [0.0, 0.0, -9.81] # m/s^2
  fixed:                     # vertices inside these regions are pinned at rest
    - name: wall
      box: {min: [-1.0, -1.0, -1.0], max: [1.0e-6, 1.0, 1.0]}   # x <= 1e-6: the wall at x = 0
