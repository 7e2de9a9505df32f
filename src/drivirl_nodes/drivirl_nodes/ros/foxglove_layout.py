"""The Foxglove layout shipped in config/foxglove/drivirl_layout.json, built with the SDK's own
layout types (``foxglove.layouts``) so it stays in Foxglove's format.

    python -m drivirl_nodes.ros.foxglove_layout     # rewrites the shipped file

3D view on frame ``road`` with /markers (traffic boxes + ids, lanes, candidates coloured by
probability, the plan); plots of the planner's latency and human likeness from /diagnostics;
raw /traffic, /planner/plan and the candidate probabilities; the online curve of an ego learned
while it drives (/online_curve from the trainer's online mode: human likeness of the next window
[m] against the windows seen, personalized online and general).
"""
from __future__ import annotations

import json
import sys

import foxglove.layouts as fl

from drivirl_nodes.paths import CONFIG_DIR

LAYOUT_PATH = CONFIG_DIR / "foxglove" / "drivirl_layout.json"
_DIAG = '/diagnostics.status[:].values[:]{{key=="{key}"}}.value'


def _plot(title: str, series: list[tuple[str, str]]):
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=_DIAG.format(key=k), label=label) for k, label in series],
        show_legend=True))


def online_curve_plot():
    """HL of the next window vs windows seen (x: the message's windows_seen), both models."""
    return fl.PlotPanel(title="online curve: HL of the next window [m] vs windows seen",
                        config=fl.PlotConfig(
        paths=[fl.PlotSeries(value="/online_curve.hl_online_m", label="personalized online"),
               fl.PlotSeries(value="/online_curve.hl_general_m", label="general")],
        x_axis_val="custom", x_axis_path=fl.PlotXAxisPath(value="/online_curve.windows_seen"),
        x_axis_label="windows seen", y_axis_label="HL of the next window [m]",
        show_legend=True))


def layout():
    """The drivirl layout as a ``foxglove.layouts.Layout``."""
    three_d = fl.ThreeDeePanel(title="road: traffic, candidates, plan", config=fl.ThreeDeeConfig(
        fixed_frame="road", follow_tf="road",
        topics={"/markers": fl.BaseRendererRosMarkerTopicSettings(visible=True)}))
    raw = fl.TabContainer(tabs=[
        fl.TabItem(title="/traffic", content=fl.RawMessagesPanel(
            config=fl.RawMessagesConfig(topic_path="/traffic"))),
        fl.TabItem(title="/planner/plan", content=fl.RawMessagesPanel(
            config=fl.RawMessagesConfig(topic_path="/planner/plan"))),
        fl.TabItem(title="candidate probabilities", content=fl.RawMessagesPanel(
            config=fl.RawMessagesConfig(topic_path="/planner/candidates.probabilities")))])
    plots = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=_plot("planning latency [ms]", [
            ("latency_median_ms", "median"), ("latency_p95_ms", "p95")])),
        fl.SplitItem(content=_plot("human likeness [m] (top-3 min FDE)", [
            ("human_likeness_last_m", "last"), ("human_likeness_mean_m", "mean")])),
        fl.SplitItem(content=online_curve_plot()),
        fl.SplitItem(content=raw)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=three_d), fl.SplitItem(proportion=1, content=plots)]))


def layout_json() -> str:
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


def main() -> int:
    LAYOUT_PATH.parent.mkdir(parents=True, exist_ok=True)
    LAYOUT_PATH.write_text(layout_json())
    print(f"wrote {LAYOUT_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
