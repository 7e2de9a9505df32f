"""Cluster benchmark (a script, not a test): python3 ros2_ws/drivirl.py bench cluster

On the ~1.2 M-row tiled I-80 file (``tests/bench/tiled_ngsim.py``: 15 minutes x 4 lane copies at
10 Hz, built from the real minute into the cache): the drivers' protocol jobs (clean mode, all
four variants) serial vs a Dask ``LocalCluster(2)`` vs an external ``dask scheduler`` with two
``dask worker`` processes on loopback (``pipeline.cluster.LocalProcesses``), checking that the
three give identical weights; then the bytes sent to the workers per driver job with the source
shipped in every task (before) and sent once (after, the default: one holding task): the
pickled task arguments, and what the external workers' open TCP sockets received during the run (the
kernel's per-socket ``bytes_received``, read with ``ss -tinp``).

  --drivers N        the first N evaluated drivers (default 16; 0 = all, several thousand jobs:
                     hours on a shared 2-core machine)
  --before-drivers M drivers of the ship-everything run (default 4: each task carries the
                     whole ~100 MB source through the scheduler)
  --minutes, --copies  size of the tiled file (default 15 x 4, ~1.26 M rows)
"""
from __future__ import annotations

import argparse
import os
import pickle
import platform
import subprocess
import time

import numpy as np
from distributed import Client

from drivirl_nodes.core.road import load_road
from drivirl_nodes.pipeline import cluster, protocol, protocol_config, training
from drivirl_nodes.pipeline.results import DriverJobResult
from drivirl_nodes.pipeline.sources import load_source
from tests.bench.tiled_ngsim import build_tiled_file


def weights_of(result) -> dict:
    out = {("general", v): w.weights for v, w in result.general.items()}
    out.update({(d, v): w.weights for d, ws in result.personalized.items() for v, w in ws.items()})
    return out


def same_weights(a, b) -> bool:
    wa, wb = weights_of(a), weights_of(b)
    return set(wa) == set(wb) and all(np.array_equal(wa[k], wb[k]) for k in wa)


def bytes_received(pids: list[int]) -> int:
    """Bytes these processes' open TCP sockets have received (the kernel's tcp_info, ``ss``)."""
    out = subprocess.run(["ss", "-tinpH"], capture_output=True, text=True, check=True).stdout
    total, owner = 0, False
    for ln in out.splitlines():
        if not ln.startswith((" ", "\t")):         # a socket line: who owns it
            owner = any(f"pid={p}," in ln for p in pids)
        elif owner and "bytes_received:" in ln:
            total += int(ln.split("bytes_received:", 1)[1].split()[0])
    return total


def timed_run(sources, cfg, drivers, scheduler, n_workers=None, send_once=True):
    """(ProtocolResult, wall s incl. cluster start, each job's own seconds)."""
    job_s: list[float] = []
    t0 = time.perf_counter()
    with cluster.parallel_map(scheduler, n_workers, progress=False, send_once=send_once) as fn_map:
        def timing_map(fn, *iterables):
            out = fn_map(fn, *iterables)
            job_s.extend(r.seconds for r in out if isinstance(r, DriverJobResult))
            return out
        res = protocol.run_protocol(sources, cfg, drivers, map_fn=timing_map)
    return res, time.perf_counter() - t0, job_s


def line(label: str, res, wall: float, job_s: list[float]) -> None:
    tm = res.timing
    print(f"  {label:34s} wall {wall:7.1f} s | {tm['n_jobs']} jobs, {wall / tm['n_jobs']:.2f} s/"
          f"driver | job time summed {tm['job_seconds_sum']:.1f} s, per job median "
          f"{np.median(job_s):.1f} s, max {max(job_s):.1f} s", flush=True)


def pickled_bytes(sources, cfg, drivers) -> tuple[int, int]:
    """(per task with the source, per task with a reference to it) of the task arguments."""
    job = protocol.DriverJob(protocol_config.driver_key(sources[0][0], drivers[0]), "eval", 0,
                             int(drivers[0]), cfg, protocol_config.VARIANTS)
    with_source = len(pickle.dumps((job, sources[0]), protocol=5))
    ref = len(pickle.dumps((job, "_held-ffffffff-ffff-ffff-ffff-ffffffffffff"),
                           protocol=5))
    return with_source, ref


def external(sources, cfg, drivers, before_drivers, serial_res) -> None:
    """The same jobs on an external scheduler + 2 worker processes; bytes read by the workers."""
    with cluster.LocalProcesses.start(2, idle_timeout_s=3600) as lp:
        with Client(lp.address, timeout=30) as c:
            pids = sorted(c.run(os.getpid).values())
            c.run(exec, "import drivirl_nodes.pipeline.protocol")   # imports read before
        r0 = bytes_received(pids)
        res, wall, job_s = timed_run(sources, cfg, drivers, lp.address)
        after = (bytes_received(pids) - r0) / len(drivers)
        line("external scheduler, 2 workers", res, wall, job_s)
        print(f"  identical weights (serial vs external): {same_weights(serial_res, res)}")
        sub = drivers[:before_drivers]
        r0 = bytes_received(pids)
        res_b, wall_b, job_b = timed_run(sources, cfg, sub, lp.address, send_once=False)
        before = (bytes_received(pids) - r0) / len(sub)
        line(f"external, source in every task ({len(sub)})", res_b, wall_b, job_b)
    print(f"  bytes received by the 2 worker processes per driver job: before (source in every "
          f"task, {len(sub)} drivers) {before / 1e6:.2f} MB, after (sent once, "
          f"{len(drivers)} drivers) {after / 1e6:.3f} MB (ratio {before / max(after, 1):.1f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drivers", type=int, default=16)
    ap.add_argument("--before-drivers", type=int, default=4)
    ap.add_argument("--minutes", type=int, default=15)
    ap.add_argument("--copies", type=int, default=4)
    a = ap.parse_args()
    t0 = time.perf_counter()
    info = build_tiled_file(minutes=a.minutes, copies=a.copies)
    src = load_source(info.path, "i-80")
    sources = [(src.tracks, load_road(info.road_path))]   # the road with the lane copies
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs "
          f"({cluster.available_cores()} available), load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())} (shared with other users); "
          f"tiled file {info.path.name}: {info.rows} rows, {len(src.tracks)} track rows, "
          f"{len(src.tracks.vehicle_ids())} vehicles "
          f"(built+loaded {time.perf_counter() - t0:.0f} s)")
    cfg = training.make_config("clean")
    ev, pool = protocol.eligible_drivers(sources, cfg)
    drivers = [vid for _, vid in ev] if a.drivers == 0 else [vid for _, vid in ev[:a.drivers]]
    label = "all" if a.drivers == 0 else f"a subset: the first {len(drivers)}"
    print(f"drivers: {len(ev)} evaluated + {len(pool)} pool-only eligible; timed: {label} "
          f"evaluated drivers (clean mode, 4 variants)", flush=True)
    with_src, ref = pickled_bytes(sources, cfg, drivers)
    print(f"pickled task arguments per driver job: source in every task {with_src / 1e6:.2f} MB,"
          f" a reference {ref / 1e3:.1f} kB (the source is sent once per worker: "
          f"{(with_src - ref) / 1e6:.2f} MB)")
    serial_res, wall, job_s = timed_run(sources, cfg, drivers, "serial")
    line("serial (1 process)", serial_res, wall, job_s)
    res, wall, job_s = timed_run(sources, cfg, drivers, "local", 2)
    line("LocalCluster(2)", res, wall, job_s)
    print(f"  identical weights (serial vs LocalCluster): {same_weights(serial_res, res)}")
    external(sources, cfg, drivers, a.before_drivers, serial_res)


if __name__ == "__main__":
    main()
