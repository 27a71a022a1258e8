# Camera poses of a set of frames, keyed by frame id (e.g. the ground truth of an ImageBatch).

# stamp: of the ImageBatch the poses belong to; frame_id: the world frame of the poses.
std_msgs/Header header
# The ImageBatch.batch_id the poses belong to (0 when not tied to a batch).
uint64 batch_id
# Length N. Frame ids (pose-graph node ids).
uint64[] frame_ids
# Length N. Camera-from-world (world-to-camera), OpenCV axes (x right, y down, z forward); metres.
geometry_msgs/Pose[] cam_from_world
