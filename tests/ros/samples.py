"""Sample messages of every drivirl_msgs type with every field set (and empty variants)."""
from __future__ import annotations

import numpy as np
from drivirl_msgs import msg as M

from drivirl_nodes.io import conversions as cv

TYPES = ["TrafficSnapshot", "TrafficForecast", "Trajectory", "CandidateSet", "RewardWeights",
         "RoadDescription"]


def sample(type_name: str, empty: bool = False, seed: int = 0):
    """A message of ``type_name`` with pseudo-random contents (``empty``: every array empty)."""
    rng = np.random.default_rng(seed)
    n = 0 if empty else 7
    f = lambda k=n: rng.normal(size=k) * 100  # noqa: E731
    m = getattr(M, type_name)()
    m.header.stamp = cv.stamp_from_seconds(1118846980.1 + seed)
    m.header.frame_id = "road"
    if type_name == "TrafficSnapshot":
        m.frame, m.location, m.synthetic = 42, "us-101", bool(seed % 2)
        m.id = cv.to_array(rng.integers(1, 3000, n), np.int64)
        for k in ("x", "y", "vx", "vy", "ax", "ay", "length", "width"):
            setattr(m, k, cv.to_array(f()))
        m.lane = cv.to_array(rng.integers(0, 8, n), np.int16)
    elif type_name == "TrafficForecast":
        steps = 0 if empty else 51
        m.ego_id, m.model, m.dt, m.steps = 317, "idm_mobil", 0.1, steps
        m.id = cv.to_array(rng.integers(1, 3000, n), np.int64)
        m.length, m.width = cv.to_array(f()), cv.to_array(f())
        m.x, m.y, m.vx = (cv.to_array(f(n * steps)) for _ in range(3))
    elif type_name == "Trajectory":
        m.vehicle_id, m.dt = 317, 0.1
        for k in ("x", "y", "vx", "vy", "ax", "ay"):
            setattr(m, k, cv.to_array(f()))
    elif type_name == "CandidateSet":
        mm, kk, steps = (0, 0, 0) if empty else (33, 8, 51)
        m.ego_id, m.weights_driver_id, m.temperature, m.dt, m.steps = 317, "general", 1.0, 0.1, steps
        m.feature_names = [f"f{i}" for i in range(kk)]
        m.feature_scales, m.weights = cv.to_array(f(kk)), cv.to_array(f(kk))
        m.features = cv.to_array(f(mm * kk))
        m.rewards, m.probabilities = cv.to_array(f(mm)), cv.to_array(f(mm))
        m.target_vx, m.target_y = cv.to_array(f(mm)), cv.to_array(f(mm))
        m.lateral = cv.to_array(rng.integers(-1, 2, mm), np.int8)
        m.x, m.y = cv.to_array(f(mm * steps)), cv.to_array(f(mm * steps))
        m.chosen = 0 if empty else 3
    elif type_name == "RewardWeights":
        kk = 0 if empty else 8
        m.driver_id = "general"
        m.feature_names = [f"f{i}" for i in range(kk)]
        m.weights, m.feature_scales = cv.to_array(f(kk)), cv.to_array(f(kk))
        m.training_scenes, m.training_log_likelihood = 35, -2.06
        m.summary_yaml = "" if empty else "mode: paper\nseed: 0\n"
    elif type_name == "RoadDescription":
        m.name, m.length = "us-101", 640.0
        m.lane_id = cv.to_array(rng.integers(1, 9, n), np.int32)
        for k in ("y_centre", "width", "x_start", "x_end"):
            setattr(m, k, cv.to_array(f()))
        m.kind = ["main"] * n
    return m


def fields_equal(a, b) -> list[str]:
    """Names of fields that differ between two messages (rclpy or rosbags objects), recursively."""
    bad = []
    names = a.get_fields_and_field_types().keys() if hasattr(a, "get_fields_and_field_types") \
        else [k for k in vars(a) if not k.startswith("_")]
    for name in names:
        va, vb = getattr(a, name), getattr(b, name if hasattr(b, name) else name.rstrip("_"))
        if hasattr(va, "get_fields_and_field_types") or hasattr(va, "__dataclass_fields__"):
            bad += [f"{name}.{x}" for x in fields_equal(va, vb)]
        elif isinstance(va, str) or isinstance(va, (bool, int, float)):
            if va != vb:
                bad.append(name)
        else:
            la, lb = list(va), list(vb)
            if len(la) != len(lb) or any(x != y for x, y in zip(la, lb)):
                bad.append(name)
    return bad
