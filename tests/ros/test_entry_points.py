"""Every node starts from its installed entry point (``lib/drivirl_nodes/<node>``, what
``ros2 run drivirl_nodes <node>`` runs), is seen on the ROS graph and stops cleanly on SIGINT."""
from __future__ import annotations

import importlib.metadata
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from drivirl_nodes.core.feature_registry import FEATURE_NAMES
from drivirl_nodes.core.reward import RewardWeights, save_weights
from drivirl_nodes.ros import launch
from tests.ros.helpers import wait_for

rclpy = pytest.importorskip("rclpy", reason="rclpy is provided by `ros2_ws/drivirl.py test`")

NODES = ("replay", "recorder", "forecaster", "planner", "trainer")
GRAPH_TIMEOUT_S = 90.0   # the machine is shared: five Python processes importing numpy and rclpy


def installed_nodes() -> dict[str, str]:
    """console_scripts of the installed distribution: executable name -> module:function."""
    eps = importlib.metadata.distribution("drivirl_nodes").entry_points
    return {ep.name: ep.value for ep in eps if ep.group == "console_scripts"}


def test_every_node_module_has_an_entry_point():
    nodes_dir = Path(launch.__file__).parent / "nodes"
    modules = {p.stem for p in nodes_dir.glob("*.py")} - {"__init__", "common"}
    eps = installed_nodes()
    assert set(NODES) <= modules
    assert modules <= set(eps), f"node modules without an entry point in setup.py NODES: " \
                                f"{sorted(modules - set(eps))}"
    for name, value in eps.items():
        assert value == f"drivirl_nodes.ros.nodes.{name}:main"
        cmd = launch.node_executable(name)
        assert len(cmd) == 1 and Path(cmd[0]).name == name and os.access(cmd[0], os.X_OK)
        assert Path(cmd[0]).parts[-3:-1] == ("lib", "drivirl_nodes")


def _params(node: str, tmp_path: Path, i80_path: Path) -> dict:
    if node == "replay":  # wait (quietly) for subscribers that never come
        return {"source": str(i80_path), "wait_for_subscribers": 50, "wait_timeout_s": 300.0}
    if node == "recorder":
        return {"bag_name": "entry", "bags_dir": str(tmp_path)}
    if node == "forecaster":
        return {"ego_ids": [1]}
    if node == "planner":
        k = len(FEATURE_NAMES)
        weights = np.full(k, -0.1)
        weights[FEATURE_NAMES.index("collision")] = -10.0
        save_weights(RewardWeights("general", FEATURE_NAMES, weights, np.ones(k)),
                     tmp_path / "weights" / "general.yaml")
        return {"ego_ids": [1], "weights_dir": str(tmp_path / "weights")}
    if node == "trainer":  # trains, then keeps its latched weights up until SIGINT
        return {"data": [str(i80_path)], "drivers": ["1"], "scheduler": "serial",
                "variants": ["proposed"], "epochs": 5, "out_dir": str(tmp_path / "out"),
                "progress": False}
    raise AssertionError(node)


def test_entry_points_start_and_stop(tmp_path, i80_path):
    procs, logs = {}, {}
    for node in NODES:
        cmd = launch.node_command(node, _params(node, tmp_path, i80_path))
        assert cmd[0].endswith(f"lib/drivirl_nodes/{node}")
        logs[node] = open(tmp_path / f"{node}.log", "w")  # noqa: SIM115 (closed below)
        procs[node] = subprocess.Popen(cmd, stdout=logs[node], stderr=subprocess.STDOUT,
                                       start_new_session=True)
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    probe = rclpy.create_node("entry_point_probe", context=ctx)
    try:
        want = {f"drivirl_{n}" for n in NODES}

        def all_seen() -> bool:   # on the graph, and the trainer done training (it then lingers)
            return (want <= set(probe.get_node_names())
                    and "[trainer] done" in (tmp_path / "trainer.log").read_text()) or any(
                p.poll() is not None for p in procs.values())

        wait_for(all_seen, GRAPH_TIMEOUT_S, period_s=0.2)
        seen = set(probe.get_node_names())
        died = {n: p.returncode for n, p in procs.items() if p.poll() is not None}
        assert not died and want <= seen, (died, sorted(want - seen), _tails(tmp_path))
        t0 = time.monotonic()
        for p in procs.values():
            p.send_signal(signal.SIGINT)
        codes = {n: p.wait(timeout=60) for n, p in procs.items()}
        assert codes == dict.fromkeys(NODES, 0), (codes, _tails(tmp_path))
        print(f"5 nodes seen on the graph; all stopped on SIGINT in "
              f"{time.monotonic() - t0:.1f} s")
    finally:
        launch.stop(list(procs.values()))
        for fh in logs.values():
            fh.close()
        probe.destroy_node()
        ctx.try_shutdown()
    assert (tmp_path / "entry" / "metadata.yaml").is_file()  # the recorder closed its bag


def _tails(tmp_path: Path) -> dict[str, str]:
    return {p.stem: p.read_text()[-600:] for p in tmp_path.glob("*.log")}
