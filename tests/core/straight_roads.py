"""Hand-made test roads and candidate picking shared by the planning-core tests."""
from __future__ import annotations

import numpy as np

from drivirl_nodes.core.road import road_from_dict

W = 3.6576  # 12 ft lane width [m]


def five_lanes():
    """Five 12 ft lanes, lane 1 (leftmost) centred at y = 0, the others to the right (y < 0)."""
    return road_from_dict(dict(name="t5", length_m=1000.0, lanes=[
        dict(id=i + 1, y_centre_m=-i * W, width_m=W, x_start_m=0.0, x_end_m=1000.0)
        for i in range(5)]))


def pick(c, lateral, vx):
    """The candidate with this lateral decision and target speed [m/s]."""
    return c.subset(np.flatnonzero((c.lateral == lateral) & np.isclose(c.target_vx, vx))[:1])
