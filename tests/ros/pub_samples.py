"""Subprocess (``python -m tests.ros.pub_samples N``): publish one sample of every type (full and
empty) on /probe/<Type>, repeatedly."""
import sys
import time

import rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from tests.ros.samples import TYPES, sample

rclpy.init()
node = rclpy.create_node("probe_publisher")
qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                 durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)
pubs = {}
for t in TYPES:
    from drivirl_msgs import msg as M
    pubs[t] = node.create_publisher(getattr(M, t), f"/probe/{t}", qos)
t_end = time.monotonic() + float(sys.argv[1] if len(sys.argv) > 1 else 20)
while time.monotonic() < t_end:
    for t, p in pubs.items():
        p.publish(sample(t, empty=False))
        p.publish(sample(t, empty=True))
    rclpy.spin_once(node, timeout_sec=0.2)
node.destroy_node()
rclpy.shutdown()
