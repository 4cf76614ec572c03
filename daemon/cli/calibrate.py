"""`sepa calibrate`: walk through potentiometer and tachometer calibration, write it to the config.

    sepa calibrate --config FILE [--set KEY=VALUE] [--positions "a1,b1;a2,b2"] [--tach manual|drive|skip]
                   [--no-prompt] [--yes] [--dry-run | --output FILE] [--no-backup] [--json] ...

The procedure and its arithmetic are sepa.calibrate's. This module is the command line: the
options, the prompts on the terminal (Enter to measure; the driver keeps cycling with the
outputs safe while it waits) and the writing of the result.
"""

from __future__ import annotations

import argparse
import json
import select
import sys
import time
from pathlib import Path

from sepa.cli._args import add_config, add_set
from sepa.errors import UsageError

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "calibrate"
HELP = "calibrate the potentiometers and tachometers and write [signals] of the config"


EPILOG = """\
examples:
  # both joints at 0.6 / 2.0 rad, then at 1.3 / 2.7 rad; then each joint moved by hand at a steady speed
  sepa calibrate --config config/rig-ad512.toml --positions "0.6,1.3;2.0,2.7"
  # the tachometers from moves the daemon drives (the arm powered; asks for 'yes' first)
  sepa calibrate --config config/rig-ad512.toml --tach drive
  # scripted: no prompts (each pose is measured once the arm has moved there and is still)
  sepa calibrate --config rig.toml --positions "0.6,1.3;2.0,2.7" --no-prompt --tach drive --yes --json
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        VERB,
        help=HELP,
        description="Potentiometers: the arm is placed at two known poses (--positions); at each, the pot volts are "
        "averaged once the arm is still; gain = Δangle/ΔV, centre = angle − gain·V. Tachometers: a constant-speed "
        "move per joint (by hand: --tach manual; by the daemon's controller: --tach drive); the scale is the ratio "
        "of the differentiated-pot speed to the tach volts over the steady part. Works with every daq.backend. "
        "The result replaces signals.pot_rad_per_v, pot_center_rad, tach_rad_s_per_v (and tach_sign) in the "
        "config file, every other line kept, the original saved as FILE.bak.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_config(p, help="TOML configuration to calibrate (and to write, unless --output/--dry-run)")
    add_set(p, help="override a config key for this command, e.g. daq.port=/dev/ttyUSB0 (not written; repeatable)")
    p.add_argument(
        "--positions",
        metavar="A1,B1;A2,B2",
        help="known angles, rad: joint 1 at pose 1 and pose 2; joint 2 at pose 1 and pose 2 "
        "(omitted: keep the configured potentiometer calibration)",
    )
    p.add_argument(
        "--tach",
        choices=("manual", "drive", "skip"),
        default="manual",
        help="tachometers: moved by hand (manual, default), driven by the controller (drive), or not (skip)",
    )
    p.add_argument(
        "--no-prompt",
        action="store_true",
        help="never wait for Enter: measure each pose once the arm has moved there and is still; "
        "record each manual move at once",
    )
    p.add_argument("--yes", action="store_true", help="--tach drive: the motion is confirmed (needed with --no-prompt)")
    p.add_argument("--average", metavar="S", type=float, default=0.5, help="pot averaging window, s (default 0.5)")
    p.add_argument(
        "--still",
        metavar="V",
        type=float,
        default=0.005,
        help="largest pot drift over the window that counts as still, V (default 0.005)",
    )
    p.add_argument(
        "--speed", metavar="RAD_S", type=float, default=1.0, help="constant speed of the tach moves, rad/s (default 1)"
    )
    p.add_argument(
        "--distance", metavar="RAD", type=float, default=1.0, help="--tach drive: distance per joint, rad (default 1)"
    )
    p.add_argument(
        "--record", metavar="S", type=float, default=3.0, help="--tach manual: recording per joint, s (default 3)"
    )
    p.add_argument(
        "--wait",
        metavar="S",
        type=float,
        default=120.0,
        help="longest wait for the arm or a key press, s (default 120)",
    )
    p.add_argument(
        "--log",
        metavar="PATH",
        help="--tach drive: log of the move (default <recorder.directory>/calibrate-<time>.mcap)",
    )
    out = p.add_mutually_exclusive_group()
    out.add_argument("--dry-run", action="store_true", help="measure and print, write nothing")
    out.add_argument("--output", metavar="FILE", help="write the calibrated configuration to FILE instead of --config")
    p.add_argument("--no-backup", action="store_true", help="do not keep FILE.bak of the file written")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object (messages go to stderr)")
    p.set_defaults(func=cmd_calibrate)


class TerminalConsole:
    """Messages to a stream; prompts answered by a line on stdin while ``idle()`` keeps cycling."""

    def __init__(self, out=None, inp=None):
        self.out = out or sys.stdout
        self.inp = inp or sys.stdin

    def say(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def wait_enter(self, prompt: str, idle, timeout_s: float) -> str:
        from sepa.calibrate import CalibrationError

        print(f"  {prompt}", file=self.out, flush=True)
        t_end = time.monotonic() + timeout_s
        while True:
            idle()
            try:
                ready = select.select([self.inp], [], [], 0.0)[0]
            except (ValueError, OSError):
                raise CalibrationError(
                    "cannot wait for an answer: standard input is not readable (use --no-prompt)"
                ) from None
            if ready:
                line = self.inp.readline()
                if not line:
                    raise CalibrationError("no answer: standard input is closed (use --no-prompt in scripts)")
                return line
            if time.monotonic() > t_end:
                raise CalibrationError(f"no answer within {timeout_s:g} s")


def cmd_calibrate(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from sepa.calibrate import (
        CalibrationParams,
        Calibrator,
        parse_positions,
        set_toml_keys,
        write_calibration,
        write_config_text,
    )
    from sepa.config import load_config

    if args.config is None and args.output is None and not args.dry_run:
        raise UsageError("no file to write: give --config FILE (it is updated), --output FILE, or --dry-run")
    positions = parse_positions(args.positions) if args.positions is not None else None
    try:
        params = CalibrationParams(
            positions_rad=positions,
            tach=args.tach,
            prompt=not args.no_prompt,
            confirm_motion=args.yes,
            average_s=args.average,
            still_v=args.still,
            tach_speed_rad_s=args.speed,
            tach_distance_rad=args.distance,
            tach_record_s=args.record,
            wait_s=args.wait,
        )
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise UsageError(f"{where + ': ' if where else ''}{first['msg'].removeprefix('Value error, ')}") from None
    loaded = load_config(args.config, args.overrides)
    console = TerminalConsole(out=sys.stderr if args.json else sys.stdout)
    cal = Calibrator(loaded, params, console, log_path=Path(args.log).absolute() if args.log else None)
    console.say(
        f"sepa calibrate: daq.backend {loaded.config.daq.backend} at {loaded.config.loop.rate_hz:g} Hz "
        f"(config {loaded.source}); the outputs stay at 0 V, drives disabled"
        + (" except during the drive move" if params.tach == "drive" else "")
    )
    result = cal.run()
    written = backup = None
    if not args.dry_run:
        if args.output:
            target = Path(args.output)
            text = set_toml_keys(loaded.text, "signals", result.values, note=result.note(), source=loaded.source)
            backup = write_config_text(target, text, backup=not args.no_backup)
        else:
            target = Path(args.config)
            backup = write_calibration(result, target, backup=not args.no_backup)
        written = str(target)
        console.say(
            f"wrote [signals] {', '.join(result.values)} to {target}"
            + (f" (the original is {backup})" if backup else "")
        )
    else:
        console.say(
            "dry run: nothing written; [signals] would be: " + "; ".join(f"{k} = {v}" for k, v in result.values.items())
        )
    if args.json:
        out = result.as_dict()
        out["written"] = written
        out["backup"] = str(backup) if backup else None
        print(json.dumps(out))
    return 0
