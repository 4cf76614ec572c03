"""`sepa emulate canbridge | ad512`: a DAQ device emulator in its own process, the simulated rig behind it.

    sepa emulate canbridge --socket PATH [--config FILE] [--record FILE.jsonl] [--control PATH] [--duration S]
    sepa emulate ad512 --pty-link PATH [--config FILE] [--set KEY=VALUE] [--fault-socket PATH]
                       [--record FILE.jsonl] [--seed N] [--duration S]

**canbridge**: this process hosts the ``sepa-socket`` bus segment at PATH (the daemon connects with
``daq.interface = "sepa-socket"``, ``daq.channel = PATH``), runs the CiA 401 bridge node on it with
a realtime ``SimDriver`` behind it, records what it sees (JSON lines) and takes fault injections
as JSON lines on the control socket (default ``PATH.ctl``; see
sepa.drivers.emulators.canbridge.ControlServer). It prints one line ``ready: ...`` when the node
has booted, and runs until SIGTERM/SIGINT, the control command ``shutdown``, or ``--duration``.
Only ``[daq.canbridge]``, ``[sim]`` (``time_base`` forced to ``realtime``), ``[robot]`` and
``loop.rate_hz`` of the configuration are read.

**ad512**: the AD512 card emulator on a pseudo-terminal; PATH becomes a symlink to the pty's
slave device: point ``daq.port`` at it. From ``--config`` the emulator uses ``[robot]`` (the
simulated robot, default the two-cell rig), ``[sim]`` (the simulated truth; its time base is
forced to real time) and ``[daq.ad512]`` (the link whose timing it models and the wiring:
drive-enable bit); every other section is ignored.

Stand-alone: ``python -m sepa.cli.emulate canbridge --socket PATH`` (= ``sepa emulate ...``).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from sepa.cli._args import add_config, add_set
from sepa.errors import SepaError, UsageError

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "emulate"
HELP = "run a DAQ device emulator (for tests and demos)"


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``emulate`` with its devices ``canbridge`` and ``ad512`` to the top-level sub-parsers."""
    emulate = subparsers.add_parser(
        VERB, help=HELP, description="Run a DAQ device emulator with the simulated rig behind it."
    )
    devices = emulate.add_subparsers(dest="device", metavar="DEVICE")
    add_canbridge_parser(devices)
    add_ad512_parser(devices)
    return emulate


# --- canbridge ------------------------------------------------------------------------------------
def add_canbridge_parser(devices: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``canbridge`` device to the ``sepa emulate`` sub-parsers."""
    p = devices.add_parser(
        "canbridge",
        help="CiA 401 CAN I/O bridge on a sepa-socket bus segment",
        description="Emulate the CiA 401 CAN I/O bridge in this process, hosting the sepa-socket bus at --socket.",
    )
    p.add_argument(
        "--socket",
        required=True,
        metavar="PATH",
        help="Unix socket path of the bus segment (this process hosts the hub)",
    )
    add_config(p, help="sepa TOML config ([daq.canbridge], [sim], [robot], loop.rate_hz); default: built-in defaults")
    p.add_argument("--record", metavar="FILE.jsonl", help="record outputs, drive enable and events as JSON lines")
    p.add_argument("--control", metavar="PATH", help="JSON-lines control socket (default: PATH.ctl)")
    p.add_argument("--duration", type=float, metavar="S", help="exit after S seconds (default: until SIGTERM/SIGINT)")
    p.set_defaults(func=run_canbridge)
    return p


def load_canbridge_config(path: str | None):
    """``(CanBridgeParams, SimParams (realtime), RobotModel, rate_hz)`` from a whole sepa configuration
    (the same file the daemon runs; the embedded default without one)."""
    from sepa.config import load_config

    cfg = load_config(path, ["sim.time_base=realtime"]).config
    return cfg.daq.canbridge, cfg.sim, cfg.plant_model(), cfg.loop.rate_hz


def run_canbridge(args) -> int:
    from sepa.drivers.base import DriverError
    from sepa.drivers.canbridge import BridgeEmulator, ControlServer, SocketBusHub
    from sepa.drivers.sim import SimDriver

    params, sim_params, robot, rate = load_canbridge_config(args.config)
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
        print(
            f"ready: canbridge node {params.node_id} on sepa-socket {args.socket} (control {control_path}, "
            f"record {args.record or 'none'})",
            flush=True,
        )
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


# --- ad512 ----------------------------------------------------------------------------------------
def add_ad512_parser(devices: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``ad512`` device to the ``sepa emulate`` sub-parsers."""
    a = devices.add_parser(
        "ad512",
        help="the AD512-class card on a pseudo-terminal, the simulated rig behind it",
        description="Serve the AD512 link protocol on a pseudo-terminal (PATH becomes a symlink to it) with "
        "the simulated robot behind the card. Replies are delayed by the configured link's wire time "
        "(UART: 10 bits per byte at the baud rate; USB: replies on frame boundaries). Faults are injected "
        "through --fault-socket (JSON lines); what the card saw goes to --record (JSON lines).",
        epilog="examples:\n"
        "  sepa emulate ad512 --pty-link /tmp/ad512 --record /tmp/ad512.jsonl\n"
        "  sepa emulate ad512 --pty-link /tmp/ad512 --set daq.ad512.link.kind=usb --fault-socket /tmp/ad512.ctl\n"
        "  echo '{\"cmd\": \"inject\", \"kind\": \"estop_open\"}' | socat - UNIX-CONNECT:/tmp/ad512.ctl",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    a.add_argument("--pty-link", metavar="PATH", required=True, help="symlink to create for the pty slave (daq.port)")
    add_config(a, help="sepa TOML config: [robot], [sim], [daq.ad512] are used")
    add_set(a, help="override a config key by its dotted path, e.g. daq.ad512.link.baud_rate=921600 (repeatable)")
    a.add_argument("--fault-socket", metavar="PATH", help="Unix socket accepting fault commands as JSON lines")
    a.add_argument("--record", metavar="FILE", help="JSON-lines record of what the card saw")
    a.add_argument("--seed", type=int, default=0, help="seed of the injected garbage bytes (default 0)")
    a.add_argument("--duration", metavar="S", type=float, help="stop after S seconds (default: until a signal)")
    a.set_defaults(func=cmd_emulate_ad512)
    return a


def load_emulator_config(path: str | None, overrides: list[str]):
    """→ (Ad512Params, SimParams, RobotModel): the card settings, the simulated truth and the robot
    of a whole sepa configuration (the same file the daemon runs; the embedded default without one)."""
    from sepa.config import load_config

    cfg = load_config(path, overrides).config
    return cfg.daq.ad512, cfg.sim, cfg.plant_model()


def cmd_emulate_ad512(args: argparse.Namespace) -> int:
    from sepa.drivers.emulators.ad512 import FAULT_HELP, Ad512Emulator

    params, sim, robot = load_emulator_config(args.config, args.overrides)
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration: {args.duration} must be positive")
    try:
        emu = Ad512Emulator(
            args.pty_link,
            params,
            sim_params=sim,
            robot=robot,
            record_path=args.record,
            fault_socket=args.fault_socket,
            seed=args.seed,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise SepaError(f"cannot start the emulator: {exc}") from None

    def _stop(*_):
        emu.stop()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    if args.duration is not None:
        timer = threading.Timer(args.duration, emu.stop)
        timer.daemon = True
        timer.start()

    def _ready():
        print(
            f"ad512 emulator: {emu.link_path} -> {emu.pty_name} ({params.describe_link()}, "
            f"drive enable DO{params.drive_enable_bit})",
            flush=True,
        )
        if args.fault_socket:
            print(f"ad512 emulator: fault socket {emu._ctl_path}: {FAULT_HELP}", flush=True)

    try:
        emu.run(on_ready=_ready)
    except FileExistsError as exc:
        raise UsageError(str(exc)) from None
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry: ``python -m sepa.cli.emulate DEVICE ...`` is ``sepa emulate DEVICE ...``."""
    from sepa.cli import main as sepa_main

    return sepa_main(["emulate", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
