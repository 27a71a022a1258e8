# A tuple of S frames handed to a feed-forward backbone in one pass (S >= 2).
# Frame order matters: backbones anchor the tuple on images[0] (its camera frame is the
# backbone's world frame).

# stamp: time of the newest frame in the batch; frame_id: the camera's optical frame.
std_msgs/Header header
# Monotonic id of this batch within a stream; matches BackboneOutput.batch_id.
uint64 batch_id
# Length S. Stream-wide frame keys (pose-graph node ids), unique within the batch.
uint64[] frame_ids
# Length S. Images, encoding rgb8, bgr8 or mono8, all of one size.
sensor_msgs/Image[] images
# Length S, or 0 when intrinsics are unknown (the backbone must then estimate them).
# K in pixels of the corresponding image; distortion is assumed already removed.
sensor_msgs/CameraInfo[] camera_info
