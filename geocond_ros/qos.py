"""QoS profiles of GeoCond-ROS.

Why not best effort (``qos_profile_sensor_data``) for batches and outputs: an ``ImageBatch``
of five 518x392 rgb8 frames is ~3 MB and a ``BackboneOutput`` carries 2*S float32 maps; DDS
splits such samples into many UDP fragments, and with best effort one lost fragment loses the
whole sample, with no retransmission. Measured on this transport (``reference/ros-jazzy``):
best effort loses 70-85 % of single 518x392 rgb8 images with default socket buffers. Reliable
delivery retransmits lost fragments; a *bounded* ``KEEP_LAST`` depth keeps memory and latency
bounded when a consumer falls behind (the oldest samples are then overwritten; nodes count that
as drops via their sequence / batch ids). Hence:

* :func:`batch_qos` / :func:`output_qos`: RELIABLE, KEEP_LAST(depth), VOLATILE;
* :func:`latched_qos`: RELIABLE, KEEP_LAST(depth), TRANSIENT_LOCAL for low-rate "latest state"
  topics (the pose-graph estimate, model info) that a late subscriber should still get;
* :func:`camera_input_qos`: subscriptions to camera drivers, which often publish best effort:
  a best-effort subscription matches both reliable and best-effort publishers (a reliable one
  would not match a best-effort publisher at all), so ``reliable=False`` is the compatible
  choice for foreign inputs;
* :func:`adapt_subscription_qos`: what a recorder should subscribe with, given the offered QoS
  of the publishers it found (as ``rosbag2`` does).

Depths are parameters of the nodes (``qos_depth``); ``DEFAULT_DEPTH`` is the default.
"""

from __future__ import annotations

from typing import Any, Iterable

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

__all__ = [
    "DEFAULT_DEPTH",
    "reliable_qos",
    "batch_qos",
    "output_qos",
    "latched_qos",
    "diagnostics_qos",
    "camera_input_qos",
    "adapt_subscription_qos",
    "qos_to_rosbags",
    "rosbags_to_qos",
    "describe_qos",
]

DEFAULT_DEPTH: int = 10
"""Default KEEP_LAST depth of batch and output topics."""


def _depth(depth: int) -> int:
    d = int(depth)
    if d < 1:
        raise ValueError(f"qos depth: must be >= 1, got {depth}")
    return d


def reliable_qos(depth: int = DEFAULT_DEPTH, *, transient_local: bool = False) -> QoSProfile:
    """RELIABLE, KEEP_LAST(depth), VOLATILE (or TRANSIENT_LOCAL)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=_depth(depth),
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if transient_local else DurabilityPolicy.VOLATILE)


def batch_qos(depth: int = DEFAULT_DEPTH) -> QoSProfile:
    """``ImageBatch`` topics: reliable, bounded depth, volatile."""
    return reliable_qos(depth)


def output_qos(depth: int = DEFAULT_DEPTH) -> QoSProfile:
    """``BackboneOutput`` / ``EdgeReliabilityArray`` / markers: reliable, bounded depth, volatile."""
    return reliable_qos(depth)


def latched_qos(depth: int = 1) -> QoSProfile:
    """Latest-state topics (late joiners get the last ``depth`` samples): reliable, transient local."""
    return reliable_qos(depth, transient_local=True)


def diagnostics_qos() -> QoSProfile:
    """``/diagnostics``: reliable, depth 10, volatile."""
    return reliable_qos(10)


def camera_input_qos(depth: int = 5, *, reliable: bool = False) -> QoSProfile:
    """Subscriptions to camera streams; best effort by default (matches any publisher)."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=_depth(depth),
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.VOLATILE)


def adapt_subscription_qos(publisher_qos: Iterable[QoSProfile], depth: int = 100) -> QoSProfile:
    """Subscription QoS that matches every given publisher and loses as little as possible.

    RELIABLE unless some publisher is best effort (a reliable reader cannot match it);
    TRANSIENT_LOCAL only when every publisher is transient local (then late-joining gets the
    latched samples; a transient-local reader cannot match a volatile writer). No publisher:
    reliable, volatile.
    """
    profiles = list(publisher_qos)
    best_effort = any(p.reliability == ReliabilityPolicy.BEST_EFFORT for p in profiles)
    latched = bool(profiles) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=_depth(depth),
                      reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def qos_to_rosbags(profile: QoSProfile) -> Any:
    """rclpy ``QoSProfile`` -> ``rosbags.interfaces.Qos`` (for a bag's ``offered_qos_profiles``)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    def t(d: Any) -> QosTime:
        ns = int(d.nanoseconds)
        if ns < 0 or ns >= 2**63 - 1:
            return QosTime(2147483647, 4294967295)  # "infinite", as rosbag2 writes it
        return QosTime(ns // 1_000_000_000, ns % 1_000_000_000)

    return Qos(
        history=QosHistory(int(profile.history)),
        depth=int(profile.depth),
        reliability=QosReliability(int(profile.reliability)),
        durability=QosDurability(int(profile.durability)),
        deadline=t(profile.deadline),
        lifespan=t(profile.lifespan),
        liveliness=QosLiveliness(int(profile.liveliness)),
        liveliness_lease_duration=t(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def rosbags_to_qos(qos: Any, depth: int = DEFAULT_DEPTH) -> QoSProfile:
    """Recorded ``rosbags.interfaces.Qos`` -> the player's profile: always RELIABLE (see module
    doc), the recorded durability when it was TRANSIENT_LOCAL, else VOLATILE."""
    latched = getattr(getattr(qos, "durability", None), "name", "") == "TRANSIENT_LOCAL"
    return reliable_qos(depth, transient_local=latched)


def describe_qos(profile: QoSProfile) -> str:
    """Short text, e.g. ``"reliable/keep_last(10)/volatile"``."""
    hist = profile.history.name.lower()
    if profile.history == HistoryPolicy.KEEP_LAST:
        hist += f"({profile.depth})"
    return f"{profile.reliability.name.lower()}/{hist}/{profile.durability.name.lower()}"
