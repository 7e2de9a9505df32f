"""Trainer node: learns reward weights offline from recorded bags and publishes them.

Reads the bags (``/traffic`` + latched ``/road``; truncated bags recovered), runs the protocol
(personalized weights per driver, general weights pooled over drivers, and the ablations) with
the drivers on Dask (``training.train``), writes ``<out_dir>/<driver>.yaml`` + ``general.yaml``
(ablations in ``<out_dir>/<variant>/``; the driving weights in ``<out_dir>/driving/`` unless
``driving: false``, as ``drivirl.py train`` writes them), then publishes the files it wrote
(``training.published_weights``: the driving weights, own, shrunk and general, their summary
saying ``fitted_for: driving``, then the paper's proposed weights, general last, so a depth-1
subscriber gets the general weights; not the ablations) on ``/reward_weights`` (reliable,
transient-local: a late planner still gets them) and keeps them latched until Ctrl-C (or for
``linger_s`` seconds). A closed-loop planner drives with the driving ones, an open-loop planner
plans with the paper's.

Parameters (config/trainer.yaml): bags, data, location, drivers ([] = all with min_scenes),
min_scenes (0 = the mode's default), mode ('clean' | 'paper'), variants, seed, n_train (0 =
default), epochs (0 = default), out_dir ('' = runs/trainer_<date>/weights;
an out_dir holding weights already needs force: true), scheduler ('local' =
LocalCluster on all cores, 'serial', or a Dask scheduler address), n_workers (0 = all cores),
cache_dir, linger_s (< 0: until Ctrl-C), allow_gaps (false: a bag that lost /traffic frames is
refused with one line, as ``drivirl.py train`` refuses it without --allow-gaps).

Online mode (``online_ego`` > 0, ``population`` a population file of ``protocol --types
--out``): no bags; it subscribes /road and /traffic, turns every completed window of that ego
into a training scene (``pipeline.online_adapt``: only frames up to the window's end), updates
the ego's posterior over the population's driver types and publishes each version on
/reward_weights (latched; summary_yaml: version, windows, valid_windows, responsibilities;
training_scenes: the valid windows behind it). Version 0, the population's prior, at start. A
gap in the /traffic frames is counted and logged: the versions after it are not the offline
ones. The population's features say the variant its windows are built with (the paper's eight
or the extended set). When the population file has the general model, each completed window
k is also scored, on /online_curve (drivirl_msgs/OnlineCurvePoint, latched, keep 1000): its
human likeness with version k-1 and with the general model, the points
``online_adapt.offline_curve`` (and ``protocol --online``) compute offline; the Foxglove
layout plots them against windows seen.
"""
from __future__ import annotations

import sys
import time
from datetime import datetime

import rclpy
from drivirl_msgs.msg import OnlineCurvePoint, RewardWeights, RoadDescription, TrafficSnapshot
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.io import conversions as cv
from drivirl_nodes.pipeline import online_adapt, planning, training
from drivirl_nodes.pipeline.personal_validation import ValidationConfig
from drivirl_nodes.ros import launch
from drivirl_nodes.ros.nodes import common


class TrainerNode(Node):
    def __init__(self) -> None:
        super().__init__("drivirl_trainer")
        p = self.declare_parameter
        self.bags = [b for b in p("bags", [""]).value if b]
        self.data = [d for d in p("data", [""]).value if d]
        self.location = p("location", "").value or None
        self.drivers = training.parse_drivers(p("drivers", [""]).value)
        self.min_scenes = int(p("min_scenes", 0).value)
        self.mode = p("mode", "clean").value
        self.variants = [v for v in p("variants", [""]).value if v] or None
        self.seed = int(p("seed", 0).value)
        self.n_train = int(p("n_train", 0).value)
        self.epochs = int(p("epochs", 0).value)
        self.out_dir = launch.weights_out_dir(
            p("out_dir", "").value, datetime.now().strftime("trainer_%Y%m%d_%H%M%S"),
            bool(p("force", False).value))
        self.scheduler = p("scheduler", "local").value
        self.n_workers = int(p("n_workers", 0).value) or None
        self.cache_dir = p("cache_dir", "").value or None
        self.linger_s = float(p("linger_s", -1.0).value)
        self.progress = bool(p("progress", True).value)
        self.allow_gaps = bool(p("allow_gaps", False).value)
        self.driving = bool(p("driving", True).value)
        self.validated = bool(p("validated", False).value)   # + the closed-loop CV model
        self.online_ego = int(p("online_ego", 0).value)
        self.population = p("population", "").value
        self.pub = None

    def run(self) -> None:
        if self.online_ego > 0:
            self.run_online()
            return
        log = self.get_logger()
        sources, labels = training.load_sources(self.bags, self.data, self.location,
                                                self.allow_gaps)
        for lab in labels:
            log.info(f"source: {lab}")
        config = training.make_config(self.mode, self.seed, self.min_scenes or None,
                                      self.n_train or None, self.epochs or None)
        driving = training.make_driving_config(self.seed, self.min_scenes or None,
                                               self.n_train or None, self.epochs or None
                                               ) if self.driving else None
        run = training.train(sources, config, self.drivers, self.variants, self.scheduler,
                             self.n_workers, self.progress, self.cache_dir, labels, driving,
                             ValidationConfig() if driving and self.validated else None)
        res = run.result
        paths = training.write_run(run, self.out_dir, training.run_summary(run, config))
        log.info(f"trained {len(res.personalized)} drivers ({config.mode} mode) in "
                 f"{run.seconds:.1f} s on {run.n_workers} worker(s); wrote {len(paths)} weights "
                 f"files to {self.out_dir}")
        weights = training.published_weights(paths, self.out_dir)
        msgs = [cv.weights_to_msg(w) for w in weights]
        n_driving = sum(planning.fitted_for_driving(w) for w in weights)
        base = common.latched_qos()
        qos = QoSProfile(history=base.history, depth=max(1, len(msgs)),
                         reliability=base.reliability, durability=base.durability)
        self.pub = self.create_publisher(RewardWeights, common.TOPIC_WEIGHTS, qos)
        for m in msgs:
            self.pub.publish(m)
        log.info(f"published {len(msgs)} weight sets on {common.TOPIC_WEIGHTS} (latched): "
                 f"{n_driving} driving, {len(msgs) - n_driving} paper")
        print(f"[trainer] done: {len(msgs)} weight sets ({n_driving} driving, "
              f"{len(msgs) - n_driving} paper) latched on {common.TOPIC_WEIGHTS}, out "
              f"{self.out_dir}", flush=True)
        t_end = time.monotonic() + self.linger_s if self.linger_s >= 0 else float("inf")
        while rclpy.ok() and time.monotonic() < t_end:
            rclpy.spin_once(self, timeout_sec=0.1)


    # ---- online: learn the ego while it drives ------------------------------------------------
    def run_online(self) -> None:
        log = self.get_logger()
        if not self.population:
            raise ConfigError("online mode needs a population file (parameter population; "
                              "written by protocol --types --out DIR)", field="population")
        model, lam = online_adapt.load_population(self.population)
        config = training.make_config(self.mode, self.seed, self.min_scenes or None,
                                      self.n_train or None, self.epochs or None)
        base = common.latched_qos()
        variant = online_adapt.population_variant(model, self.population)
        general = online_adapt.load_general(self.population)
        self.adapter = online_adapt.OnlineAdapter(self.online_ego, model, lam, config, variant,
                                                  general=general)
        self.last_stamp = None
        self.curve_pub = self.create_publisher(OnlineCurvePoint, common.TOPIC_ONLINE_CURVE,
                                               QoSProfile(history=base.history, depth=1000,
                                                          reliability=base.reliability,
                                                          durability=base.durability))
        if general is None:
            log.warning(f"{self.population} has no general model: no /online_curve")
        self.warned_road = False
        self.last_stream_frame: int | None = None
        self.stream_gaps = 0
        self.pub = self.create_publisher(RewardWeights, common.TOPIC_WEIGHTS, QoSProfile(
            history=base.history, depth=100, reliability=base.reliability,
            durability=base.durability))
        # subscribed before the kernels are warmed up: the replay starts once every /traffic
        # subscriber is up (or after its 30 s timeout: a cold compile under load takes longer),
        # and keep-all reliable, as the recorder, holds every frame until the node spins
        self.create_subscription(RoadDescription, common.TOPIC_ROAD, self.on_road,
                                 common.latched_qos())
        self.create_subscription(TrafficSnapshot, common.TOPIC_TRAFFIC, self.on_traffic,
                                 QoSProfile(history=HistoryPolicy.KEEP_ALL,
                                            reliability=ReliabilityPolicy.RELIABLE,
                                            durability=DurabilityPolicy.VOLATILE))
        # kernels compiled/loaded now, not in the first window's callback
        log.info(online_adapt.warm_up())
        self._publish(self.adapter.prior())
        log.info(f"online: ego {self.online_ego}, {model.n_types} driver types ({variant} "
                 f"features) from {self.population}, forgetting {lam}; version 0 (the prior) "
                 "published")
        while rclpy.ok():
            rclpy.spin_once(self, timeout_sec=0.1)

    def on_road(self, msg: RoadDescription) -> None:
        try:
            self.adapter.road = cv.road_from_msg(msg)
        except ValueError as exc:
            self.get_logger().error(f"ignored malformed /road message: {exc}")

    def on_traffic(self, msg: TrafficSnapshot) -> None:
        try:
            snap = cv.snapshot_from_msg(msg)
        except ValueError as exc:
            self.get_logger().error(f"ignored malformed /traffic message: {exc}")
            return
        if self.last_stream_frame is not None and snap.frame != self.last_stream_frame + 1:
            self.stream_gaps += 1
            self.get_logger().error(f"/traffic frame {snap.frame} after "
                                    f"{self.last_stream_frame}: {self.stream_gaps} gap(s)")
        self.last_stream_frame = int(snap.frame)
        if self.adapter.road is None and not self.warned_road:
            self.warned_road = True
            self.get_logger().warning("/traffic before /road: snapshots kept, windows wait")
        n_points = len(self.adapter.points)
        for v in self.adapter.add(snap):
            self._publish(v)
        for pt in self.adapter.points[n_points:]:
            self._publish_point(pt, msg.header.stamp)

    def _publish_point(self, pt: online_adapt.NextWindowHL, stamp) -> None:
        try:
            m = cv.curve_point_to_msg(stamp, str(self.online_ego), pt.windows_seen,
                                      pt.seconds_observed, pt.windows_seen, pt.hl_online_m,
                                      pt.hl_general_m, pt.valid_demo)
        except cv.MessageError as exc:          # never NaN on a topic: counted in the log
            self.get_logger().error(f"online curve point {pt.windows_seen} not published: {exc}")
            return
        self.curve_pub.publish(m)
        print(f"[trainer] online curve: window {pt.windows_seen + 1} HL {pt.hl_online_m:.3f} m "
              f"(general {pt.hl_general_m:.3f} m)", flush=True)

    def _publish(self, v: online_adapt.WeightsVersion) -> None:
        self.pub.publish(cv.weights_to_msg(v.weights))
        self.get_logger().info(f"ego {self.online_ego}: weights version {v.version} "
                               f"({v.windows} windows, {v.valid} valid) published")
        print(f"[trainer] version {v.version}: {v.windows} windows, {v.valid} valid", flush=True)


def main(args=None) -> int:
    return common.run(TrainerNode, args)


if __name__ == "__main__":
    sys.exit(main())
