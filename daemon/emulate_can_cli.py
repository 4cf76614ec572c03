"""`sepa emulate canbridge`: the CiA 401 CAN bridge, emulated in its own process, with the simulated rig.

    sepa emulate canbridge --socket PATH [--config FILE] [--record FILE.jsonl] [--control PATH] [--duration S]

This process hosts the ``sepa-socket`` bus segment at PATH (the daemon connects with
``daq.interface = "sepa-socket"``, ``daq.channel = PATH``), runs the bridge node on it with a
realtime ``SimDriver`` behind it, records what it sees (JSON lines) and takes fault injections as
JSON lines on the control socket (default ``PATH.ctl``; see sepa.drivers.canbridge.emulator.ControlServer).
It prints one line ``ready: ...`` when the node has booted, and runs until SIGTERM/SIGINT, the
control command ``shutdown``, or ``--duration``.

The configuration file is a sepa TOML configuration; only ``[daq.canbridge]``, ``[sim]``
(``time_base`` is forced to ``realtime``), ``[robot]`` and ``loop.rate_hz`` are read.
Standalone: ``python -m sepa.emulate_can_cli canbridge --socket PATH``.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from sepa.errors import SepaError, UsageError


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``emulate`` (with its ``canbridge`` device) to the top-level sub-parsers."""
    emulate = subparsers.add_parser("emulate", help="run a DAQ device emulator (for tests and demos)",
                                    description="Run a DAQ device emulator with the simulated rig behind it.")
    devices = emulate.add_subparsers(dest="device", metavar="DEVICE")
    add_canbridge_parser(devices)
    return emulate


def add_canbridge_parser(emulate_subparsers) -> argparse.ArgumentParser:
    """Add the ``canbridge`` device to an existing ``sepa emulate`` sub-parser set."""
    p = emulate_subparsers.add_parser(
        "canbridge", help="CiA 401 CAN I/O bridge on a sepa-socket bus segment",
        description="Emulate the CiA 401 CAN I/O bridge in this process, hosting the sepa-socket bus at --socket.")
    p.add_argument("--socket", required=True, metavar="PATH", help="Unix socket path of the bus segment (this process hosts the hub)")
    p.add_argument("--config", metavar="FILE", help="sepa TOML config ([daq.canbridge], [sim], [robot], loop.rate_hz); default: built-in defaults")
    p.add_argument("--record", metavar="FILE.jsonl", help="record outputs, drive enable and events as JSON lines")
    p.add_argument("--control", metavar="PATH", help="JSON-lines control socket (default: PATH.ctl)")
    p.add_argument("--duration", type=float, metavar="S", help="exit after S seconds (default: until SIGTERM/SIGINT)")
    p.set_defaults(func=run_canbridge)
    return p


def load_emulator_config(path: str | None):
    """``(CanBridgeParams, SimParams (realtime), RobotModel, rate_hz)`` from a whole sepa configuration
    (the same file the daemon runs; the embedded default without one)."""
    from sepa.config import load_config

    cfg = load_config(path, ["sim.time_base=realtime"]).config
    return cfg.daq.canbridge, cfg.sim, cfg.plant_model(), cfg.loop.rate_hz


def run_canbridge(args) -> int:
    from sepa.drivers.base import DriverError
    from sepa.drivers.canbridge import BridgeEmulator, ControlServer, SocketBusHub
    from sepa.drivers.sim import SimDriver

    params, sim_params, robot, rate = load_emulator_config(args.config)
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration must be positive, got {args.duration}")
    try:
        sim = SimDriver(sim_params, robot, rate, card_watchdog=False)  # the bridge has its own
    except DriverError as exc:
        raise UsageError(f"sim: {exc.message}") from None
    try:
        hub = SocketBusHub(args.socket).start()
    except Exception as exc:  # noqa: BLE001 - CanInitializationError, OSError: say which path
        raise SepaError(f"cannot host the bus segment at {args.socket}: {exc}") from None
    stop = threading.Event()
    emulator = BridgeEmulator(params, sim, interface="sepa-socket", channel=args.socket, record_path=args.record)
    control_path = args.control or f"{args.socket}.ctl"
    control = None
    old = {}
    try:
        emulator.start()
        control = ControlServer(emulator, control_path, on_shutdown=stop.set).start()
        for sig in (signal.SIGTERM, signal.SIGINT):
            old[sig] = signal.signal(sig, lambda *_: stop.set())
        print(f"ready: canbridge node {params.node_id} on sepa-socket {args.socket} (control {control_path}, "
              f"record {args.record or 'none'})", flush=True)
        deadline = None if args.duration is None else time.monotonic() + args.duration
        while not stop.is_set() and emulator.running:
            if deadline is not None and time.monotonic() >= deadline:
                break
            stop.wait(0.05)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        if control is not None:
            control.stop()
        emulator.stop()
        hub.stop()
    if emulator.stopped_reason:
        print(f"sepa emulate canbridge: {emulator.stopped_reason}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry: ``python -m sepa.emulate_can_cli canbridge --socket PATH ...`` (= ``sepa emulate``)."""
    from sepa.cli import main as sepa_main

    return sepa_main(["emulate", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
