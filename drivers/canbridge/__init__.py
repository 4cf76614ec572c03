"""The CAN I/O bridge path: a CiA 401 analog I/O module on CAN (config ``daq.backend = "canbridge"``).

Public API:

- ``CanBridgeParams`` (config ``[daq.canbridge]``), ``create(params, sim, plant, rate_hz, *,
  interface, channel, emulate_bridge, record_path)`` → ``CanBridgeDriver``;
- ``BridgeEmulator`` (the bridge, emulated, with sepa.drivers.sim behind it), ``ControlServer``,
  ``control_request``, ``read_record``: loaded on first use (``sepa.drivers.emulators.canbridge``),
  so importing the driver does not import the emulator;
- ``SocketBus``/``SocketBusHub``: the ``sepa-socket`` python-can interface (registered through
  python-can's ``can.interface`` entry point, pyproject.toml).

The driver (and python-can with it) and the ``sepa-socket`` bus are imported on first use too, so
the configuration, which needs only ``sepa.drivers.canbridge.params``, does not import python-can.

See docs/canbridge.md for the frames and objects the driver expects of a bridge.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from sepa.drivers.base import DriverConfigError
from sepa.drivers.canbridge.bustime import cycle_bus_time_s
from sepa.drivers.canbridge.params import BridgeEmulatorParams, CanBridgeParams, CobIdParams

if TYPE_CHECKING:
    from sepa.drivers.canbridge.driver import CanBridgeDriver, open_bus
    from sepa.drivers.canbridge.socketbus import INTERFACE_NAME, SocketBus, SocketBusHub
    from sepa.drivers.emulators.canbridge import BridgeEmulator, ControlServer, control_request, read_record

__all__ = [
    "BridgeEmulator",
    "BridgeEmulatorParams",
    "CanBridgeDriver",
    "CanBridgeParams",
    "CobIdParams",
    "ControlServer",
    "INTERFACE_NAME",
    "SocketBus",
    "SocketBusHub",
    "bus_load",
    "control_request",
    "create",
    "open_bus",
    "read_record",
]


#: names imported on first use (PEP 562): the driver and bus need python-can, the emulator the simulator
_LAZY = {
    "CanBridgeDriver": "sepa.drivers.canbridge.driver",
    "open_bus": "sepa.drivers.canbridge.driver",
    "INTERFACE_NAME": "sepa.drivers.canbridge.socketbus",
    "SocketBus": "sepa.drivers.canbridge.socketbus",
    "SocketBusHub": "sepa.drivers.canbridge.socketbus",
    **{
        n: "sepa.drivers.emulators.canbridge"
        for n in ("BridgeEmulator", "ControlServer", "control_request", "read_record")
    },
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(__import__(module, fromlist=[name]), name)  # __import__: seen by -X importtime


def bus_load(params: CanBridgeParams, rate_hz: float) -> float:
    """Worst-case bus load of the control cycle at ``rate_hz`` (SYNC, input TPDOs, both RPDOs and
    both heartbeats), as a fraction of the bus at ``params.bitrate_bit_s``."""
    period_s = 1.0 / rate_hz
    tpdo_bytes = [2 * len(subs) for _, _, subs in params.tpdo_groups()]
    rpdo_bytes = [2 * params.n_analog_outputs, 1]
    heartbeats = period_s / (params.daemon_heartbeat_period_ms / 1e3) + period_s / (
        params.bridge_heartbeat_period_ms / 1e3
    )
    return cycle_bus_time_s(tpdo_bytes, rpdo_bytes, params.bitrate_bit_s, heartbeats) * rate_hz


def create(
    params: CanBridgeParams,
    sim,
    plant,
    rate_hz: float,
    *,
    interface: str = "virtual",
    channel: str = "sepa0",
    emulate_bridge: bool = False,
    record_path=None,
) -> "CanBridgeDriver":
    """The CAN-bridge driver for the configured link.

    params: ``[daq.canbridge]``; interface/channel/emulate_bridge: ``daq.interface``,
    ``daq.channel``, ``daq.emulate_bridge``. With ``emulate_bridge`` the bridge emulator, with a
    ``sepa.drivers.sim.SimDriver(sim, plant, rate_hz)`` behind it, joins the same ``virtual`` channel
    and runs on a thread of this process from ``open()`` to ``close()`` (record: ``record_path``,
    else ``params.emulator.record_path``, JSON lines). Raises DriverError('config') when the loop rate would need more than
    ``params.max_bus_load`` of the bus, or when emulation is asked for on another interface.
    """
    load = bus_load(params, rate_hz)
    if load > params.max_bus_load:
        raise DriverConfigError(
            f"daq.canbridge: at {rate_hz:g} Hz one cycle's frames need {100 * load:.0f} % of the "
            f"{params.bitrate_bit_s / 1e6:g} Mbit/s bus (max_bus_load {100 * params.max_bus_load:.0f} %): "
            f"lower loop.rate_hz or raise bitrate_bit_s"
        )
    emulator = None
    if emulate_bridge:
        if interface != "virtual":
            raise DriverConfigError(
                f"daq.emulate_bridge needs daq.interface = 'virtual' (got {interface!r}); "
                f"for another process use `sepa emulate canbridge --socket PATH`"
            )
        from sepa.drivers.emulators.canbridge import BridgeEmulator
        from sepa.drivers.sim import SimDriver

        if getattr(sim, "time_base", "realtime") == "lockstep" and params.link_check_syncs:
            # a lockstep sim's time is not the wall clock's: a round trip measured against it means
            # nothing, and every SYNC of the check would advance the simulated arm a period
            params = params.model_copy(update={"link_check_syncs": 0})
        emulator = BridgeEmulator(
            params,
            SimDriver(sim, plant, rate_hz, card_watchdog=False),
            interface=interface,
            channel=channel,
            record_path=record_path or params.emulator.record_path,
        )
    from sepa.drivers.canbridge.driver import CanBridgeDriver

    return CanBridgeDriver(params, interface, channel, emulator=emulator, rate_hz=rate_hz)
