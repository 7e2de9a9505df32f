"""The shipped Foxglove layout: valid JSON in Foxglove's layout format (the SDK's own layout
types produce it), and every topic its panels name is one drivirl publishes."""
from __future__ import annotations

import json
import re

import pytest
import yaml

pytest.importorskip("foxglove", reason="foxglove-sdk is in the venv (`drivirl.py test`)")

from drivirl_nodes.paths import CONFIG_DIR
from drivirl_nodes.ros import foxglove_layout

CONTAINERS = {"split": "items", "tabs": "tabs", "stack": "items"}


def _panels(node):
    if node["type"] == "panel":
        yield node
        return
    assert node["type"] in CONTAINERS, node["type"]
    for item in node[CONTAINERS[node["type"]]]:
        yield from _panels(item["content"])


def _topics(panel) -> set[str]:
    """Topics a panel names: 3D topic settings, plot series and raw-message paths."""
    cfg = panel["config"]
    paths = list(cfg.get("topics", {})) + [p["value"] for p in cfg.get("paths", [])]
    paths += [cfg["topicPath"]] if "topicPath" in cfg else []
    return {re.match(r"(/[A-Za-z0-9_/]+?)(\.|\[|\{|$)", p).group(1) for p in paths}


def _published() -> set[str]:
    cfg = yaml.safe_load((CONFIG_DIR / "foxglove_bridge.yaml").read_text())
    return set(cfg["/**"]["ros__parameters"]["topics"])


def test_layout_is_foxglove_json_and_names_published_topics():
    text = foxglove_layout.LAYOUT_PATH.read_text()
    layout = json.loads(text)
    assert text == foxglove_layout.layout_json(), "shipped file drifted from the generator"
    assert layout["version"] == 1 and set(layout) <= {"version", "variables", "userScripts",
                                                      "content"}
    panels = list(_panels(layout["content"]))
    kinds = {p["panelType"] for p in panels}
    assert {"ThreeDee", "Plot", "RawMessages"} <= kinds
    three_d = next(p for p in panels if p["panelType"] == "ThreeDee")
    assert three_d["config"]["fixedFrame"] == "road" and "/markers" in three_d["config"]["topics"]
    named = set().union(*(_topics(p) for p in panels))
    assert {"/markers", "/diagnostics", "/traffic", "/planner/plan"} <= named
    assert named <= _published(), named - _published()
    plots = " ".join(s["value"] for p in panels if p["panelType"] == "Plot"
                     for s in p["config"]["paths"])
    assert "latency_median_ms" in plots and "human_likeness_last_m" in plots


def test_topic_names_are_found_in_paths():
    assert _topics({"config": {"topicPath": "/planner/candidates.probabilities"}}) == \
        {"/planner/candidates"}
    assert _topics({"config": {"paths": [{"value": '/diagnostics.status[:]{x=="/a"}'}]}}) == \
        {"/diagnostics"}
