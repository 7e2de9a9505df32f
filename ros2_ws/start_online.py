#!/usr/bin/env python3
"""Run the personalized planner online, open loop, on a replayed real source.

    python3 ros2_ws/drivirl.py online --data $DRIVIRL_DATA --ego 54
    python3 ros2_ws/drivirl.py online --ego 54 --mode log-replay --rate 1 --bag myrun
    python3 ros2_ws/drivirl.py online --ego 54 --fit-weights       # no trained weights yet
    python3 ros2_ws/drivirl.py online --ego 54 --closed-loop       # the planner drives ego 54
    python3 ros2_ws/drivirl.py online --ego 54 --adapt --population runs/p/population_proposed.yaml

Starts replay, forecaster, planner and recorder as separate processes, prints a live one-line
status (sim time, plans, median latency, latest human likeness) from the planner's
/diagnostics, and stops everything cleanly on Ctrl-C or when the replay ends (the bag is closed
and readable). A node that dies is reported (name, exit code) and stops the run with a
non-zero exit; SIGTERM/SIGINT to this script or its process group stop every node and close
the bag; a second Ctrl-C while stopping is acknowledged, not a traceback.
Weights (--weights DIR, default config/weights): DIR/<ego>.yaml, else general.yaml; with
neither, it says how to get them, or with --fit-weights fits quick personalized weights
in-process (core.irl on the ego's training scenes from the source), written to
ros2_ws/.cache/online_weights/. --closed-loop drives with DIR/driving/ when it exists (the
driving weights `train` writes: driving/<ego>.yaml, else driving/general.yaml) and says which
file drives; paper weights (no driving/) drive with a one-line warning. --weights-topic
[WAIT_S] (closed loop): the planner also takes driving weights from /reward_weights (a
`train --bag B --publish` run, joined with `--join N`, its ROS_DOMAIN_ID) and answers no world
start before they came (at most WAIT_S s, default 30; then it drives with the directory's
weights, saying so; with none it stops, exit 2); paper weights from the topic never replace
driving ones.

--closed-loop: the planner drives the (one) ego: the replay runs ``core.closed_loop`` in lockstep
with the planner (world start -> reference -> executed period), publishes the simulated ego and
the reacting neighbours on /traffic, and the bag is marked as a closed-loop recording
(``drivirl.closed_loop_ego``), which train and report refuse. No forecaster.

--adapt: learn the (one) ego while it drives: the trainer node in online mode updates the ego's
posterior over the population's driver types (``--population``, written by ``protocol --types
--out DIR``) as each of its windows completes and publishes every version on /reward_weights
(latched, recorded); the planner swaps to each version between cycles. The replay publishes
causal states (``smoothing: causal``), so nothing a window's fit uses comes from the future.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import sys
import threading
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import String

from drivirl_nodes.core.errors import ConfigError, DrivirlError
from drivirl_nodes.core.reward import load_weights, resolve_weights_path, save_weights
from drivirl_nodes.pipeline import online, online_adapt, planning, sources
from drivirl_nodes.pipeline.planning import reads_neighbour_future
from drivirl_nodes.pipeline.training import CLOSED_LOOP_BAG_KEY
from drivirl_nodes.ros import launch
from drivirl_nodes.ros.nodes import common
from drivirl_nodes.ros.nodes.recorder import DEFAULT_TOPICS

CACHE = Path(__file__).resolve().parent / ".cache" / "online_weights"


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="drivirl.py online", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=os.environ.get("DRIVIRL_DATA", ""),
                    help="data directory or file (default $DRIVIRL_DATA)")
    ap.add_argument("--source", default="", help="a specific file (overrides --data)")
    ap.add_argument("--ego", type=int, nargs="+", required=True, help="ego vehicle id(s)")
    ap.add_argument("--mode", choices=("forecast", "log-replay"), default="forecast")
    ap.add_argument("--model", choices=("idm_mobil", "constant_velocity"), default="idm_mobil",
                    help="forecast model (forecast mode)")
    ap.add_argument("--rate", type=float, default=1.0, help="replay rate (x real time)")
    ap.add_argument("--period", type=float, default=1.0, help="planning period [s sim time]")
    ap.add_argument("--temperature", type=float, default=1.0)
    ap.add_argument("--weights", "--weights-dir", dest="weights_dir",
                    default=str(launch.CONFIG / "weights"),
                    help="weights directory (default config/weights; a training run's "
                    "runs/<name>/weights)")
    ap.add_argument("--fit-weights", action="store_true",
                    help="no weights for an ego: fit quick ones in-process from the source")
    ap.add_argument("--start", type=float, default=0.0, help="replay start offset [s]")
    ap.add_argument("--duration", type=float, default=0.0, help="replay duration [s], 0 = all")
    ap.add_argument("--bag", default="", help="bag name under bags/ (default online_<date>)")
    ap.add_argument("--bags-dir", default="", help="where bags go (default <project>/bags)")
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--force", action="store_true",
                    help="replace an existing --bag, once the new recording has succeeded")
    cl = ap.add_argument_group("closed loop")
    cl.add_argument("--closed-loop", action="store_true",
                    help="the planner drives the ego (one --ego); neighbours react")
    cl.add_argument("--max-duration", type=float, default=70.0,
                    help="longest simulated pass [s] (closed loop)")
    cl.add_argument("--selection", choices=("most_probable", "sampled"), default="most_probable")
    cl.add_argument("--seed", type=int, default=0, help="closed-loop seed (sampled selection)")
    cl.add_argument("--driver", default="",
                    help="closed-loop driver model (core.drivers registry: personalized, shrunk, "
                         "general, idm_mobil, constant_velocity, ...; default: the reward driver "
                         "of the ego's weights)")
    cl.add_argument("--reference-timeout", type=float, default=60.0,
                    help="s the replay waits for the planner's reference before stopping (exit 3)")
    cl.add_argument("--weights-topic", type=float, nargs="?", const=30.0, default=0.0,
                    metavar="WAIT_S", help="take the driving weights from /reward_weights "
                    "(`train --publish`): wait up to WAIT_S s (default 30) before the first plan")
    ad = ap.add_argument_group("online adaptation")
    ad.add_argument("--adapt", action="store_true",
                    help="the trainer learns the (one) ego's weights from /traffic as it drives")
    ad.add_argument("--population", default="",
                    help="population file of driver types (protocol --types --out DIR)")
    launch.add_foxglove_args(ap)
    a = ap.parse_args(argv)
    if a.adapt and (len(a.ego) != 1 or a.closed_loop or not a.population):
        fail("error: --adapt learns one --ego, open loop, and needs --population FILE")
    if a.adapt and not Path(a.population).expanduser().is_file():
        fail(f"error: --population {a.population}: no such file")
    if a.closed_loop and len(a.ego) != 1:
        fail(f"error: --closed-loop drives one ego, got --ego {' '.join(map(str, a.ego))}")
    if a.closed_loop and not (a.max_duration > 0 and a.reference_timeout > 0):
        fail("error: --max-duration and --reference-timeout must be > 0")
    if a.weights_topic and not (a.closed_loop and 0 < a.weights_topic < a.reference_timeout):
        fail(f"error: --weights-topic {a.weights_topic:g}: closed loop only, > 0 and shorter "
             f"than --reference-timeout ({a.reference_timeout:g} s: the replay waits that long "
             "for the first reference)")
    return a


def fail(line: str) -> None:
    """One line on stderr, exit code 2 (as the nodes and the other commands do on bad input)."""
    print(line, file=sys.stderr, flush=True)
    raise SystemExit(2)


def check_source(a, source: str):
    """Load the source once and check every ego drives in the replayed window, so a wrong path
    or a wrong --ego stops here with one line (not after starting four nodes / a silent run
    with 0 plans). Returns the loaded source (reused by --fit-weights)."""
    try:
        src = sources.load_source(source or None)
        window = sources.select(src.tracks, start_offset_s=a.start, duration_s=a.duration)
    except DrivirlError as exc:
        fail(f"error: {exc}")
    ids = np.unique(window.vehicle_id)
    missing = [e for e in a.ego if e not in set(ids.tolist())]
    if missing:
        sample = ", ".join(str(int(i)) for i in ids[:12]) + (", ..." if len(ids) > 12 else "")
        fail(f"error: ego {' '.join(map(str, missing))} not in {src.label} (window start "
             f"{a.start:g} s, duration {a.duration or 'all'} s); {len(ids)} vehicles there: {sample}")
    return src


def resolve_or_fit(a, source: str, src=None) -> str:
    """The weights directory to use; fits quick weights for egos without any (--fit-weights)."""
    missing = []
    for ego in a.ego:
        if a.weights_topic:
            print(f"[drivirl] ego {ego}: takes driving weights from {common.TOPIC_WEIGHTS} "
                  f"(waits up to {a.weights_topic:g} s for them before its first plan)",
                  flush=True)
        try:
            if a.closed_loop:
                closed_loop_line(a, ego)
            else:
                print(f"[drivirl] ego {ego}: weights "
                      f"{resolve_weights_path(a.weights_dir, ego)}", flush=True)
        except ConfigError:
            if a.weights_topic:      # the topic's or none: the planner says which, or stops
                print(f"[drivirl] ego {ego}: no weights in {a.weights_dir}", flush=True)
                continue
            missing.append(ego)
    if not missing:
        return a.weights_dir
    if not a.fit_weights:
        fail(f"error: {missing_weights_line(a.weights_dir, missing)}")

    out = CACHE / datetime.now().strftime("%Y%m%d_%H%M%S")
    out.mkdir(parents=True, exist_ok=True)
    for ego in a.ego:                      # keep the found ones, fit the missing ones
        if ego not in missing:
            shutil.copy(resolve_weights_path(a.weights_dir, ego), out / f"{ego}.yaml")
    src = src or sources.load_source(source or None)
    for ego in missing:
        print(f"[drivirl] QUICK START: fitting weights for ego {ego} in-process (max-ent IRL on "
              f"its training scenes of {src.label}); not the trainer's weights", flush=True)
        w = online.fit_quick_weights(src.tracks, src.road, ego)
        p = save_weights(w, out / f"{ego}.yaml")
        print(f"[drivirl] ego {ego}: quick weights {p} (train log-likelihood "
              f"{w.summary.get('log_likelihood', float('nan')):.3f})", flush=True)
    return str(out)


def closed_loop_line(a, ego: int) -> None:
    """The start line of --closed-loop: which weights file drives (``<weights>/driving/`` when
    ``train`` wrote it, as the planner node picks it), or a one-line warning when they are the
    paper's weights, not fitted for driving. ConfigError when there are none."""
    path = planning.closed_loop_weights_path(a.weights_dir, ego, a.driver)
    try:
        weights = load_weights(path)
    except ConfigError as exc:
        fail(f"error: {exc}")
    warn, line = planning.closed_loop_weights_note(weights, path, a.driver)
    print(f"[drivirl] {'WARNING: ' if warn else ''}ego {ego} {line}", flush=True)


def adapt_prior(a) -> str:
    """--adapt: the planner starts with the population's prior (version 0, as the trainer
    publishes it), written to the cache as the ego's weights file."""
    try:
        model, lam = online_adapt.load_population(Path(a.population).expanduser())
    except DrivirlError as exc:
        fail(f"error: {exc}")
    out = CACHE / datetime.now().strftime("adapt_%Y%m%d_%H%M%S_%f")
    prior = online_adapt.version_weights(model, a.ego[0], 0, np.exp(model.log_pi),
                                         np.exp(model.log_pi) @ model.theta, 0, lam, -1)
    p = save_weights(prior.weights, out / f"{a.ego[0]}.yaml")
    print(f"[drivirl] ego {a.ego[0]}: adapting online from the population prior {p}", flush=True)
    return str(out)


def missing_weights_line(weights_dir: str, missing: list[int]) -> str:
    """Where weights come from (``train`` writes ``runs/<name>/weights``), and which training
    runs already hold some for these egos."""
    ids = " ".join(map(str, missing))
    found = sorted({str(d.parent.relative_to(launch.ROOT)) if d.is_relative_to(launch.ROOT)
                    else str(d.parent)
                    for e in missing for d in launch.RUNS.glob(f"*/weights/{e}.yaml")}
                   | {str(d.parent.relative_to(launch.ROOT)) for d in
                      launch.RUNS.glob("*/weights/general.yaml")})
    hint = (f"weights of a training run are in {', '.join(found)}: add --weights "
            f"{found[0]}" if found else
            "train them first (python3 ros2_ws/drivirl.py train --data FILE --name NAME writes "
            "runs/NAME/weights, then --weights runs/NAME/weights)")
    return (f"no weights for ego {ids} in {weights_dir} (neither {missing[0]}.yaml nor "
            f"general.yaml): {hint}, or add --fit-weights for quick in-process ones")


class Status:
    """Listens to /diagnostics and prints one live status line."""

    def __init__(self, egos: list[int]) -> None:
        rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = rclpy.create_node("drivirl_online_status")
        self.values: dict[int, dict] = {}
        self.node.create_subscription(DiagnosticArray, common.TOPIC_DIAGNOSTICS, self.on_diag,
                                      common.stream_qos())
        self.closed_loop = ""        # how the closed-loop drive went (the replay's status)
        self.closed_loop_seen = threading.Event()
        self.node.create_subscription(String, common.TOPIC_REPLAY_STATUS, self.on_status,
                                      common.latched_qos())
        self.ex = rclpy.executors.SingleThreadedExecutor()
        self.ex.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()
        self.tty = sys.stdout.isatty()
        self.last_print = 0.0

    def _spin(self) -> None:
        try:
            self.ex.spin()
        except Exception:
            pass

    def on_diag(self, msg) -> None:
        for s in msg.status:
            if s.name.startswith("drivirl_planner: status ego"):
                kv = {k.key: k.value for k in s.values}
                self.values[int(kv["ego_id"])] = kv

    def on_status(self, msg) -> None:
        kv = dict(x.split("=", 1) for x in msg.data.split() if "=" in x)
        if "driven_s" in kv:
            event = kv.get("event", "?").replace("_", " ")
            self.closed_loop = (
                f"{kv['driven_s']} s driven in {kv.get('periods', '?')} planning periods "
                f"({event}); ADE to the human {kv.get('ade_m', '?')} m, FDE "
                f"{kv.get('fde_m', '?')} m; {kv.get('reacted', '?')} neighbours reacted")
            self.closed_loop_seen.set()

    def line(self) -> str:
        if not self.values:
            return "waiting for the planner..."
        parts = []
        sim = max(float(v["sim_time_s"]) for v in self.values.values())
        for ego, v in sorted(self.values.items()):
            hl = v["human_likeness_last_m"]
            hl = f"{float(hl):.2f} m" if hl != "nan" else "-"
            parts.append(f"ego {ego}: {v['plans']} plans, median {v['latency_median_ms']} ms, "
                         f"{v['deadline_misses']} late, HL {hl} [{v['state']}]")
        return f"sim t={time.strftime('%H:%M:%S', time.gmtime(sim))}.{int(sim * 10) % 10} | " + " | ".join(parts)

    def show(self, force: bool = False) -> None:
        now = time.monotonic()
        if self.tty:
            print("\r" + self.line()[:200].ljust(200), end="", flush=True)
        elif force or now - self.last_print > 5.0:
            print("[drivirl] " + self.line(), flush=True)
            self.last_print = now

    def close(self) -> None:
        self.ex.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        rclpy.try_shutdown()


def _start_nodes(sup: launch.Supervisor, a, source: str, weights_dir: str, bag: str) -> int:
    """Recorder, planner, forecaster (forecast mode); returns how many /traffic subscribers
    the replay waits for."""
    mode = "closed_loop" if a.closed_loop else a.mode.replace("-", "_")
    if not a.no_record:
        rec = {"bag_name": bag, "bags_dir": a.bags_dir, "metadata": [
            f"drivirl.source={source or 'synthetic'}", f"drivirl.online_egos={a.ego}",
            f"drivirl.online_mode={mode}"]}
        if a.closed_loop:   # a simulated ego is no human demonstration: train/report refuse it
            rec["metadata"].append(f"{CLOSED_LOOP_BAG_KEY}={a.ego[0]}")
            rec["topics"] = [*DEFAULT_TOPICS, common.TOPIC_WORLD_START, common.TOPIC_REFERENCE]
        sup.start("recorder", rec)
    planner = {"ego_ids": a.ego, "period_s": a.period, "weights_dir": weights_dir,
               "temperature": a.temperature}
    if a.closed_loop:
        planner.update(closed_loop=True, closed_loop_selection=a.selection,
                       closed_loop_seed=a.seed, closed_loop_driver=a.driver,
                       closed_loop_weights_wait_s=float(a.weights_topic))
    else:
        planner["environment_mode"] = mode
    sup.start("planner", planner)
    if a.adapt:
        sup.start("trainer", {"online_ego": a.ego[0], "mode": "clean",
                              "population": str(Path(a.population).expanduser().absolute())})
    if mode == "forecast":
        sup.start("forecaster", {"ego_ids": a.ego, "model": a.model, "period_s": a.period})
    sup.adopt("foxglove_bridge", launch.start_foxglove(a))
    # every one of them subscribes to /traffic, but the closed-loop planner
    return len(sup.procs) - int(a.closed_loop)


def run_online(sup: launch.Supervisor, a, source: str, weights_dir: str, bag: str,
               status: Status) -> int:
    """Start the nodes, replay, watch: the exit code of the run (0 when the replay ended)."""
    n_sub = _start_nodes(sup, a, source, weights_dir, bag)
    out = sup.watch(seconds=2.0)      # let the nodes load and match before the first frame
    if out is None:
        replay = {"source": str(source), "rate": a.rate, "start_offset_s": a.start,
                  "duration_s": a.duration, "marker_ego_ids": a.ego, "wait_for_subscribers": n_sub}
        if a.adapt:   # causal states; and a trainer that misses the first frames would cut
            # other windows than the recording's: wait for it longer than the default 30 s
            replay.update(smoothing="causal", wait_timeout_s=120.0)
        if a.closed_loop:
            replay.update(closed_loop_ego=a.ego[0], closed_loop_period_s=a.period,
                          closed_loop_max_duration_s=a.max_duration,
                          closed_loop_temperature=a.temperature, closed_loop_selection=a.selection,
                          closed_loop_seed=a.seed,
                          closed_loop_reference_timeout_s=a.reference_timeout,
                          closed_loop_log_window=reads_neighbour_future(a.driver))
        sup.start("replay", replay)
        out = sup.watch("replay", tick=status.show)
        if out.reason == "finished" and out.code == 0:   # last plans and human likeness
            out = sup.watch(seconds=3.0, tick=status.show, ended=("replay",)) or out
    if out.reason == "finished" and out.code != 0:
        print(f"\n[drivirl] replay ended with {out.code}; stopping", file=sys.stderr, flush=True)
    return out.exit_code


def main(argv: list[str]) -> int:
    sup = launch.Supervisor()     # from here on SIGINT/SIGTERM stop the run cleanly
    a = parse(launch.split_ros_args(argv))
    source = a.source or a.data
    if source:   # the user's path, resolved against the directory the command ran from
        source = str(Path(source).expanduser().absolute())
    if not source:
        print("[drivirl] no --data/--source: using the SYNTHETIC default traffic (not NGSIM)", flush=True)
    try:                 # an existing --bag is refused first, before anything is loaded
        final, path = launch.bag_target(a.bags_dir, a.bag or datetime.now().strftime(
            "online_%Y%m%d_%H%M%S"), a.force)
    except DrivirlError as exc:
        fail(f"error: {exc}")
    bag = path.name
    a.bags_dir = str(path.parent)
    try:
        src = check_source(a, source)
        weights_dir = adapt_prior(a) if a.adapt else resolve_or_fit(a, source, src)
    except KeyboardInterrupt:
        return 128 + (sup.stop_signal or signal.SIGINT)
    status = Status(a.ego)
    try:
        rc = run_online(sup, a, source, weights_dir, bag, status)
    except KeyboardInterrupt:       # a signal before the first node was up
        rc = 128 + (sup.stop_signal or signal.SIGINT)
    finally:
        print("", flush=True)
        status.show(force=True)
        print("", flush=True)
        sup.stop()
        if a.closed_loop:   # the replay's last status (acknowledged by DDS before it exited)
            status.closed_loop_seen.wait(2.0)   # may not have reached our callback yet
        status.close()
    if a.closed_loop and status.closed_loop:
        print(f"[drivirl] closed loop, ego {a.ego[0]}: {status.closed_loop}", flush=True)
    if not a.no_record:
        rc = launch.settle_bag(path, final, rc)
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
