# One iteration of the backbone's camera head (or its classical analogue: minimal-solver estimate,
# then refinement): a pose for every frame of the batch.

# Length S, same order as BackboneOutput.frame_ids. Camera-from-world (world-to-camera),
# OpenCV axes (x right, y down, z forward); position in the backbone's world units.
geometry_msgs/Pose[] cam_from_world
