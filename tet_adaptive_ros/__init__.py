"""tet_adaptive_ros: adaptive tetrahedral FEM for soft, inhomogeneous elastic bodies.

A library first (tree builder, estimator, simulator: numpy arrays in, arrays out), a
ROS 2 node second. See docs/ARCHITECTURE.md for the data layout and conventions.
"""

__version__ = "0.1.0"
