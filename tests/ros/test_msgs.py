"""drivirl_msgs: every type crosses processes over DDS intact, and round-trips through a bag
(the recorder's writer) decoded by both rosbags and mcap_ros2, empty arrays included."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")
from drivirl_msgs import msg as M  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from drivirl_nodes.io import bagio  # noqa: E402
from drivirl_nodes.ros import launch  # noqa: E402
from tests.ros.helpers import write_messages  # noqa: E402
from tests.ros.samples import TYPES, fields_equal, sample  # noqa: E402

HERE = Path(__file__).resolve().parent


def test_every_type_crosses_processes_intact():
    pub = subprocess.Popen([sys.executable, "-m", "tests.ros.pub_samples", "30"])
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("probe_subscriber", context=ctx)
    got: dict[tuple[str, bool], object] = {}
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)

    def cb(msg, t):
        seqs = [getattr(msg, f) for f, ft in msg.get_fields_and_field_types().items()
                if ft.startswith("sequence")]
        empty = all(len(v) == 0 for v in seqs)
        got[(t, empty)] = msg
    for t in TYPES:
        node.create_subscription(getattr(M, t), f"/probe/{t}", lambda m, t=t: cb(m, t), qos)
    ex = rclpy.executors.SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    t_end = time.monotonic() + 25
    while len(got) < 2 * len(TYPES) and time.monotonic() < t_end:
        ex.spin_once(timeout_sec=0.1)
    pub.kill()
    pub.wait()
    node.destroy_node()
    rclpy.shutdown(context=ctx)
    assert len(got) == 2 * len(TYPES), f"received only {sorted(got)}"
    for (t, empty), msg in got.items():
        assert fields_equal(sample(t, empty=empty), msg) == [], (t, empty)


@pytest.mark.parametrize("empty", [False, True], ids=["full", "empty"])
def test_every_type_roundtrips_through_a_bag(tmp_path, empty):

    items = [(f"/probe/{t}", f"drivirl_msgs/msg/{t}", 1_000_000_000 + i, sample(t, empty=empty))
             for i, t in enumerate(TYPES)]
    bag = write_messages(tmp_path / "bag", items)
    assert (bag / "metadata.yaml").exists()
    reader = bagio.open_reader(bag)
    decoded = {c.topic: reader.deserialize(raw, c.msgtype)
               for c, _t, raw in reader.messages()}
    reader.close()
    assert len(decoded) == len(TYPES)
    for topic, _mt, _t, msg in items:
        assert fields_equal(msg, decoded[topic]) == [], topic
    mcap = next(bag.glob("*.mcap"))
    seen = {}
    with open(mcap, "rb") as fh:
        for _s, channel, _m, ros_msg in make_reader(
                fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            seen[channel.topic] = ros_msg
    assert len(seen) == len(TYPES)
    for topic, _mt, _t, msg in items:
        assert fields_equal(msg, seen[topic]) == [], topic


def test_recorder_node_records_every_type_full_and_empty(tmp_path):
    """Real recorder process, real DDS: every type (full and all-arrays-empty) decodes from the
    recorder's bag with both rosbags and mcap_ros2 and equals what was published."""

    topics = [f"/probe/{t}" for t in TYPES]
    rec = launch.start("recorder", {"bag_name": "probe", "bags_dir": str(tmp_path), "topics": topics},
                       quiet=True)
    pub = subprocess.Popen([sys.executable, "-m", "tests.ros.pub_samples", "6"])
    try:
        pub.wait(timeout=60)
    finally:
        launch.stop([rec, pub])
    bag = tmp_path / "probe"
    reader = bagio.open_reader(bag)
    seen = set()
    for c, _t, raw in reader.messages():
        msg = reader.deserialize(raw, c.msgtype)
        t = c.topic.split("/")[-1]
        seqs = [v for k, v in vars(msg).items() if hasattr(v, "__len__") and not isinstance(v, str)
                and k != "header"]
        empty = all(len(v) == 0 for v in seqs)
        assert fields_equal(sample(t, empty=empty), msg) == [], (t, empty)
        seen.add((t, empty))
    reader.close()
    assert seen == {(t, e) for t in TYPES for e in (False, True)}
    n = 0
    with open(next(bag.glob("*.mcap")), "rb") as fh:
        for _s, ch, _m, msg in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            n += 1
    assert n == sum(c.msgcount for c in bagio.open_reader(bag).connections)
