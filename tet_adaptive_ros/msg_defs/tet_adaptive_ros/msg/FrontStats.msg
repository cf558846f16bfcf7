# Statistics of one simulated frame: one field per tet_adaptive_ros.sim.FrameStats field, same
# names. An ament_python package cannot generate interfaces, so this definition is the contract
# of the node's typed statistics topic (recorded into MCAP with this text as its schema) and what
# a rosidl package would be generated from. test/test_msgs.py keeps it in step with FrameStats.
std_msgs/Header header      # stamp: simulated time at the end of the frame
uint64 frame                # frames stepped since the start (or the last reset)
float64 time                # s, simulated time at the end of the frame
uint32[] tets_per_level     # front tets on each level after this frame's front update, coarsest first
uint32 front_tets           # front tets in all (sum of tets_per_level)
uint32 refinements          # front tets replaced by their 8 children this frame
uint32 coarsenings          # groups of 8 children replaced by their parent this frame
uint32 hanging              # hanging (eliminated) vertices on the front
uint32 substeps             # fine substeps this frame
float64 dt                  # s, fine substep length (CFL bound of the front)
uint32[] tets_per_rate      # front tets this frame stepped 1, 2, 4, ... fine substeps at once
uint64 tet_updates          # tet force evaluations this frame (the cost that counts)
float64 wall_time           # s, wall time of the frame (stepping + front update)
float64 step_time           # s, wall time of the substeps alone
float64 max_strain          # 1, largest Green strain component on the front
uint32 guard_events         # divergence-guard retries or resets this frame
uint32 guard_resets         # divergence-guard resets this frame
