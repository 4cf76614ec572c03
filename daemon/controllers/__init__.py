"""Control laws of docs/domain/control-laws.md behind one interface (base.Controller), chosen by name.

    from sepa.controllers import ControllerParams, create_controller, JointState, Reference
    ctrl = create_controller(params.name, params, model_estimate, rate_hz)
    ctrl.prepare(sample, t0_s, duration_s, rate_hz)         # optional (feed-forward tabulates)
    ctrl.reset(t_s, state, reference, tau_prev=None)        # bumpless start
    tau = ctrl.update(t_s, dt_s, state, reference, saturated)   # N·m (2,) generalised torques

The loop calls a law's float form instead where it has one (``update_f`` on pairs of floats,
returning two floats; computed torque, the default, has it): ``base.float_update(ctrl)`` says when
it is the law's own ``update`` in floats; every other law is called through ``update``.

The torques are for the robot's two coordinates; the redundant/serial split over the motors
(docs/domain/robots.md#torque-distribution) is the output stage's job (``RobotModel.motor_torques``).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING

from sepa.robots import RobotModel

from .base import Controller, ControllerError, JointState, Reference, TrajectorySample
from .params import (
    CONTROLLER_NAMES,
    PARAMS_KEYS,
    ComputedTorqueParams,
    ControllerParams,
    FeedforwardParams,
    ModulatedPdParams,
    NonlinearPidParams,
    PhasePlanePdParams,
    PidParams,
    RobustComputedTorqueParams,
    SlidingModeParams,
)

if TYPE_CHECKING:
    from .computed_torque import ComputedTorqueController
    from .feedforward import FeedforwardController
    from .modulated_pd import ModulatedPdController
    from .nonlinear_pid import NonlinearPidController
    from .phase_plane_pd import PhasePlanePdController
    from .pid import PidController
    from .robust_computed_torque import RobustComputedTorqueController
    from .sliding_mode import SlidingModeController

#: Law name -> (module, class): a law's module is imported when it is first built (a run builds one).
_LAWS: dict[str, tuple[str, str]] = {
    "pid": ("pid", "PidController"),
    "feedforward": ("feedforward", "FeedforwardController"),
    "computed-torque": ("computed_torque", "ComputedTorqueController"),
    "sliding-mode": ("sliding_mode", "SlidingModeController"),
    "robust-computed-torque": ("robust_computed_torque", "RobustComputedTorqueController"),
    "nonlinear-pid": ("nonlinear_pid", "NonlinearPidController"),
    "modulated-pd": ("modulated_pd", "ModulatedPdController"),
    "phase-plane-pd": ("phase_plane_pd", "PhasePlanePdController"),
}
assert tuple(_LAWS) == CONTROLLER_NAMES
_CLASS_MODULES = {cls: module for module, cls in _LAWS.values()}


def _law_class(name: str) -> type[Controller]:
    module, cls_name = _LAWS[name]
    cls = getattr(__import__(f"{__name__}.{module}", fromlist=[cls_name]), cls_name)  # seen by -X importtime
    assert cls.name == name, (cls, name)
    return cls


class _LawClasses(Mapping[str, type[Controller]]):
    """Law name -> controller class, in CONTROLLER_NAMES order; a class is imported on first access."""

    def __getitem__(self, name: str) -> type[Controller]:
        if name not in _LAWS:
            raise KeyError(name)
        return _law_class(name)

    def __iter__(self) -> Iterator[str]:
        return iter(_LAWS)

    def __len__(self) -> int:
        return len(_LAWS)


#: Law name -> controller class.
CONTROLLER_CLASSES: Mapping[str, type[Controller]] = _LawClasses()


def __getattr__(name: str):
    """The law classes, and MODEL_BASED (laws that need the model estimate, refusing model=None; the
    others need it only for gravity compensation), imported on first use (PEP 562)."""
    if name in _CLASS_MODULES:
        return getattr(__import__(f"{__name__}.{_CLASS_MODULES[name]}", fromlist=[name]), name)
    if name == "MODEL_BASED":
        return tuple(n for n, c in CONTROLLER_CLASSES.items() if c.requires_model)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def create_controller(name: str, params: ControllerParams, model: RobotModel | None, rate_hz: float) -> Controller:
    """Build the law ``name`` from its sub-model of ``params`` with the model ESTIMATE, at rate_hz.

    ``name`` normally is ``params.name``; another name builds that law from the same params.
    Raises ControllerError for an unknown name, a missing model or an unusable rate or gain set.
    """
    if not isinstance(name, str) or name not in _LAWS:
        raise ControllerError(f"unknown controller {name!r}: expected one of {', '.join(CONTROLLER_NAMES)}")
    if not isinstance(params, ControllerParams):
        raise ControllerError(f"create_controller needs ControllerParams, got {type(params).__name__}")
    return _law_class(name)(params, model, rate_hz)


__all__ = [
    "CONTROLLER_CLASSES",
    "CONTROLLER_NAMES",
    "MODEL_BASED",
    "PARAMS_KEYS",
    "ComputedTorqueController",
    "ComputedTorqueParams",
    "Controller",
    "ControllerError",
    "ControllerParams",
    "FeedforwardController",
    "FeedforwardParams",
    "JointState",
    "ModulatedPdController",
    "ModulatedPdParams",
    "NonlinearPidController",
    "NonlinearPidParams",
    "PhasePlanePdController",
    "PhasePlanePdParams",
    "PidController",
    "PidParams",
    "Reference",
    "RobustComputedTorqueController",
    "RobustComputedTorqueParams",
    "SlidingModeController",
    "SlidingModeParams",
    "TrajectorySample",
    "create_controller",
]
