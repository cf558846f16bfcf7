# The node's default body (used when neither tree_file nor scene_file is set): a soft
# cantilever, 0.2 x 0.08 x 0.08 m, fixed to a wall at x = 0, with a handle `tip` on its free
# end (x >= 0.175 m). 5 x 2 x 2 cubes (6 tets each: 120 base tets), 1 level (960 leaves).
# Sized to run faster than real time on one core of a 2-core machine, pushed or at rest
# (README, "The ROS 2 node"): E = 0.2 MPa (a firm gel) sags ~1.5 cm under gravity; mass
# damping 4 /s (about 15 % of critical at its first bending mode, ~5 Hz) lets it settle in
# a second or two instead of ringing, as a body in a sim stack is expected to.
# Built on first use and cached under ~/.cache/tet_adaptive_ros/ (keyed by this file's content).
name: node_default
body:
  kind: box
  size: [0.2, 0.08, 0.08]     # m
  cells: [5, 2, 2]
  origin: [0.0, 0.0, 0.0]
levels: 1
stiffness:
  kind: constant
  youngs: 2.0e5               # Pa
  poisson: 0.3
  density: 1000.0             # kg/m^3
estimation:
  T1: 1.0e-2
  T2: 1.0e-4
simulation:
  gravity: [0.0, 0.0, -9.81]
  damping: {mass: 4.0}        # 1/s
  fixed:
    - name: wall
      box: {min: [-1.0, -1.0, -1.0], max: [1.0e-6, 1.0, 1.0]}
  handles:
    - name: tip
      box: {min: [0.175, -1.0, -1.0], max: [1.0, 1.0, 1.0]}
