"""Message <-> core translation: ``sensor_msgs`` / ``geometry_msgs`` / ``msg_defs`` <-> numpy.

Pure functions, no node code. Readers accept rclpy messages *and* rosbags-deserialised
messages (duck typing: array fields may be ``array.array``, ``bytes``, lists or numpy arrays),
so the live nodes and the offline evaluator share one translation. Writers build rclpy
messages.

Conventions (binding, see ``geocond_core``):

* images in the core are ``(H, W, 3)`` uint8 **RGB** (``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``,
  ``mono8`` are read; ``mono8`` is replicated to 3 channels) or ``(H, W)`` float32 (``32FC1``);
* poses are 4x4 float64 camera-from-world (OpenCV axes); ROS quaternions are ``(x, y, z, w)``;
* intrinsics are 3x3 pinhole in pixels; ``BackboneOutput.intrinsics`` is row-major ``9 * S``.

Tolerances: a quaternion is accepted when ``| ||q|| - 1 | <= QUAT_NORM_TOL`` (1e-3; it is
then normalised), a rotation block when ``||R^T R - I||_F <= ROTATION_TOL`` (1e-4, as
:data:`geocond_core.checks.ROTATION_TOL`) and ``det R > 0``. Image sides are limited to
``MAX_IMAGE_DIM`` (8192) pixels.

Every validation error is a :class:`MessageError` (a ``ValueError``) whose message starts with
the offending field's path, e.g. ``"BackboneOutput.depth[2]: 32FC1 image 10x12 does not match
depth[0] 392x518"``.

Modules: :mod:`._base` (tolerances, :class:`MessageError`, time and headers), :mod:`.images`
(images, intrinsics), :mod:`.poses`, :mod:`.batches` (``ImageBatch``, ``BackboneOutput``),
:mod:`.edge_fields` (edge covariance, edge frame ids). Every public name is re-exported here.
"""

from __future__ import annotations

from geocond_ros.conversions._base import (MAX_IMAGE_DIM, QUAT_NORM_TOL, ROTATION_TOL, MessageError, make_header, ns_to_stamp,
                    stamp_to_ns)
from geocond_ros.conversions.batches import (as_transmitted, backbone_output_to_prediction, image_batch_to_arrays,
                                             make_image_batch, prediction_to_backbone_output)
from geocond_ros.conversions.edge_fields import EDGE_DECISIONS, covariance_from_uncertainty, edge_frame_ids
from geocond_ros.conversions.images import (_ENCODINGS, COLOR_ENCODINGS, K_to_camera_info, array_to_image, camera_info_to_K,
                     image_to_array)
from geocond_ros.conversions.poses import (matrices_to_poses, matrix_to_pose, matrix_to_transform, pose_rows_to_matrices,
                                           pose_to_matrix, poses_to_matrices, transform_to_matrix)

__all__ = [
    "EDGE_DECISIONS",
    "edge_frame_ids",
    "MessageError",
    "QUAT_NORM_TOL",
    "ROTATION_TOL",
    "MAX_IMAGE_DIM",
    "COLOR_ENCODINGS",
    "stamp_to_ns",
    "ns_to_stamp",
    "make_header",
    "image_to_array",
    "array_to_image",
    "camera_info_to_K",
    "K_to_camera_info",
    "pose_to_matrix",
    "matrix_to_pose",
    "transform_to_matrix",
    "matrix_to_transform",
    "poses_to_matrices",
    "matrices_to_poses",
    "image_batch_to_arrays",
    "make_image_batch",
    "prediction_to_backbone_output",
    "backbone_output_to_prediction",
    "as_transmitted",
    "pose_rows_to_matrices",
    "covariance_from_uncertainty",
]
