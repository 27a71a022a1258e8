# Global rotations from weighted rotation averaging over the accepted edges.

# stamp: of the newest edge array used; frame_id: the pose graph's world frame.
std_msgs/Header header
# Length N. Node ids (frame ids) of the estimate.
uint64[] frame_ids
# Length N. World-from-camera rotations R_wc (ROS x, y, z, w quaternions), gauge fixed by the
# first node of the largest connected component.
geometry_msgs/Quaternion[] world_from_camera
# Length N. Per-node residual: mean angle between measured and estimated relative rotations over
# the node's edges, degrees.
float32[] node_residual_deg
# Length N. Connected-component index of each node (0 = largest); only component 0 is anchored.
uint32[] component
# Number of edges used in the solve and number pruned (weight 0 or rejected by the robust solver).
uint32 edges_used
uint32 edges_pruned
# Solver: "chordal_lm", "shonan" or "gnc_tls".
string solver
# Wall-clock solve time, seconds.
float64 solve_time
