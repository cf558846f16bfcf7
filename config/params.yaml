# Parameters of the tet_adaptive_ros node (generated from tet_adaptive_ros/node_params.py;
# `python -m tet_adaptive_ros.node_params > config/params.yaml` rewrites it).
# (r) marks those that may change while the node runs (ros2 param set).
tet_adaptive_sim:
  ros__parameters:
    # tree file (.npz from `tet-adaptive build`) to simulate; wins over scene_file
    tree_file: ""
    # scene YAML to build (cached) and simulate; empty and no tree_file: the built-in default body
    scene_file: ""
    # mesh file that fills ${mesh} in scene_file
    mesh: ""
    # frame of every published header; commands must name it or a handle
    frame_id: "world"
    # simulator frames per second of simulated time, paced to real time [1, 1000] Hz (r)
    sim_rate_hz: 60.0
    # rate of ~/mesh and ~/front_stats (from the latest finished frame) [0.5, 240] Hz (r)
    publish_rate_hz: 30.0
    # rate of ~/front (the front tets' edges); 0 = off [0, 60] Hz (r)
    front_wireframe_rate_hz: 2.0
    # publish /clock in simulated time (r)
    publish_clock: false
    # refinement threshold of the front's indicator; -1 = the body's own (simulation.switching.T3) [-1, 100] (r)
    T3: -1.0
    # mesh colour: youngs (log Young's modulus), level (front level) or strain (Green strain norm) (youngs | level | strain) (r)
    color_by: "youngs"
    # a wrench is zeroed after this long without a newer one (simulated time); 0 = never [0, 3600] s (r)
    command_timeout_s: 0.5
    # largest accepted force (N) and torque (N m) magnitude; also the largest sum of the active pokes' forces [0, 1e+06] N (r)
    max_force_n: 100.0
    # rest-space radius of the patch a /clicked_point pushes [1e-05, 10] m (r)
    poke_radius: 0.01
    # total force of a poke, along the inward surface normal [0, 1e+06] N (r)
    poke_force_n: 2.0
    # how long a poke pushes (simulated time) [0, 60] s (r)
    poke_duration_s: 0.3
    # a clicked point farther than this from the surface is rejected [0, 10] m (r)
    poke_max_distance: 0.02
    # threads of the simulation kernels; 0 = one per core. 1 is the safe default on a machine whose other cores are busy (a parallel step waits for its slowest thread) [0, 256] (r)
    numba_threads: 1
    # record the session to record_path (MCAP); ~/record toggles it (r)
    record: false
    # recording file; empty: tet_adaptive_<date>_<time>.mcap in the working directory
    record_path: ""
    # replace an existing record_path; false refuses it (as ros2 bag record does), so a recording is never lost (r)
    record_overwrite: false
    # rate of ~/mesh in a recording (simulated time) [0, 240] Hz
    record_mesh_rate_hz: 10.0
    # attach the tree file to a recording (replay needs no other file); false records only its content hash (r)
    record_tree: true
