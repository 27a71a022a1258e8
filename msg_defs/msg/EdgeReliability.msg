# Reliability of one relative-pose edge (i -> j) of a batch.

uint8 KEEP=0           # trust the feed-forward pose as is
uint8 REFINE=1         # the gate predicts bundle adjustment improves this edge
uint8 PRUNE=2          # too uncertain: drop the edge from downstream fusion
uint8 REQUEST_VIEWS=3  # too uncertain and poorly conditioned: capture more views

# Pose-graph node ids (ImageBatch.frame_ids) of the two frames.
uint64 frame_i
uint64 frame_j
# Feed-forward relative pose j_from_i = T_j * inv(T_i): maps camera-i coordinates (OpenCV axes)
# to camera-j coordinates; translation in backbone world units (scale is arbitrary up to the
# backbone), rotation as a ROS (x, y, z, w) quaternion.
geometry_msgs/Transform ff_j_from_i
# Refined j_from_i after bundle adjustment; equals ff_j_from_i when refined is false.
geometry_msgs/Transform refined_j_from_i
bool refined
# Pose-level uncertainty u (the head's uncertainty output, log(1 + teacher) scale; higher = worse).
float32 uncertainty
# Refinement gate g in [0, 1]: predicted probability that bundle adjustment lowers the pose error.
float32 gate
# Calibrated probability that the pose error exceeds EdgeReliabilityArray.failure_threshold_deg.
float32 failure_probability
# Fusion weight w = exp(-gamma u) used by rotation averaging; 0 for pruned edges.
float32 weight
# One of KEEP, REFINE, PRUNE, REQUEST_VIEWS.
uint8 decision
# The conditioning features phi, in the order of EdgeReliabilityArray.feature_names (length 7;
# degrees for angles, baseline normalised by the median depth, co-visibility a fraction).
float32[] features
# 6x6 covariance of the recommended relative pose (refined_j_from_i when refined, else ff_j_from_i),
# row-major, in the ROS PoseWithCovariance order (x, y, z, rotation about X, Y, Z): the covariance of
# xi = (rho, phi) in T_true = T_est * Exp(xi) (right perturbation, camera-i axes; rho in the batch's
# translation units^2, phi in rad^2). gtsam's Pose3 tangent is (phi, rho): permute rows and columns
# with [3, 4, 5, 0, 1, 2] before building a noise model. Translation scale is the batch's: the
# learned part of the translation block is its 2-dof direction (tangent to the unit sphere at
# t / |t|); along t it carries the relative length variance scale_std^2 |t|^2. Refined edges: bundle
# adjustment's own covariance of the refined pose where the covariance model has BA scales; others
# learned; both calibrated on validation scenes (geocond_core.control.covariance; docs/conventions.md
# "Edge covariance").
float64[36] covariance
