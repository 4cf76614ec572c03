"""Control laws of docs/domain/control-laws.md behind one interface (base.Controller), chosen by name.

    from sepa.controllers import ControllerParams, create_controller, JointState, Reference
    ctrl = create_controller(params.name, params, model_estimate, rate_hz)
    ctrl.prepare(sample, t0_s, duration_s, rate_hz)         # optional (feed-forward tabulates)
    ctrl.reset(t_s, state, reference, tau_prev=None)        # bumpless start
    tau = ctrl.update(t_s, dt_s, state, reference, saturated)   # N·m (2,) generalised torques

The torques are for the robot's two coordinates; the redundant/serial split over the motors
(docs/domain/robots.md#torque-distribution) is the output stage's job (``RobotModel.motor_torques``).
"""

from __future__ import annotations

from sepa.robots import RobotModel

from .base import Controller, ControllerError, JointState, Reference, TrajectorySample
from .computed_torque import ComputedTorqueController
from .feedforward import FeedforwardController
from .modulated_pd import ModulatedPdController
from .nonlinear_pid import NonlinearPidController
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
from .phase_plane_pd import PhasePlanePdController
from .pid import PidController
from .robust_computed_torque import RobustComputedTorqueController
from .sliding_mode import SlidingModeController

#: Law name -> controller class.
CONTROLLER_CLASSES: dict[str, type[Controller]] = {
    cls.name: cls
    for cls in (
        PidController,
        FeedforwardController,
        ComputedTorqueController,
        SlidingModeController,
        RobustComputedTorqueController,
        NonlinearPidController,
        ModulatedPdController,
        PhasePlanePdController,
    )
}
assert tuple(CONTROLLER_CLASSES) == CONTROLLER_NAMES

#: Laws that need the model estimate (refuse model=None).  The others need it only for gravity
#: compensation.
MODEL_BASED = tuple(n for n, c in CONTROLLER_CLASSES.items() if c.requires_model)


def create_controller(name: str, params: ControllerParams, model: RobotModel | None, rate_hz: float) -> Controller:
    """Build the law ``name`` from its sub-model of ``params`` with the model ESTIMATE, at rate_hz.

    ``name`` normally is ``params.name``; another name builds that law from the same params.
    Raises ControllerError for an unknown name, a missing model or an unusable rate or gain set.
    """
    try:
        cls = CONTROLLER_CLASSES[name]
    except (KeyError, TypeError):
        raise ControllerError(f"unknown controller {name!r}: expected one of {', '.join(CONTROLLER_NAMES)}") from None
    if not isinstance(params, ControllerParams):
        raise ControllerError(f"create_controller needs ControllerParams, got {type(params).__name__}")
    return cls(params, model, rate_hz)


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
