# All edges of one batch with their reliability.

# stamp: copied from the ImageBatch; frame_id: the backbone's world frame name.
std_msgs/Header header
# The ImageBatch.batch_id these edges belong to.
uint64 batch_id
# Id of the GeoCond checkpoint that produced u and g (name and content hash).
string model_id
# Names of the entries of EdgeReliability.features, in order (length 7).
string[] feature_names
# Pose-error threshold tau of failure_probability, degrees (default 30).
float32 failure_threshold_deg
EdgeReliability[] edges
