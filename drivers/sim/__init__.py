"""Simulated hardware: the robot's true dynamics behind a simulated AD512-class DAQ card.

Public API: ``SimParams`` (config ``[sim]``), ``SimDriver(params, robot, rate_hz)``, the
``ActuatorState`` it exposes, and the fault kinds ``FAULT_KINDS`` for ``SimDriver.inject``.
The names are imported on first use (PEP 562): the configuration needs only the parameters.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sepa.drivers.sim.driver import ActuatorState, SimDriver
    from sepa.drivers.sim.faults import FAULT_KINDS
    from sepa.drivers.sim.params import (
        AmplifierParams,
        ChannelMap,
        FrictionParams,
        IdealTorqueParams,
        SensorParams,
        SimParams,
    )

_EXPORTS = {
    "ActuatorState": "sepa.drivers.sim.driver",
    "SimDriver": "sepa.drivers.sim.driver",
    "FAULT_KINDS": "sepa.drivers.sim.faults",
    **{
        name: "sepa.drivers.sim.params"
        for name in (
            "AmplifierParams",
            "ChannelMap",
            "FrictionParams",
            "IdealTorqueParams",
            "SensorParams",
            "SimParams",
        )
    },
}

__all__ = [
    "ActuatorState",
    "AmplifierParams",
    "ChannelMap",
    "FAULT_KINDS",
    "FrictionParams",
    "IdealTorqueParams",
    "SensorParams",
    "SimDriver",
    "SimParams",
]


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(__import__(module, fromlist=[name]), name)  # __import__: seen by -X importtime
