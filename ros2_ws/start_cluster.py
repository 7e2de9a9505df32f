#!/usr/bin/env python3
"""A local Dask cluster to try the protocol and training on a scheduler: one ``dask scheduler``
and N ``dask worker`` processes (the venv's pinned distributed) on 127.0.0.1, until Ctrl-C.

    python3 ros2_ws/drivirl.py cluster [--workers N] [--port P]
    python3 ros2_ws/drivirl.py train --bag bags/mybag --scheduler tcp://127.0.0.1:P   # 2nd shell

Each worker is one single-threaded process under a nanny (restarted if it dies). They import
drivirl_nodes from this environment; on other machines start ``dask worker tcp://HOST:P`` where
the same drivirl_nodes is installed (README, "Running on a cluster"). Run through
ros2_ws/drivirl.py, which provides the environment.
"""
from __future__ import annotations

import argparse
import socket
import sys
import time

from drivirl_nodes.core.errors import DrivirlError
from drivirl_nodes.pipeline import cluster
from drivirl_nodes.pipeline.cli_guard import CliGuard


def parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="drivirl.py cluster", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=cluster.available_cores(),
                    help="worker processes (default: the available cores)")
    ap.add_argument("--port", type=int, default=8786, help="scheduler port (0: a free one)")
    ap.add_argument("--verbose", action="store_true", help="show the scheduler's and workers' logs")
    return ap.parse_args(argv)


def _check_port(port: int) -> None:
    """A taken port is one clear line, not the scheduler's traceback."""
    if not 0 <= port <= 65535:
        raise DrivirlError(f"--port {port}: not a TCP port (0..65535)")
    if port == 0:
        return
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((cluster.LOOPBACK, port))
        except OSError as exc:
            raise DrivirlError(f"--port {port}: {cluster.LOOPBACK}:{port} is in use "
                               f"({exc.strerror}); pick another or --port 0") from None


def main(argv: list[str]) -> int:
    a = parse(argv)
    with CliGuard("cluster stopped (scheduler and workers)") as cmd:
        if a.workers < 1:
            raise DrivirlError(f"--workers {a.workers}: need at least 1")
        _check_port(a.port)
        lp = cluster.LocalProcesses.start(a.workers, a.port, quiet=not a.verbose)
        try:
            print(f"[drivirl] Dask scheduler {lp.address} with {a.workers} worker(s); Ctrl-C "
                  f"stops them.\n[drivirl] try: python3 ros2_ws/drivirl.py train --bag BAG "
                  f"--scheduler {lp.address}", flush=True)
            while lp.scheduler.poll() is None:
                time.sleep(0.5)
        finally:
            lp.stop()
        if lp.scheduler.returncode == 0:        # it got the terminal's Ctrl-C first
            print("[drivirl] cluster stopped", flush=True)
            return 0
        print(f"error: the dask scheduler exited with code {lp.scheduler.returncode}; "
              "cluster stopped", file=sys.stderr, flush=True)
        return 1
    return cmd.exit_code


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
