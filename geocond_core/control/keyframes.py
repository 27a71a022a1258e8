"""Which frames of a camera stream become keyframes (the ``batcher`` node's step 3).

Policies (:data:`KEYFRAME_POLICIES`): ``all``; ``every_k`` (every ``every``-th valid frame, the
first included); ``motion`` (a frame becomes a keyframe when the mean absolute grey-level
difference, 0..255, between its ``thumbnail``-pixel-wide grey thumbnail and the last keyframe's
is at least ``min_motion`` -- a cheap image-difference proxy of pixel motion; the first frame,
and the first after a change of thumbnail size, is a keyframe). Frames are ``(H, W, 3)`` uint8 RGB.
"""

from __future__ import annotations

import numpy as np

__all__ = ["KEYFRAME_POLICIES", "KeyframeSelector", "grey_thumbnail"]

KEYFRAME_POLICIES = ("all", "every_k", "motion")


def grey_thumbnail(rgb: np.ndarray, width: int) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB -> ``(h, width)`` float32 grey thumbnail (area-averaged, 0..255)."""
    import cv2

    H, W = rgb.shape[:2]
    w = max(1, min(int(width), W))
    h = max(1, int(round(H * w / W)))
    grey = rgb.astype(np.float32).mean(axis=2)
    return cv2.resize(grey, (w, h), interpolation=cv2.INTER_AREA)


class KeyframeSelector:
    """Decides which valid frames become keyframes (see the module docstring)."""

    def __init__(self, policy: str = "all", every: int = 1, min_motion: float = 4.0, thumbnail: int = 64) -> None:
        if policy not in KEYFRAME_POLICIES:
            raise ValueError(f"keyframe_policy: must be one of {KEYFRAME_POLICIES}, got {policy!r}")
        if int(every) < 1:
            raise ValueError(f"keyframe_every: must be >= 1, got {every}")
        if not (np.isfinite(min_motion) and min_motion >= 0):
            raise ValueError(f"min_motion: must be finite and >= 0, got {min_motion}")
        if int(thumbnail) < 4:
            raise ValueError(f"motion_thumbnail: must be >= 4 pixels, got {thumbnail}")
        self.policy, self.every, self.min_motion, self.thumbnail = policy, int(every), float(min_motion), int(thumbnail)
        self.reset()

    def reset(self) -> None:
        self.n_seen = 0
        self._last: np.ndarray | None = None
        self.last_motion = float("nan")

    def __call__(self, rgb: np.ndarray) -> bool:
        """Whether this frame (``(H, W, 3)`` uint8 RGB) is a keyframe; updates the state."""
        k = self.n_seen
        self.n_seen += 1
        if self.policy == "all":
            return True
        if self.policy == "every_k":
            return k % self.every == 0
        thumb = grey_thumbnail(rgb, self.thumbnail)
        if self._last is None or self._last.shape != thumb.shape:
            self._last = thumb
            self.last_motion = float("inf")
            return True
        self.last_motion = float(np.abs(thumb - self._last).mean())
        if self.last_motion >= self.min_motion:
            self._last = thumb
            return True
        return False
