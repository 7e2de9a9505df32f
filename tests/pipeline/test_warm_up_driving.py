"""The driving path's warm-up (what a closed-loop planner node runs at start): it drives the
reward driver and IDM+MOBIL through a short closed loop, so every kernel of a re-plan is
compiled or loaded before the first one."""
from __future__ import annotations

from drivirl_nodes.core import closed_loop_drivers
from drivirl_nodes.pipeline.planning import warm_up


def test_the_driving_warm_up_readies_every_kernel_of_a_replan():
    w = closed_loop_drivers.warm_up()
    assert w.what == "driving" and w.compiled + w.loaded >= 4   # each of its 4 dispatchers
    again = closed_loop_drivers.warm_up()
    assert again.compiled == 0                              # nothing left to compile
    assert warm_up(driving=True).startswith("driving kernels ready")
    assert warm_up().startswith("planning kernels ready")
