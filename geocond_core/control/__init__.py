"""Control signals the runtime acts on (layer 5): per-edge decisions, the capture rule, the frame
buffer and its eviction policies, keyframe selection and batch windows, bundle-adjustment refinement,
the pose graph's edge bookkeeping, rotation averaging, full-pose fusion and the learned 6 x 6 edge
covariance."""
