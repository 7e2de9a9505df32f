"""Planning settings from node parameters / CLI options, validated once: the one place that turns
the parameter names (``sampling: clean | paper_code``, ``environment: clean | paper``,
temperature, horizon, ...) into the core's configs. The planner node, the closed-loop replay and
the closedloop CLI share it, so a remote planner and its replay build equal configs (their
``planner_digest`` must match)."""
from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from drivirl_nodes.core.closed_loop import ClosedLoopConfig
from drivirl_nodes.core.environment import EnvironmentConfig
from drivirl_nodes.core.errors import ConfigError
from drivirl_nodes.core.sampler import SamplingConfig


class SamplingPreset(StrEnum):
    """The candidate sets: drivirl's (into existing lanes) or the authors' code's."""

    CLEAN = "clean"
    PAPER_CODE = "paper_code"


class EnvironmentPreset(StrEnum):
    CLEAN = "clean"
    PAPER = "paper"


def _enum(cls, value, name: str):
    try:
        return cls(str(value))
    except ValueError:
        raise ConfigError(f"unknown {name} {value!r} ({' | '.join(m.value for m in cls)})",
                          path="planner parameters", field=name) from None


@dataclass(frozen=True)
class PlannerSettings:
    """What the planner samples, rolls out and scores with (SI units)."""

    sampling: SamplingPreset = SamplingPreset.CLEAN
    environment: EnvironmentPreset = EnvironmentPreset.CLEAN
    temperature: float = 1.0
    horizon_s: float = 5.0
    speed_offsets_mps: tuple[float, ...] = (0.0,)     # one value: the preset's offsets
    lateral_noise_std_m: float = -1.0                 # < 0: the preset's noise
    neighbour_range_m: float = 50.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "sampling", _enum(SamplingPreset, self.sampling, "sampling"))
        object.__setattr__(self, "environment",
                           _enum(EnvironmentPreset, self.environment, "environment"))
        object.__setattr__(self, "speed_offsets_mps",
                           tuple(float(v) for v in self.speed_offsets_mps))
        if not 1e-6 <= self.temperature <= 1e6:   # also NaN: the softmax must stay finite
            raise ConfigError(f"temperature must be in [1e-6, 1e6], got {self.temperature!r}",
                              path="planner parameters", field="temperature")
        if not self.horizon_s > 0:
            raise ConfigError(f"horizon_s must be > 0, got {self.horizon_s!r}",
                              path="planner parameters", field="horizon_s")

    def sampling_config(self, driving: bool = False) -> SamplingConfig:
        """The sampling; ``driving`` (the closed loop): clean's keep target inside the lane."""
        kw: dict = {"horizon_s": self.horizon_s}
        if len(self.speed_offsets_mps) > 1:
            kw["speed_offsets_mps"] = np.asarray(self.speed_offsets_mps)
        if self.lateral_noise_std_m >= 0:
            kw["lateral_noise_std_m"] = self.lateral_noise_std_m
        if self.sampling is SamplingPreset.CLEAN:
            return SamplingConfig.driving(**kw) if driving else SamplingConfig.clean(**kw)
        return SamplingConfig.paper_code(**kw)

    def environment_config(self) -> EnvironmentConfig:
        return EnvironmentConfig() if self.environment is EnvironmentPreset.CLEAN else \
            EnvironmentConfig.paper()

    def closed_loop_config(self, **kw) -> ClosedLoopConfig:
        """The loop's settings with these sampling / environment / temperature / range;
        ``kw``: the rest of ClosedLoopConfig (period_s, selection, seed, max_duration_s)."""
        # clean in closed loop: the driving controller's low-speed lateral fix
        env = EnvironmentConfig.driving() if self.environment is EnvironmentPreset.CLEAN \
            else self.environment_config()
        try:
            return ClosedLoopConfig(sampling=self.sampling_config(driving=True), environment=env,
                                    temperature=self.temperature,
                                    neighbour_range_m=self.neighbour_range_m, **kw)
        except ValueError as exc:
            raise ConfigError(str(exc), path="planner parameters",
                              field="closed_loop") from None
