"""The forecaster node's method side, ROS-free: the model and its parameters validated once, the
compiled forecaster warmed up at start, and one call per ego and cycle frame that returns a
checked forecast. The node only converts messages, calls this and publishes."""
from __future__ import annotations

import numpy as np

from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.forecasting import warm_up
from drivirl_nodes.core.idm import load_mobil
from drivirl_nodes.core.road import Road, load_road
from drivirl_nodes.core.types import DT_S, Scene
from drivirl_nodes.pipeline import online

MODELS = ("idm_mobil", "constant_velocity")
FORECAST_FIELDS = ("neighbour_x", "neighbour_y", "neighbour_vx")


class ForecastService:
    """One forecaster configuration: ``model`` (``MODELS``), the MOBIL setting of
    config/mobil.yaml, the horizon [s], the neighbour range [m], a fixed desired speed v0 [m/s]
    (0: each vehicle's current speed) and the road of ``location`` (empty: wait for /road)."""

    def __init__(self, model: str, mobil: str, horizon_s: float, neighbour_range_m: float,
                 v0_mps: float = 0.0, location: str = "") -> None:
        self.mobil = load_mobil(mobil)
        if model not in MODELS:
            raise ConfigError(f"unknown forecast model {model!r} (one of {MODELS})",
                              path="forecaster parameters", field="model")
        self.model = model
        self.neighbour_range_m = float(neighbour_range_m)
        self.v0_mps = float(v0_mps)
        self.dt_s = DT_S
        self.steps = int(round(float(horizon_s) / DT_S))
        self.road: Road | None = load_road(location) if location else None

    def warm_up(self) -> str | None:
        """Compile or load the forecaster's kernels now, not at the first forecast (IDM+MOBIL
        only); what it did, for the log."""
        return str(warm_up()) if self.model == "idm_mobil" else None

    def forecast(self, snap, ego_id: int, road: Road) -> Scene:
        """The snapshot scene of ``ego_id`` with the neighbours' forecast (N, steps+1) in its
        neighbour arrays; a non-finite forecast is refused (ValueError naming the field)."""
        kw = {}
        if self.model == "idm_mobil":
            kw["mobil"] = self.mobil
            if self.v0_mps > 0:
                kw["v0"] = self.v0_mps
        sc = online.forecast_neighbours(snap, ego_id, road, self.model, self.neighbour_range_m,
                                        self.steps, **kw)
        bad = [k for k in FORECAST_FIELDS if not np.all(np.isfinite(getattr(sc, k)))]
        if bad:
            raise ValueError(f"non-finite values in field {bad[0]!r}")
        return sc
