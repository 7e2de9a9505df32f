"""Forecaster node: /traffic -> /forecast (TrafficForecast) for the vehicles around each ego.

At every planning cycle (snapshots whose frame is a multiple of the period) and for each ego of
interest present in the snapshot, the neighbours within ``neighbour_range_m`` are forecast over
the horizon with ``core.forecasting`` (``scene_with_forecast``: IDM + MOBIL with the paper's
baseline parameters, the ego taking part at constant velocity; or constant velocity).
Every /traffic message is validated (``conversions.snapshot_from_msg``) and passed through the
one stale-frame filter (``pipeline.online.FrameFilter``); refused ones are counted and warned
about (throttled), and the node lives on.

Parameters (config/forecaster.yaml): ego_ids ([0] = none), model (idm_mobil |
constant_velocity), period_s, horizon_s, neighbour_range_m, v0_mps (0 = each vehicle's own speed),
mobil (paper | calibrated: the setting of config/mobil.yaml).
"""
from __future__ import annotations

import sys
import time
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from drivirl_msgs.msg import RoadDescription, TrafficForecast, TrafficSnapshot
from rclpy.node import Node

from drivirl_nodes.core.errors import DataError
from drivirl_nodes.io import conversions as cv
from drivirl_nodes.pipeline import online
from drivirl_nodes.pipeline.forecast_service import ForecastService
from drivirl_nodes.ros.nodes import common

ROAD_WAIT_CYCLES = 100    # cycle frames kept while /road has not arrived (oldest dropped, counted)


class ForecasterNode(Node):
    def __init__(self) -> None:
        super().__init__("drivirl_forecaster")
        p = self.declare_parameter
        self.ego_ids = [int(v) for v in p("ego_ids", [0]).value if int(v) != 0]
        self.model = str(p("model", "idm_mobil").value)
        self.period_s = float(p("period_s", 1.0).value)
        self.horizon_s = float(p("horizon_s", 5.0).value)
        self.service = ForecastService(
            self.model, str(p("mobil", "paper").value),    # config/mobil.yaml setting
            self.horizon_s, float(p("neighbour_range_m", 50.0).value),
            float(p("v0_mps", 0.0).value), str(p("location", "").value))
        if not self.ego_ids:
            self.get_logger().warning("no ego_ids given: nothing to forecast")
        ready = self.service.warm_up()
        if ready:
            self.get_logger().info(ready)
        self.period = online.period_frames(self.period_s)
        self.road = self.service.road
        # cycle frames that came before the (latched) /road: DDS may match /traffic first
        self.before_road: deque = deque(maxlen=ROAD_WAIT_CYCLES)
        self.filter = online.FrameFilter()
        self.malformed = 0
        self.warn_throttle = online.WarningThrottle(1.0)
        self.published = 0
        self.rx_delay_ms = float("nan")   # the last /traffic: published -> received [ms]
        self.times_ms: list[float] = []
        self.pub = self.create_publisher(TrafficForecast, common.TOPIC_FORECAST,
                                         common.forecast_qos())
        self.pub_diag = self.create_publisher(DiagnosticArray, common.TOPIC_DIAGNOSTICS,
                                              common.stream_qos())
        self.create_subscription(RoadDescription, common.TOPIC_ROAD, self.on_road,
                                 common.latched_qos())
        self.create_subscription(TrafficSnapshot, common.TOPIC_TRAFFIC, self.on_traffic,
                                 common.stream_qos(1000))
        self.get_logger().info(f"forecasting {self.model} for egos {self.ego_ids} every "
                               f"{self.period_s:g} s, horizon {self.horizon_s:g} s")

    def _malformed(self, topic: str, exc: Exception) -> None:
        """A refused message: counted, one warning per topic and field and second."""
        self.malformed = common.warn_malformed(self.get_logger(), self.warn_throttle,
                                               self.malformed, topic, exc)

    def on_road(self, msg: RoadDescription) -> None:
        try:
            self.road = cv.road_from_msg(msg)
        except ValueError as exc:
            self._malformed(common.TOPIC_ROAD, exc)
            return
        self.get_logger().info(f"road {self.road.name}: {len(self.road.lanes)} lane bands")
        if self.before_road:
            self.get_logger().info(f"forecasting {len(self.before_road)} cycle frames that "
                                   "arrived before /road")
        self.rx_delay_ms = float("nan")   # not measured for frames held back
        while self.before_road:
            self._forecast_egos(*self.before_road.popleft())

    def on_traffic(self, msg: TrafficSnapshot, info) -> None:
        rx = time.perf_counter()
        self.rx_delay_ms = (time.time() - common.sent_unix_s(info)) * 1e3
        try:
            snap = cv.snapshot_from_msg(msg)
        except ValueError as exc:
            self._malformed(common.TOPIC_TRAFFIC, exc)
            return
        v = self.filter.check(snap.frame, snap.t_s)
        if not v.accepted:
            if self.warn_throttle.ready(v.reason.partition(" snapshot")[0],
                                        time.monotonic()) is not None:
                self.get_logger().warning(f"ignored /traffic {v.reason}")
            return
        if v.resynced:
            self.get_logger().warning(f"/traffic {v.reason}")
        if not online.is_cycle_frame(snap.frame, self.period) or not self.ego_ids:
            return
        if self.road is None:
            if len(self.before_road) == self.before_road.maxlen:
                self.get_logger().warning(
                    f"no /road yet (and no location parameter): frame "
                    f"{self.before_road[0][1].frame} dropped unforecast (keeping the last "
                    f"{ROAD_WAIT_CYCLES} cycle frames)",
                    throttle_duration_sec=5.0)
            self.before_road.append((msg, snap, rx))
            return
        self._forecast_egos(msg, snap, rx)

    def _forecast_egos(self, msg: TrafficSnapshot, snap: cv.Snapshot, rx: float) -> None:
        for ego in self.ego_ids:
            if online.ego_in_snapshot(snap, ego):
                self._forecast(msg, snap, ego, rx)

    def _forecast(self, msg: TrafficSnapshot, snap: cv.Snapshot, ego: int, rx: float) -> None:
        """Forecast, publish, and report the time: compute_ms (the forecast), latency_ms
        (/traffic callback entered -> /forecast published), compute_cpu_ms (this thread's CPU
        time of the forecast: what the wall figures are on an unloaded machine), rx_delay_ms
        (the snapshot published by the replay -> its callback entered here)."""
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            sc = self.service.forecast(snap, ego, self.road)
        except (DataError, KeyError, ValueError, IndexError, ArithmeticError) as exc:
            self.get_logger().warning(f"ego {ego}: no forecast for frame {snap.frame}: {exc}",
                                      throttle_duration_sec=1.0)
            return
        out = cv.forecast_to_msg(snap.t_s, ego, self.model, self.service.dt_s, sc.neighbour_ids,
                                 sc.neighbour_length, sc.neighbour_width, sc.neighbour_x,
                                 sc.neighbour_y, sc.neighbour_vx)
        out.header.stamp = msg.header.stamp   # exactly the snapshot's stamp
        self.pub.publish(out)
        t1, c1 = time.perf_counter(), time.thread_time()
        self.published += 1
        self.times_ms.append((t1 - t0) * 1e3)
        arr = DiagnosticArray()
        arr.header.stamp = msg.header.stamp
        kv = {"ego_id": str(ego), "frame0": str(snap.frame), "model": self.model,
              "vehicles": str(len(sc.neighbour_ids)), "compute_ms": f"{(t1 - t0) * 1e3:.3f}",
              "latency_ms": f"{(t1 - rx) * 1e3:.3f}", "compute_cpu_ms": f"{(c1 - c0) * 1e3:.3f}",
              "rx_delay_ms": f"{self.rx_delay_ms:.3f}"}
        arr.status = [DiagnosticStatus(level=DiagnosticStatus.OK, name=f"drivirl_forecaster: "
                                       f"forecast ego {ego}", hardware_id="drivirl",
                                       values=[KeyValue(key=k, value=v) for k, v in kv.items()])]
        self.pub_diag.publish(arr)

    def close(self) -> None:
        if self.times_ms:
            # print, not the ROS logger: after Ctrl-C the context (and /rosout) is already gone
            print(f"[forecaster] {self.published} forecasts, median "
                  f"{np.median(self.times_ms):.1f} ms", flush=True)


def main(args=None) -> int:
    return common.run(ForecasterNode, args)


if __name__ == "__main__":
    sys.exit(main())
