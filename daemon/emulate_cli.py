"""`sepa emulate ad512`: the AD512 card emulator on a pseudo-terminal, in its own process.

    sepa emulate ad512 --pty-link PATH [--config FILE] [--set KEY=VALUE] [--fault-socket PATH]
                       [--record FILE.jsonl] [--seed N] [--duration S]

PATH becomes a symlink to the pty's slave device: point ``daq.port`` at it. From ``--config``
(a sepa TOML file) the emulator uses ``[robot]`` (the simulated robot, default the two-cell rig),
``[sim]`` (the simulated truth; its time base is forced to real time) and ``[daq.ad512]`` (the
link whose timing it models and the wiring: drive-enable bit); every other section is ignored.
Also runnable without the lead's CLI wiring: ``python -m sepa.emulate_cli emulate ad512 ...``.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from sepa.errors import SepaError, UsageError


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``emulate ad512``. If another module already added ``emulate`` (e.g. sepa.emulate_can_cli,
    registered first), ``ad512`` joins its devices instead of clashing with it."""
    existing = sub.choices.get("emulate")
    devices = None
    if existing is not None:
        devices = next((a for a in existing._actions if isinstance(a, argparse._SubParsersAction)), None)
    if devices is None:
        p = sub.add_parser(
            "emulate", help="run a device emulator (tests, bench demos, driver development)",
            description="Run a device emulator in the foreground until SIGINT/SIGTERM.")
        p.set_defaults(func=lambda args: _no_device(p))
        devices = p.add_subparsers(dest="device", metavar="DEVICE")
    add_ad512_parser(devices)


def add_ad512_parser(devices: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``ad512`` device to an existing ``sepa emulate`` sub-parser set."""
    a = devices.add_parser(
        "ad512", help="the AD512-class card on a pseudo-terminal, the simulated rig behind it",
        description="Serve the AD512 link protocol on a pseudo-terminal (PATH becomes a symlink to it) with "
        "the simulated robot behind the card. Replies are delayed by the configured link's wire time "
        "(UART: 10 bits per byte at the baud rate; USB: replies on frame boundaries). Faults are injected "
        "through --fault-socket (JSON lines); what the card saw goes to --record (JSON lines).",
        epilog="examples:\n"
        "  sepa emulate ad512 --pty-link /tmp/ad512 --record /tmp/ad512.jsonl\n"
        "  sepa emulate ad512 --pty-link /tmp/ad512 --set daq.ad512.link.kind=usb --fault-socket /tmp/ad512.ctl\n"
        "  echo '{\"cmd\": \"inject\", \"kind\": \"estop_open\"}' | socat - UNIX-CONNECT:/tmp/ad512.ctl",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    a.add_argument("--pty-link", metavar="PATH", required=True, help="symlink to create for the pty slave (daq.port)")
    a.add_argument("--config", metavar="FILE", help="sepa TOML config: [robot], [sim], [daq.ad512] are used")
    a.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override a config key by its dotted path, e.g. daq.ad512.link.baud_rate=921600 (repeatable)")
    a.add_argument("--fault-socket", metavar="PATH", help="Unix socket accepting fault commands as JSON lines")
    a.add_argument("--record", metavar="FILE", help="JSON-lines record of what the card saw")
    a.add_argument("--seed", type=int, default=0, help="seed of the injected garbage bytes (default 0)")
    a.add_argument("--duration", metavar="S", type=float, help="stop after S seconds (default: until a signal)")
    a.set_defaults(func=cmd_emulate_ad512)
    return a


def _no_device(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


# --- configuration -----------------------------------------------------------------------------------
def load_emulator_config(path: str | None, overrides: list[str]):
    """→ (Ad512Params, SimParams, RobotModel): the card settings, the simulated truth and the robot
    of a whole sepa configuration (the same file the daemon runs; the embedded default without one)."""
    from sepa.config import load_config

    cfg = load_config(path, overrides).config
    return cfg.daq.ad512, cfg.sim, cfg.plant_model()


# --- the command ----------------------------------------------------------------------------------------
def cmd_emulate_ad512(args: argparse.Namespace) -> int:
    from sepa.drivers.ad512.emulator import FAULT_HELP, Ad512Emulator

    params, sim, robot = load_emulator_config(args.config, args.overrides)
    if args.duration is not None and not args.duration > 0:
        raise UsageError(f"--duration: {args.duration} must be positive")
    try:
        emu = Ad512Emulator(args.pty_link, params, sim_params=sim, robot=robot, record_path=args.record,
                            fault_socket=args.fault_socket, seed=args.seed)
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
        print(f"ad512 emulator: {emu.link_path} -> {emu.pty_name} ({params.describe_link()}, "
              f"drive enable DO{params.drive_enable_bit})", flush=True)
        if args.fault_socket:
            print(f"ad512 emulator: fault socket {emu._ctl_path}: {FAULT_HELP}", flush=True)

    try:
        emu.run(on_ready=_ready)
    except FileExistsError as exc:
        raise UsageError(str(exc)) from None
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry: ``python -m sepa.emulate_cli emulate ad512 --pty-link PATH ...`` (= ``sepa``)."""
    from sepa.cli import main as sepa_main

    return sepa_main(argv)


if __name__ == "__main__":
    sys.exit(main())
