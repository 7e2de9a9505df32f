"""Helpers of the ROS integration tests: start real node processes, wait, read bags."""
from __future__ import annotations

import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import rclpy.executors
from rclpy.serialization import serialize_message

from drivirl_nodes.io import bagio
from drivirl_nodes.ros import launch


def replay_and_record(tmp_path: Path, source: str, *, rate: float = 0.0, extra: dict | None = None,
                      bag: str = "bag",
                      timeout_s: float = 120.0) -> tuple[Path, subprocess.CompletedProcess]:
    """Recorder + replay as two processes; returns the bag path and the replay's output."""
    rec = launch.start("recorder", {"bag_name": bag, "bags_dir": str(tmp_path)},
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        params = {"source": source, "rate": rate, "wait_for_subscribers": 1, "markers_hz": 2.0}
        params.update(extra or {})
        rep = subprocess.run(launch.node_command("replay", params), capture_output=True, text=True,
                             timeout=timeout_s)
    finally:
        launch.stop([rec])
    return tmp_path / bag, rep


def wait_for(pred, timeout_s: float, period_s: float = 0.05) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(period_s)
    return pred()


def write_messages(path: str | Path, items, custom_data=None) -> Path:
    """Write (topic, msgtype, t_ns, rclpy message) items to a new bag. Here, not in io/bagio:
    serializing rclpy messages needs rclpy, which only ros/ (and tests) may import."""
    with bagio.BagWriter(path, custom_data) as bag:
        for topic, msgtype, t_ns, msg in items:
            bag.add_topic(topic, msgtype)
            bag.write(topic, t_ns, serialize_message(msg))
    return Path(path)


@contextmanager
def spinning(node_factory):
    """rclpy up, the node built by ``node_factory`` spun on a background executor; all torn
    down on exit (the test process owns one context per test)."""
    rclpy.init()
    node = node_factory()
    ex = rclpy.executors.SingleThreadedExecutor()
    ex.add_node(node)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    try:
        yield node
    finally:
        ex.shutdown(timeout_sec=2.0)
        node.destroy_node()
        rclpy.try_shutdown()
        th.join(timeout=2.0)
