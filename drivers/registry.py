"""Backends by name, as python-can chooses interfaces: config ``daq.backend`` → a DaqDriver."""

from __future__ import annotations

from sepa.drivers.base import DaqDriver

#: Backend names accepted by config ``daq.backend``.
BACKENDS = ("sim", "ad512", "canbridge")


class BackendUnavailable(RuntimeError):
    """The named backend cannot be created here (not built, or missing its hardware)."""


def create_driver(backend: str, *, daq, sim, plant, rate_hz: float) -> DaqDriver:
    """Create the driver for ``backend``.

    daq: the [daq] parameters; sim: the [sim] parameters (simulated truth); plant: the simulated
    robot's true model (a sepa.robots.RobotModel, never a controller's estimate).
    """
    if backend == "sim":
        from sepa.drivers.sim import SimDriver

        return SimDriver(sim, plant, rate_hz)
    if backend == "canbridge":
        from sepa.drivers.canbridge import create

        return create(
            daq.canbridge,
            sim,
            plant,
            rate_hz,
            interface=daq.interface,
            channel=daq.channel,
            emulate_bridge=daq.emulate_bridge,
        )
    if backend == "ad512":
        from sepa.drivers.ad512 import create

        return create(daq, sim, plant, rate_hz)
    raise BackendUnavailable(f"daq.backend {backend!r} is unknown: expected one of {', '.join(BACKENDS)}")
