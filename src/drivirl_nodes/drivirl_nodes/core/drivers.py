"""The driver registry: one ``DriverModel`` per model of driving behaviour, under one name
everywhere (protocol rows and tables, reports, the closedloop CLI, the live planner).

A model can predict open loop (a baseline: one deterministic ego trajectory per scene, scored by
its FDE), drive closed loop (a factory of a ``core.closed_loop.Driver``), or both; a learned
model needs reward weights and is evaluated open loop by the protocol's candidate ranking
instead of a prediction. Adding a model is one :func:`register_driver` call from any module;
the paper's models are registered at the end of this module, in the order of its Fig. 7.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .baselines import (
    BaselineOutcome,
    ade_of,
    calibrated_mobil,
    constant_velocity_prediction,
    idm_mobil_prediction,
    outcome_of,
)
from .closed_loop import Driver
from .closed_loop_drivers import (
    ConstantVelocityDriver,
    HumanLogDriver,
    IdmMobilDriver,
    RewardDriver,
)
from .errors import ConfigError
from .planner import DrivingConfig
from .prediction import Prediction as NeighbourPrediction
from .reward import RewardWeights
from .road import Road
from .types import Scene

Prediction = Callable[..., tuple[np.ndarray, np.ndarray]]
"""(scene, road, **settings) -> ego (x, y) [m], (steps+1,) each."""
DriverFactory = Callable[..., Driver]
"""(model name, weights or None[, the source's log when ``needs_log``]) -> a closed-loop
driver."""


@dataclass(frozen=True)
class DriverModel:
    """One driver model: its name, labels, and what it can do."""

    name: str                                 # the one name: rows, CLIs, reports, parameters
    label: str                                # tables and reports
    short_label: str                          # figure ticks and legends
    predict: Prediction | None = None         # open-loop baseline prediction
    closed_loop: DriverFactory | None = None  # closed-loop driver
    needs_weights: bool = False               # a learned model (reward weights)
    paper_hl_m: float | None = None           # the paper's Fig. 7 test HL [m] (docs/method.md §18)
    weights_from: str | None = None           # drives with the fitted weights of this key
    # (another model's, or a driving fit's own without an open-loop protocol row)
    needs_log: bool = False                   # reads the source's log (not a planner)
    reads_neighbour_future: bool = False      # plans on the neighbours' logged window (bound)
    personal: bool = False                    # one driver's own model: tested against general
    by_default: bool = True                   # in a run that names no drivers (False: on
    # request only, a model that costs more than it has shown to give)

    @property
    def weights_key(self) -> str | None:
        """Whose fitted weights this model drives with (None: it needs none)."""
        return self.weights_from or (self.name if self.needs_weights else None)

    def driver(self, weights: RewardWeights | None = None, log=None) -> Driver:
        """The closed-loop driver of this model; ConfigError when it has none or lacks
        weights (or the log it reads)."""
        if self.closed_loop is None:
            raise ConfigError(f"driver model {self.name!r} does not drive closed loop "
                              f"(closed-loop models: {', '.join(closed_loop_names())})",
                              field="drivers")
        if self.weights_key is not None and weights is None:
            raise ConfigError(f"no {self.name} weights", field="drivers")
        if self.needs_log:
            if log is None:
                raise ConfigError(f"driver model {self.name!r} needs the source's log",
                                  field="drivers")
            return self.closed_loop(self.name, weights, log)
        return self.closed_loop(self.name, weights)


_MODELS: dict[str, DriverModel] = {}


def register_driver(model: DriverModel, *, replace: bool = False) -> DriverModel:
    """Add a model (from any module); a second model of the same name is a ConfigError unless
    ``replace``. Returns the model."""
    if model.name in _MODELS and not replace:
        raise ConfigError(f"driver model {model.name!r} is registered already", field="drivers")
    if model.predict is None and model.closed_loop is None and not model.needs_weights:
        raise ConfigError(f"driver model {model.name!r} neither predicts nor drives",
                          field="drivers")
    _MODELS[model.name] = model
    return model


def unregister_driver(name: str) -> None:
    """Remove a model (tests that register a toy model clean up with it)."""
    _MODELS.pop(name, None)


def driver_models() -> tuple[DriverModel, ...]:
    """Every registered model, in registration order."""
    return tuple(_MODELS.values())


def driver_model(name: str) -> DriverModel:
    try:
        return _MODELS[name]
    except KeyError:
        raise ConfigError(f"unknown driver model {name!r} (known: {', '.join(_MODELS)})",
                          field="drivers") from None


def label(name: str) -> str:
    """A model's label; a name no model has is its own label."""
    m = _MODELS.get(name)
    return m.label if m else name


def short_label(name: str) -> str:
    m = _MODELS.get(name)
    return m.short_label if m else name


def baseline_names() -> tuple[str, ...]:
    """Models with an open-loop prediction (the protocol's baselines)."""
    return tuple(m.name for m in _MODELS.values() if m.predict is not None)


def learned_names() -> tuple[str, ...]:
    """Models that need reward weights."""
    return tuple(m.name for m in _MODELS.values() if m.needs_weights)


def personal_names() -> tuple[str, ...]:
    """Models of one driver's own (the reports pair each with general on that driver)."""
    return tuple(m.name for m in _MODELS.values() if m.personal)


def closed_loop_names() -> tuple[str, ...]:
    """Models that drive closed loop."""
    return tuple(m.name for m in _MODELS.values() if m.closed_loop is not None)


def default_closed_loop_names() -> tuple[str, ...]:
    """The closed-loop models of a run that names none (``DriverModel.by_default``)."""
    return tuple(n for n in closed_loop_names() if _MODELS[n].by_default)


def predict(name: str, scene: Scene, road: Road, **settings) -> tuple[np.ndarray, np.ndarray]:
    """The open-loop prediction of a baseline model (ConfigError for a model without one)."""
    m = driver_model(name)
    if m.predict is None:
        raise ConfigError(f"driver model {name!r} has no open-loop prediction "
                          f"(baselines: {', '.join(baseline_names())})", field="drivers")
    return m.predict(scene, road, **settings)


def baseline_outcome(scene: Scene, road: Road, name: str, step: int | None = None,
                     **settings) -> BaselineOutcome:
    """FDE [m] at ``step`` (default last) and the lane-change flag of one baseline's run."""
    x, y = predict(name, scene, road, **settings)
    return outcome_of(scene, road, x, y, step)


def baseline_fde(scene: Scene, road: Road, name: str, step: int | None = None,
                 **settings) -> float:
    """Final displacement error [m] of a baseline against the ego log at ``step``."""
    return baseline_outcome(scene, road, name, step, **settings).fde_m


def baseline_ade(scene: Scene, road: Road, name: str, **settings) -> float:
    """Average displacement error [m] of a baseline over steps 1..S."""
    return ade_of(scene, *predict(name, scene, road, **settings))


def make_driver(name: str, weights: RewardWeights | None = None, log=None) -> Driver:
    """The closed-loop driver of a model name (``log``: the source's TrackSet, for a model
    that reads it)."""
    return driver_model(name).driver(weights, log)


# ---- the paper's models -----------------------------------------------------------------------
def _reward_driver(name: str, weights: RewardWeights | None) -> Driver:
    return RewardDriver(name, weights)


def _idm_mobil_driver(name: str, weights: RewardWeights | None) -> Driver:
    return IdmMobilDriver(name)


def _cv_driver(name: str, weights: RewardWeights | None) -> Driver:
    return ConstantVelocityDriver(name)


def _predict_cv(scene: Scene, road: Road, **settings) -> tuple[np.ndarray, np.ndarray]:
    return constant_velocity_prediction(scene)


def _predict_idm(scene: Scene, road: Road, **settings) -> tuple[np.ndarray, np.ndarray]:
    return idm_mobil_prediction(scene, road, lane_changes=False, **settings)


def _predict_idm_mobil_calibrated(scene: Scene, road: Road, **settings
                                  ) -> tuple[np.ndarray, np.ndarray]:
    settings.setdefault("mobil", calibrated_mobil())
    return idm_mobil_prediction(scene, road, **settings)


for _name, _label, _short, _paper in (
        ("personalized", "personalized (plain)", "plain", 2.066),
        ("shrunk", "personalized (shrunk)", "shrunk", None),
        ("general", "general", "general", 2.681)):
    register_driver(DriverModel(_name, _label, _short, closed_loop=_reward_driver,
                                needs_weights=True, paper_hl_m=_paper,
                                personal=_name != "general"))
# the driving fit's own personal model: a strength per driver, chosen by closed-loop validation
# on its training windows (pipeline.personal_validation); no open-loop protocol row
register_driver(DriverModel("validated", "personalized (closed-loop CV)", "CL-CV",
                            closed_loop=_reward_driver, weights_from="validated",
                            personal=True, by_default=False))
register_driver(DriverModel("idm", "IDM only", "IDM", predict=_predict_idm))
register_driver(DriverModel("idm_mobil", "IDM+MOBIL (paper parameters)", "IDM+MOBIL",
                            predict=idm_mobil_prediction, closed_loop=_idm_mobil_driver,
                            paper_hl_m=4.504))
register_driver(DriverModel("idm_mobil_calibrated", "IDM+MOBIL (calibrated)", "IDM+MOBIL (cal.)",
                            predict=_predict_idm_mobil_calibrated))
register_driver(DriverModel("constant_velocity", "constant velocity", "CV", predict=_predict_cv,
                            closed_loop=_cv_driver,
                            paper_hl_m=4.986))


# ---- the closed loop's references: a floor and an upper bound (not planners, no open loop) ------
def _human_log_driver(name: str, weights: RewardWeights | None, log) -> Driver:
    return HumanLogDriver(log, name)


register_driver(DriverModel("human_log", "human log (floor)", "human log",
                            closed_loop=_human_log_driver, needs_log=True))
def _oracle_driver(name: str, weights: RewardWeights | None) -> Driver:
    """The general weights' driving planner predicting the neighbours by their logged future."""
    return RewardDriver(name, weights, DrivingConfig(prediction=NeighbourPrediction.ORACLE))


register_driver(DriverModel("oracle", "oracle (upper bound)", "oracle",
                            closed_loop=_oracle_driver, weights_from="general",
                            reads_neighbour_future=True))
