"""QoS profiles of the project and the recorder's adaptive subscription QoS."""

from __future__ import annotations

import pytest
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

from geocond_ros.qos import (adapt_subscription_qos, batch_qos, camera_input_qos, describe_qos, latched_qos,
                             output_qos, qos_to_rosbags, rosbags_to_qos)


def test_qos_profiles():
    assert describe_qos(batch_qos(4)) == "reliable/keep_last(4)/volatile" == describe_qos(output_qos(4))
    assert describe_qos(latched_qos()) == "reliable/keep_last(1)/transient_local"
    assert camera_input_qos().reliability == ReliabilityPolicy.BEST_EFFORT
    with pytest.raises(ValueError, match="qos depth"):
        batch_qos(0)
    be, rel, latched = camera_input_qos(), batch_qos(), latched_qos()
    assert adapt_subscription_qos([rel, be]).reliability == ReliabilityPolicy.BEST_EFFORT
    assert adapt_subscription_qos([rel]).reliability == ReliabilityPolicy.RELIABLE
    assert adapt_subscription_qos([latched, latched]).durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert adapt_subscription_qos([latched, rel]).durability == DurabilityPolicy.VOLATILE
    assert adapt_subscription_qos([]).reliability == ReliabilityPolicy.RELIABLE
    rb = qos_to_rosbags(latched)
    assert rb.durability.name == "TRANSIENT_LOCAL" and rb.reliability.name == "RELIABLE" and rb.depth == 1
    back = rosbags_to_qos(qos_to_rosbags(camera_input_qos()), depth=7)  # replayed reliably, always
    assert describe_qos(back) == "reliable/keep_last(7)/volatile"
    assert rosbags_to_qos(rb).durability == DurabilityPolicy.TRANSIENT_LOCAL
