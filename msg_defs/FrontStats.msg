# Statistics of one simulated frame (tet_adaptive_ros.sim.FrameStats), one field each.
# An ament_python package cannot generate interfaces, so this definition is the contract the
# node's statistics topic follows (and what a rosidl package would be generated from).
std_msgs/Header header
float64 sim_time            # s, simulated time at the end of the frame
uint32[] tets_per_level     # front tets on each level, coarsest first
uint32 front_tets
uint32 refinements          # front tets replaced by their children this frame
uint32 coarsenings          # groups of 8 children replaced by their parent this frame
uint32 hanging              # hanging (eliminated) vertices on the front
uint32 substeps
float64 dt                  # s, substep length (CFL bound of the front)
float64 wall_time           # s, wall time of the frame
float64 step_time           # s, wall time of the substeps alone
float64 max_strain          # largest Green strain component on the front
uint32 guard_events         # divergence-guard retries or resets this frame
