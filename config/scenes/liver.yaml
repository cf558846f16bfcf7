# Liver with stiffer vessels (tubes) in a soft background, under gravity, held at the top
# (paper, Fig. 10). Takes the mesh as an argument: the SOFA tet mesh or a surface mesh:
#   tet-adaptive build config/scenes/liver.yaml --mesh ../shared/data/models/liver_sofa_tet596.msh --out liver.tree.npz
#   tet-adaptive build config/scenes/liver.yaml --mesh ../shared/data/models/liver_sofa_5k_remeshed.obj --out liver.tree.npz
# (the body kind follows the file: .msh/.vtk/.vtu/.node/.ele -> tetmesh, .obj/.stl/.ply/.off -> mesh).
# The SOFA liver is Y-up and nominally in cm; it is fitted to 20 cm and put on the ground,
# so the vessel coordinates below are in that frame (x from -0.1 to 0.1 m, z from 0 to ~0.15 m).
name: liver
body:
  kind: tetmesh
  path: ${mesh}
  up: y
  fit_size: 0.2              # m, the longest extent
  on_ground: true
  cells_along_longest: 8     # used when a surface mesh is given
levels: 1
stiffness:
  kind: regions
  youngs: 8.0e3              # Pa, the soft background (parenchyma)
  poisson: 0.45
  density: 1060.0
  regions:                   # later regions win where they overlap
    - name: portal_trunk
      shape: capsule
      a: [-0.080, 0.011, 0.075]
      b: [0.012, -0.013, 0.130]
      radius: 0.008
      youngs: 1.0e5
    - name: branch_left
      shape: capsule
      a: [-0.038, 0.000, 0.100]
      b: [-0.078, 0.025, 0.090]
      radius: 0.006
      youngs: 1.0e5
    - name: branch_right
      shape: capsule
      a: [-0.013, -0.007, 0.115]
      b: [-0.013, -0.022, 0.085]
      radius: 0.005
      youngs: 1.0e5
simulation:
  gravity: [0.0, 0.0, -9.81]
  fixed:
    - name: ligament         # held near the top, as by its ligaments
      sphere: {center: [-0.02, 0.0, 0.15], radius: 0.025}
