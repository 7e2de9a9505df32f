"""A node that is publishing when SIGTERM shuts its context down stops quietly: rcl's 'context
is invalid' error after the shutdown is the node stopping (``common.stopped_mid_call``), while
the same error with the context alive is still a failure."""
from __future__ import annotations

import pytest
import rclpy
from std_msgs.msg import Int64

from drivirl_nodes.ros.nodes import common


def test_publish_after_the_context_shut_down_is_a_stop_not_a_crash():
    rclpy.init(args=[])
    try:
        node = rclpy.create_node("drivirl_shutdown_probe")
        pub = node.create_publisher(Int64, "/drivirl_shutdown_probe", 1)
        pub.publish(Int64(data=1))                      # alive: publishing works
        assert not common.stopped_mid_call(RuntimeError("context is invalid"))
    finally:
        rclpy.shutdown()                                # what rclpy's SIGTERM handler does
    with pytest.raises(Exception) as info:
        pub.publish(Int64(data=2))
    assert type(info.value).__name__ == "RCLError"      # the error the planner raised in CI
    assert common.stopped_mid_call(info.value)
    assert not common.stopped_mid_call(ValueError("a real bug"))
