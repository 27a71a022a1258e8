# One backbone pass over an ImageBatch: per-frame poses, intrinsics, depth and confidence.
# Poses are in the backbone's world frame (anchored on the first frame) and scale.

# stamp: copied from the ImageBatch; frame_id: the backbone's world frame name.
std_msgs/Header header
# The ImageBatch.batch_id this output belongs to.
uint64 batch_id
# Backbone id (e.g. "classical-sift", "vggt") and its version string.
string backbone_name
string backbone_version
# Length S, same order as the ImageBatch.
uint64[] frame_ids
# Length S. Final camera-from-world pose (world-to-camera, OpenCV axes), backbone world units.
geometry_msgs/Pose[] cam_from_world
# Length 9*S, row-major 3x3 pinhole K per frame, pixels of the depth grid.
float64[] intrinsics
# Length S, 32FC1. Predicted z-depth along the optical axis in backbone world units; 0 where invalid.
sensor_msgs/Image[] depth
# Length S, 32FC1. Native confidence normalised to [0, 1] by the adapter (see the backbone's docs);
# 0 where invalid.
sensor_msgs/Image[] confidence
# Length S. True for frames the backbone could not place (their pose is a placeholder).
bool[] lost
# Length L >= 1, first..last iteration of the camera head; the last equals cam_from_world.
CameraHeadIteration[] iterations
# Optional per-pair backbone statistics, row-major S x S (length S*S or 0):
# RANSAC inlier ratio in [0, 1] (classical front-end), otherwise empty.
float32[] inlier_ratio
# Wall-clock time of the backbone pass, seconds.
float64 inference_time
