"""Edge fields: the u-derived edge covariance and ``EdgeReliability`` frame ids / decisions."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from geocond_ros.conversions._base import MessageError, _int_id


# --------------------------------------------------------------------------- covariance
def covariance_from_uncertainty(u: Any, translation_norm: Any = 1.0, *, angular_std_deg: Any = None,
                                min_std_deg: float = 0.05, max_std_deg: float = 180.0,
                                min_translation_std: float = 1e-4) -> np.ndarray:
    """6x6 relative-pose covariance from the head's uncertainty, ROS ``PoseWithCovariance`` order.

    Mapping (documented contract of ``EdgeReliability.covariance``):

    * angular scale ``sigma`` [deg]: ``expm1(u)`` (the head's ``u`` is on the teacher's
      ``log(1 + error_deg)`` scale, so this inverts it to an angular error in degrees), or the
      given ``angular_std_deg`` (e.g. a calibrated error quantile) when not ``None``; clipped to
      ``[min_std_deg, max_std_deg]``;
    * rotation: isotropic, ``var = radians(sigma)^2`` [rad^2] on rotation about X, Y, Z;
    * translation: isotropic, ``std = max(2 |t| sin(radians(sigma) / 2), min_translation_std)``
      [world units], the chord swept by a translation of length ``|t|`` (``translation_norm``)
      turned by ``sigma``: the translation-direction error mapped to a displacement;
    * no cross terms, so the matrix is diagonal and positive definite.

    Args:
        u: ``(*)`` uncertainty (finite).
        translation_norm: ``(*)`` or scalar ``|t_ij|`` >= 0 in world units.

    Returns:
        ``(*, 36)`` float64, row-major 6x6 over ``(x, y, z, rot_x, rot_y, rot_z)``.
    """
    uu = np.asarray(u, dtype=np.float64)
    tn = np.asarray(translation_norm, dtype=np.float64)
    if not np.isfinite(uu).all():
        raise MessageError(f"u: non-finite uncertainty {uu[~np.isfinite(uu)].ravel()[:3].tolist()}")
    if not np.isfinite(tn).all() or (tn < 0).any():
        raise MessageError("translation_norm: must be finite and >= 0")
    if not 0 < min_std_deg <= max_std_deg <= 180.0:
        raise MessageError(f"min_std_deg/max_std_deg: need 0 < {min_std_deg} <= {max_std_deg} <= 180")
    if min_translation_std <= 0:
        raise MessageError(f"min_translation_std: {min_translation_std} must be > 0")
    if angular_std_deg is None:
        sigma = np.expm1(np.clip(uu, None, math.log1p(180.0)))
    else:
        sigma = np.asarray(angular_std_deg, dtype=np.float64)
        if not np.isfinite(sigma).all() or (sigma < 0).any():
            raise MessageError("angular_std_deg: must be finite and >= 0")
        sigma = np.broadcast_to(sigma, np.broadcast_shapes(sigma.shape, uu.shape))
    sigma = np.clip(sigma, min_std_deg, max_std_deg)
    sigma, tn = np.broadcast_arrays(sigma, tn)
    rad = np.radians(sigma)
    var_r = rad**2
    var_t = np.maximum(2.0 * tn * np.sin(rad / 2.0), min_translation_std) ** 2
    cov = np.zeros(sigma.shape + (6, 6))
    idx = np.arange(3)
    cov[..., idx, idx] = var_t[..., None]
    cov[..., idx + 3, idx + 3] = var_r[..., None]
    return cov.reshape(sigma.shape + (36,))


# --------------------------------------------------------------------------- edges
EDGE_DECISIONS: tuple[int, ...] = (0, 1, 2, 3)
"""``EdgeReliability`` KEEP, REFINE, PRUNE, REQUEST_VIEWS (the message's constants;
:mod:`geocond_core.control.decisions` uses the same values)."""


def edge_frame_ids(e: Any, prefix: str) -> tuple[int, int]:
    """``(frame_i, frame_j)`` of an ``EdgeReliability``; :class:`MessageError` naming the field
    under ``prefix`` for a frame id outside the int64 range of core frame ids, a self-edge, or a
    decision other than KEEP / REFINE / PRUNE / REQUEST_VIEWS."""
    i, j = _int_id(f"{prefix}.frame_i", e.frame_i), _int_id(f"{prefix}.frame_j", e.frame_j)
    if i == j:
        raise MessageError(f"{prefix}.frame_j: edge joins frame {i} to itself")
    if int(e.decision) not in EDGE_DECISIONS:
        raise MessageError(f"{prefix}.decision: {int(e.decision)} is not KEEP/REFINE/PRUNE/REQUEST_VIEWS (0..3)")
    return i, j
