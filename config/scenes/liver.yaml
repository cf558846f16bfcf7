# Liver with stiffer vessels (tubes) in a soft background, under gravity (paper, Fig. 10), set
# up as a surgical user expects to find it: held over an area, at rest, damped like tissue, with
# a probe to push. Takes a surface mesh, voxelised like the other scenes (45-degree tets):
#   tet-adaptive build config/scenes/liver.yaml --mesh ../shared/data/models/liver_sofa_5k_remeshed.obj --out liver.tree.npz
# SOFA's coarse tet mesh (liver_sofa_tet596.msh) has slivers (smallest dihedral angle 6.2 degrees)
# that force ~150k substeps per second and tear under gravity: `build` refuses it (bound 10
# degrees) unless given --repair-slivers, which voxelises its boundary surface instead.
# The SOFA liver is Y-up and nominally in cm; it is fitted to 20 cm and put on the ground, so the
# coordinates below are in that frame (x from -0.1 to 0.1 m, y from -0.07 to 0.07 m, z from 0
# to 0.154 m; the broad right lobe at -x reaches down to z = 0, the thin left lobe at +x sits
# high, z from 0.07 m).
#
# Supports: the liver hangs from its top (diaphragmatic) surface, where in the body the bare
# area and the coronary and falciform ligaments attach it to the diaphragm: every vertex with
# z >= 0.13 m (the top 2.4 cm, about a fifth of the surface) is fixed. The right lobe's tip
# rests on the plane of the lowest rest point (the organs below; friction 0.5). Started from its
# rest shape, it sags about 8 mm under gravity: the largest Green strain of any front tet peaks
# near 0.26 while it sags in (in voxel-cover tets outside the surface; 0.11 inside it once
# settled) and stays below 0.3 with the probe pushing 1 N, with no guard events
# (test/test_realtime_speed.py and bench/realtime.py check it).
# Damping: mass-proportional 20 /s, about 30 % of critical for the sagging mode (~5 Hz): tissue
# in the body does not ring, a push settles in a few tenths of a second. Kelvin-Voigt stays at
# the default 1e-4 s (more of it would shorten the explicit step).
name: liver
body:
  kind: mesh                 # a .msh/.vtk/.vtu/.node/.ele given on the command line switches to tetmesh
  path: ${mesh}
  up: y
  fit_size: 0.2              # m, the longest extent
  on_ground: true
  cells_along_longest: 8     # voxel cells along the longest extent (1182 base tets, 9456 leaves)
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
  damping: {mass: 20.0}      # 1/s
  fixed:
    - name: diaphragm        # the top surface, held as the ligaments hold it
      box: {min: [-1.0, -1.0, 0.13], max: [1.0, 1.0, 1.0]}
  ground: {enabled: true, z: auto, friction: 0.5}   # what lies below: the plane of the lowest rest point
  handles:
    - name: probe            # the front face of the right lobe, pushed along +y (1 N in bench/realtime.py)
      sphere: {center: [-0.035, -0.066, 0.063], radius: 0.02}
