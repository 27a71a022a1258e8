# Ask the capture side for more views: a tuple has too few trusted edges.

# stamp: of the batch that triggered the request; frame_id: the camera's optical frame.
std_msgs/Header header
# The ImageBatch.batch_id that triggered the request.
uint64 batch_id
# Frame ids (pose-graph node ids) that need more views.
uint64[] frame_ids
# Human-readable reason, e.g. "2 of 10 edges trusted (min 4)".
string reason
# Set-level uncertainty of the tuple (mean u of its edges; higher = worse).
float32 set_uncertainty
