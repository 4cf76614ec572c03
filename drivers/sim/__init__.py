"""Simulated hardware: the robot's true dynamics behind a simulated AD512-class DAQ card.

Public API: ``SimParams`` (config ``[sim]``), ``SimDriver(params, robot, rate_hz)``, the
``ActuatorState`` it exposes, and the fault kinds ``FAULT_KINDS`` for ``SimDriver.inject``.
"""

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
