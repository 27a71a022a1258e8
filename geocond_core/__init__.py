"""GeoCond core: pose-level reliability for feed-forward 3D reconstruction.

Plain Python (numpy / torch); nothing in this package imports ROS. Conventions (binding,
see docs/conventions.md): extrinsics are camera-from-world 4x4 in OpenCV axes (x right,
y down, z forward), float64; relative pose of pair (i, j) is ``T_ij = T_j @ inv(T_i)``;
angles are degrees at every public interface; quaternions are (x, y, z, w).
"""

__version__ = "0.1.0"
