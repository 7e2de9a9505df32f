#!/usr/bin/env python3
"""Main job: replay traffic as ROS 2 topics and record it to a bag.

    python3 ros2_ws/drivirl.py replay                       # embedded synthetic default (no data needed)
    DRIVIRL_DATA=/path/to/ngsim python3 ros2_ws/drivirl.py replay   # real NGSIM (I-80 file)
    python3 ros2_ws/drivirl.py replay --source FILE.txt|FILE.xml --rate 20 --bag mybag

Starts the recorder and the replay node as separate processes, waits for the replay to end
(or Ctrl-C), stops the recorder cleanly and prints where the bag is and what it holds.
Run through ros2_ws/drivirl.py, which provides the environment.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
from datetime import datetime
from pathlib import Path

from drivirl_nodes.core.errors import DrivirlError
from drivirl_nodes.io.bagio import TRAFFIC_TOPIC, open_reader
from drivirl_nodes.ros import launch


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="drivirl.py replay", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=os.environ.get("DRIVIRL_DATA", ""),
                    help="data directory or file (default $DRIVIRL_DATA; empty = synthetic default)")
    ap.add_argument("--source", default="", help="a specific file (overrides --data)")
    ap.add_argument("--location", default="", help="road description (us-101, i-80)")
    ap.add_argument("--rate", type=float, default=10.0, help="x real time (default 10; 0 = as fast as acknowledged)")
    ap.add_argument("--start", type=float, default=0.0, help="start offset [s]")
    ap.add_argument("--duration", type=float, default=0.0, help="duration [s], 0 = all")
    ap.add_argument("--vehicles", type=int, nargs="*", default=[], help="only these vehicle ids")
    ap.add_argument("--loop", action="store_true")
    ap.add_argument("--bag", default="", help="bag name under bags/ (default replay_<date>); "
                    "an existing bag is refused unless --force")
    ap.add_argument("--force", action="store_true",
                    help="replace an existing --bag, once the new recording has succeeded")
    ap.add_argument("--bags-dir", default="", help="where bags go (default <project>/bags)")
    ap.add_argument("--no-record", action="store_true", help="replay only")
    launch.add_foxglove_args(ap)
    ap.add_argument("--smoothing", choices=("centred", "causal"), default="centred",
                    help="state filter: centred 2 s Savitzky-Golay (reference) or causal "
                         "(past 2 s only; use it for clean-mode online planning)")
    return ap.parse_args(argv)


def _empty_bag(path: Path) -> bool:
    """True when the closed bag at ``path`` holds no /traffic frame (a stop before the first
    one: such a bag only breaks the next reader); an unclosed one with data is kept."""
    if not (path / "metadata.yaml").exists():
        return not any(f.suffix == ".mcap" and f.stat().st_size > 0 for f in path.iterdir())
    try:
        reader = open_reader(path)
        n = sum(c.msgcount for c in reader.connections if c.topic == TRAFFIC_TOPIC)
        reader.close()
        return n == 0
    except Exception:
        return False


def main(argv: list[str]) -> int:
    argv = launch.split_ros_args(argv)
    a = parse(argv)
    source = a.source or a.data
    if source:   # the user's path, resolved against the directory the command ran from
        source = str(Path(source).expanduser().absolute())
    synthetic = not source
    label = "synthetic (drivirl generated, not NGSIM)" if synthetic else f"NGSIM-derived: {source}"
    if source and not Path(source).expanduser().exists():
        print(f"error: {source}: file not found", file=sys.stderr, flush=True)
        return 2
    bag_name = a.bag or datetime.now().strftime("replay_%Y%m%d_%H%M%S")
    try:
        final, path = launch.bag_target(a.bags_dir, bag_name, a.force)
    except DrivirlError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        return 2
    print(f"[drivirl] source: {label}", flush=True)
    sup = launch.Supervisor()   # SIGINT/SIGTERM: one clean stop; a dead recorder is reported
    rec = None
    token = launch.recording_token()      # what this run's recorder made is marked with it
    try:
        if not a.no_record:
            rec = sup.start("recorder", {"bag_name": path.name, "bags_dir": str(path.parent),
                                         "metadata": [
                f"drivirl.source={label}", f"drivirl.synthetic={str(synthetic).lower()}",
                f"drivirl.smoothing={a.smoothing}", f"{launch.RECORDING_KEY}={token}"]})
        bridge = sup.adopt("foxglove_bridge", launch.start_foxglove(a))
        sup.start("replay", {
            "source": str(source), "location": a.location, "rate": a.rate,
            "start_offset_s": a.start, "duration_s": a.duration,
            "vehicle_ids": a.vehicles or [0], "loop": a.loop, "smoothing": a.smoothing,
            "wait_for_subscribers": (0 if a.no_record else 1) + (bridge is not None)})
        out = sup.watch("replay")
        rc = out.exit_code
        if out.reason == "finished" and rc == 3:  # the recorder stopped acknowledging
            print("[drivirl] replay stopped because the recorder stopped writing",
                  file=sys.stderr, flush=True)
        elif out.reason == "finished" and rc not in (0, 2):  # 2: bad input, one "error:" line
            print(f"[drivirl] replay exited with code {rc}", file=sys.stderr)
    except KeyboardInterrupt:   # a signal before the first node was up
        rc = 128 + (sup.stop_signal or 2)
    finally:
        sup.stop()
    if rec is None:
        return rc
    return finish(path, final, rc, rec.returncode, token)


def finish(path: Path, final: Path, rc: int, rec_rc: int | None, token: str) -> int:
    """The recording's fate: a bag that holds nothing is removed (bad input, a Ctrl-C before
    the first frame: no empty bag left to break the next run); a recording under a temporary
    name (--force) replaces the old bag only when the run succeeded, else is discarded; what
    remains is reported. A bag under ``final`` that this run's recorder did not make (another
    run of the same name made it after our check, ours refused: ``token``) is never touched."""
    if not path.is_dir():
        if rc == 0:
            print(f"[drivirl] no bag was written at {final}", file=sys.stderr)
            return 1
        return rc
    if path == final and not launch.recorded_by(path, token):
        print(f"[drivirl] {final} is another run's bag (same name): left as it was",
              file=sys.stderr, flush=True)
        return rc or 2
    if rec_rc == 2:       # the recorder refused (one error line of its own): nothing recorded
        shutil.rmtree(path, ignore_errors=True)
        return rc or 2
    if rc == 2 or _empty_bag(path):
        shutil.rmtree(path, ignore_errors=True)
        if rc != 2:
            left = f"{final} was left as it was" if path != final else f"no bag left at {final}"
            print(f"[drivirl] nothing was recorded; {left}", file=sys.stderr, flush=True)
        return rc or 1
    return launch.settle_bag(path, final, rc)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
