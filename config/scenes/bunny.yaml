# Inhomogeneous bunny under gravity: stiff at the bottom (feet), soft at the top (ears),
# standing on the ground (paper, Fig. 8): its surface's lowest point at z = 0 (on_ground), where the
# voxel cover of tets around the surface has its lowest vertices too, on the contact plane (ground z:
# auto, the lowest rest point). Takes the mesh as an argument:
#   tet-adaptive build config/scenes/bunny.yaml --mesh ../shared/data/models/bunny_6.6k.obj --out bunny.tree.npz
name: bunny
body:
  kind: mesh
  path: ${mesh}              # a watertight surface mesh (OBJ/STL/PLY/OFF), kept as the render mesh
  up: y                      # the models in shared/data/models are Y-up
  fit_size: 0.15             # m, the longest extent (about 15 cm)
  on_ground: true            # lowest point at z = 0, centred in x and y
  cells_along_longest: 8     # voxel cells (6 tets each) along the longest extent
levels: 1
stiffness:
  kind: gradient
  axis: z                    # start/end default to the body's bounds along z
  youngs_start: 2.0e5        # Pa at the bottom
  youngs_end: 1.0e4          # Pa at the top
  interpolation: log
  poisson: 0.35
  density: 1000.0
simulation:
  gravity: [0.0, 0.0, -9.81]
  ground: {enabled: true, z: auto, friction: 0.6}   # plane at the lowest rest point (auto); Coulomb friction
