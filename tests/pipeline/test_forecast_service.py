"""The forecaster node's ROS-free side: its configuration is validated once, at start."""
from __future__ import annotations

import pytest

from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.pipeline.forecast_service import ForecastService


def test_configuration_is_checked_once():
    with pytest.raises(ConfigError, match="unknown forecast model 'kalman'") as e:
        ForecastService("kalman", "paper", 5.0, 50.0)
    assert e.value.field == "model"
    with pytest.raises(ConfigError):
        ForecastService("idm_mobil", "no-such-mobil-setting", 5.0, 50.0)
    cv = ForecastService("constant_velocity", "paper", 5.0, 50.0, location="us-101")
    assert (cv.steps, cv.dt_s, cv.road.name) == (50, 0.1, "us-101")
    assert cv.warm_up() is None and ForecastService("idm_mobil", "paper", 3.0, 50.0).steps == 30
