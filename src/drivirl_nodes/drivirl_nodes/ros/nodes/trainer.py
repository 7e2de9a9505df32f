"""Trainer node: learns reward weights offline from recorded bags and publishes them.

Reads the bags (``/traffic`` + latched ``/road``; truncated bags recovered), runs the protocol
(personalized weights per driver, general weights pooled over drivers, and the ablations) with
the drivers on Dask (``training.train``), writes ``<out_dir>/<driver>.yaml`` + ``general.yaml``
(ablations in ``<out_dir>/<variant>/``), then publishes every proposed weight set on
``/reward_weights`` (reliable, transient-local: a late planner still gets them; general last,
so a depth-1 subscriber gets the general weights) and keeps them latched until Ctrl-C (or for
``linger_s`` seconds).

Parameters (config/trainer.yaml): bags, data, location, drivers ([] = all with min_scenes),
min_scenes (0 = the mode's default), mode ('clean' | 'paper'), variants, seed, n_train (0 =
default), epochs (0 = default), out_dir ('' = runs/trainer_<date>/weights;
an out_dir holding weights already needs force: true), scheduler ('local' =
LocalCluster on all cores, 'serial', or a Dask scheduler address), n_workers (0 = all cores),
cache_dir, linger_s (< 0: until Ctrl-C), allow_gaps (false: a bag that lost /traffic frames is
refused with one line, as ``drivirl.py train`` refuses it without --allow-gaps).
"""
from __future__ import annotations

import sys
import time
from datetime import datetime

import rclpy
from drivirl_msgs.msg import RewardWeights
from rclpy.node import Node
from rclpy.qos import QoSProfile

from drivirl_nodes.io import conversions as cv
from drivirl_nodes.pipeline import training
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
        self.pub = None

    def run(self) -> None:
        log = self.get_logger()
        sources, labels = training.load_sources(self.bags, self.data, self.location,
                                                self.allow_gaps)
        for lab in labels:
            log.info(f"source: {lab}")
        config = training.make_config(self.mode, self.seed, self.min_scenes or None,
                                      self.n_train or None, self.epochs or None)
        run = training.train(sources, config, self.drivers, self.variants, self.scheduler,
                             self.n_workers, self.progress, self.cache_dir, labels)
        res = run.result
        paths = training.write_weights(res, self.out_dir, training.run_summary(run, config))
        log.info(f"trained {len(res.personalized)} drivers ({config.mode} mode) in "
                 f"{run.seconds:.1f} s on {run.n_workers} worker(s); wrote {len(paths)} weights "
                 f"files to {self.out_dir}")
        msgs = [cv.weights_to_msg(w) for _k, ws in sorted(res.personalized.items())
                for v, w in ws.items() if v == "proposed"]
        if "proposed" in res.general:
            msgs.append(cv.weights_to_msg(res.general["proposed"]))
        base = common.latched_qos()
        qos = QoSProfile(history=base.history, depth=max(1, len(msgs)),
                         reliability=base.reliability, durability=base.durability)
        self.pub = self.create_publisher(RewardWeights, common.TOPIC_WEIGHTS, qos)
        for m in msgs:
            self.pub.publish(m)
        log.info(f"published {len(msgs)} weight sets on {common.TOPIC_WEIGHTS} (latched)")
        print(f"[trainer] done: {len(msgs)} weight sets, out {self.out_dir}", flush=True)
        t_end = time.monotonic() + self.linger_s if self.linger_s >= 0 else float("inf")
        while rclpy.ok() and time.monotonic() < t_end:
            rclpy.spin_once(self, timeout_sec=0.1)


def main(args=None) -> int:
    return common.run(TrainerNode, args)


if __name__ == "__main__":
    sys.exit(main())
