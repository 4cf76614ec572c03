"""`sepa study ...`: the offline design studies of docs/domain/studies.md on the command line.

    sepa study payload    [--torque-limit N·M] [--mass KG] [--half-length M] [--motor-mass KG] [--json] [--plot FILE.png]
    sepa study redundancy [--case I|II] [--json] [--plot FILE.png]
    sepa study balance    --cells C [--mass KG] [--half-length M] [--json]
    sepa study workspace  --cells C [--half-length M] [--mass KG] [--singularity-margin S] [--plot FILE.png] [--json]
    sepa study experiments [--configs DIR] [--no-effects] [--markdown FILE.md] [--plot FILE.png] [--json]

Exit status: 0 done, 1 failed, 2 bad usage (the option is named).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from sepa.errors import SepaError, UsageError

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "study"
HELP = "offline design studies (payload, redundancy, balance, workspace, the source's experiments)"


if TYPE_CHECKING:
    from pydantic import BaseModel

#: The load cases of ``sepa.studies.redundancy.CASE_MOTOR_MASS_KG``, spelled out so that parsing does
#: not import the study (numpy); tests/test_cli_imports.py holds the two equal.
REDUNDANCY_CASES = ("I", "II")

#: Parameter field -> command-line option, for error messages.
_OPTION_OF_FIELD = {
    "torque_limit_nm": "--torque-limit",
    "mass_kg": "--mass",
    "half_length_m": "--half-length",
    "motor_mass_kg": "--motor-mass",
    "cells": "--cells",
    "case": "--case",
    "singularity_margin": "--singularity-margin",
}


def _params(model: type[BaseModel], **values: Any) -> Any:
    """Build validated parameters from options given (None = default); errors name the option."""
    from pydantic import ValidationError

    given = {k: v for k, v in values.items() if v is not None}
    try:
        return model(**given)
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            field = str(err["loc"][0]) if err["loc"] else "?"
            option = _OPTION_OF_FIELD.get(field, field)
            problems.append(f"{option}: {err['msg']} (got {given.get(field)!r})")
        raise UsageError("; ".join(problems)) from None


def _plot_path(value: str | None) -> Path | None:
    """Check a --plot target before any work is done."""
    if value is None:
        return None
    path = Path(value)
    if path.suffix.lower() != ".png":
        raise UsageError(f"--plot: the figure is written as PNG, give a file name ending in .png (got {value!r})")
    if not path.parent.is_dir():
        raise UsageError(f"--plot: directory {str(path.parent)!r} does not exist")
    return path


def _write_plot(plot: Callable[[Path], Path], path: Path, quiet: bool) -> None:
    try:
        plot(path)
    except OSError as exc:
        raise SepaError(f"cannot write plot {str(path)!r}: {exc}") from exc
    print(f"plot written to {path}", file=sys.stderr if quiet else sys.stdout)


def _print_json(doc: dict) -> None:
    print(json.dumps(doc))


# --- sub-commands -----------------------------------------------------------------------------


def _cmd_payload(args: argparse.Namespace) -> int:
    from sepa.studies import payload

    params = _params(
        payload.PayloadStudyParams,
        torque_limit_nm=args.torque_limit,
        mass_kg=args.mass,
        half_length_m=args.half_length,
        motor_mass_kg=args.motor_mass,
    )
    plot = _plot_path(args.plot)
    result = payload.run_payload_study(params)
    if args.json:
        _print_json(result.to_json_dict())
    else:
        print(payload.format_payload_table(result))
    if plot:
        _write_plot(lambda p: payload.plot_payload_study(result, p), plot, args.json)
    return 0


def _cmd_redundancy(args: argparse.Namespace) -> int:
    from sepa.studies import redundancy

    params = _params(redundancy.RedundancyStudyParams, case=args.case)
    plot = _plot_path(args.plot)
    result = redundancy.run_redundancy_study(params)
    if args.json:
        _print_json(result.to_json_dict())
    else:
        print(redundancy.format_redundancy_table(result))
    if plot:
        _write_plot(lambda p: redundancy.plot_redundancy_study(result, p), plot, args.json)
    return 0


def _cmd_balance(args: argparse.Namespace) -> int:
    from sepa.studies import balance

    params = _params(balance.BalanceStudyParams, cells=args.cells, mass_kg=args.mass, half_length_m=args.half_length)
    result = balance.run_balance_study(params)
    if args.json:
        _print_json(result.to_json_dict())
    else:
        print(balance.format_balance_report(result, params))
    return 0


def _cmd_workspace(args: argparse.Namespace) -> int:
    from sepa.studies import workspace

    params = _params(
        workspace.WorkspaceStudyParams,
        cells=args.cells,
        half_length_m=args.half_length,
        mass_kg=args.mass,
        singularity_margin=args.singularity_margin,
    )
    plot = _plot_path(args.plot)
    result = workspace.run_workspace_study(params)
    if args.json:
        _print_json(result.to_json_dict())
    else:
        print(workspace.format_workspace_report(result))
    if plot:
        _write_plot(lambda p: workspace.plot_workspace(result, p), plot, args.json)
    return 0


def cmd_experiments(args: argparse.Namespace) -> int:
    """`sepa study experiments`: replay config/source/ in lockstep; the side-by-side table."""
    from sepa.studies import experiments

    plot = _plot_path(args.plot)
    md = Path(args.markdown) if args.markdown else None
    if md is not None and not md.parent.is_dir():
        raise UsageError(f"--markdown: directory {str(md.parent)!r} does not exist")
    progress = None if args.json else (lambda name: print(f"running {name}", file=sys.stderr, flush=True))
    directory = Path(args.configs) if args.configs else experiments.SOURCE_CONFIG_DIR
    if not directory.is_dir():
        raise UsageError(f"--configs: directory {str(directory)!r} does not exist")
    result = experiments.run_experiments(directory, effects=not args.no_effects, progress=progress)
    if args.json:
        _print_json(result.to_json_dict())
    else:
        print(experiments.format_text(result))
    if md is not None:
        command = (
            "sepa study experiments"
            + (" --no-effects" if args.no_effects else "")
            + f" --markdown {args.markdown}"
            + (f" --plot {args.plot}" if plot else "")
        )
        figure = None
        if plot is not None:  # linked relative to the report when it sits beside it
            try:
                figure = str(plot.resolve().relative_to(md.resolve().parent))
            except ValueError:
                figure = str(plot.resolve())
        try:
            md.write_text(experiments.format_markdown(result, command, figure))
        except OSError as exc:
            raise SepaError(f"cannot write {str(md)!r}: {exc}") from exc
        print(f"report written to {md}", file=sys.stderr if args.json else sys.stdout)
    if plot:
        _write_plot(lambda p: experiments.plot_experiments(result, p), plot, args.json)
    return 0


def add_experiments_parser(sub) -> None:
    """The `experiments` sub-command's options."""
    e = sub.add_parser(
        "experiments",
        help="replay the source's rig experiments (config/source/) beside its figures",
        description="Run every configuration of config/source/ in lockstep and print the source's "
        "figure, the simulator's, their ratio and whether each finding of the source holds.",
    )
    e.add_argument(
        "--configs", metavar="DIR", help="the source configurations (default: the repository's config/source/)"
    )
    e.add_argument("--no-effects", action="store_true", help="skip the plant-effect variants of the fast-sine run")
    e.add_argument("--markdown", metavar="FILE.md", help="write the report (docs/EXPERIMENTS.md is written this way)")
    e.add_argument("--plot", metavar="FILE.png", help="write source vs simulator bars and the effect variants")
    e.add_argument("--json", action="store_true", help="print the result as JSON")
    e.set_defaults(func=cmd_experiments)


def _case(value: str) -> str:
    return value.strip().upper()


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `study` with its sub-commands to the `sepa` parser."""
    study = subparsers.add_parser(
        VERB, help=HELP, description="Offline design studies built on the robot models (docs/domain/studies.md)."
    )
    sub = study.add_subparsers(dest="study", metavar="STUDY")

    def _no_study(_args: argparse.Namespace) -> int:
        study.print_help(sys.stderr)
        return 2

    study.set_defaults(func=_no_study)

    p = sub.add_parser(
        "payload",
        help="payload capacity of the SEPA modes along the quintic",
        description="Heaviest payload (to the gram) whose peak motor torque along the quintic "
        "stays within the limit, for the normal, redundant and serial modes.",
        epilog="examples:\n  sepa study payload --plot payload.png\n  sepa study payload --torque-limit 5 --json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--torque-limit", type=float, metavar="N·M", help="torque limit of every motor, N·m (default 6.5)")
    p.add_argument("--mass", type=float, metavar="KG", help="link mass m, kg (default 0.25)")
    p.add_argument("--half-length", type=float, metavar="M", help="link half-length L, m (default 0.125)")
    p.add_argument("--motor-mass", type=float, metavar="KG", help="motor C mass m_m, kg (default 0.44)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="FILE.png", help="write capacity bars and peak torque vs payload curves")
    p.set_defaults(func=_cmd_payload)

    r = sub.add_parser(
        "redundancy",
        help="redundant motor at the middle joint vs at the tip",
        description="Peak and RMS of |τ1|+|τ2|+|τ_redundant| along the cubic for the eight load "
        "tests, redundant motor at the middle joint or at the tip joint.",
        epilog="examples:\n  sepa study redundancy\n  sepa study redundancy --case II --plot redundancy.png",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    r.add_argument(
        "--case",
        type=_case,
        choices=REDUNDANCY_CASES,
        default="I",
        help="I: motor 0.44 kg, II: motor 0.88 kg (default I)",
    )
    r.add_argument("--json", action="store_true", help="print the result as JSON")
    r.add_argument("--plot", metavar="FILE.png", help="write summed torque vs time, a panel per test")
    r.set_defaults(func=_cmd_redundancy)

    b = sub.add_parser(
        "balance",
        help="counter mass of a statically balanced vertical multi-cell robot",
        description="Counter mass Mc = 2 m n (n+2) and the balanced inertia coefficients.",
        epilog="example:\n  sepa study balance --cells 3",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    b.add_argument("--cells", type=int, required=True, metavar="C", help="number of cells (n = C − 1 junctions)")
    b.add_argument("--mass", type=float, metavar="KG", help="link mass m, kg (default: the rig's 0.1467)")
    b.add_argument("--half-length", type=float, metavar="M", help="link half-length L, m (default: the rig's)")
    b.add_argument("--json", action="store_true", help="print the result as JSON")
    b.set_defaults(func=_cmd_balance)

    w = sub.add_parser(
        "workspace",
        help="reachable region and inertia growth vs number of cells",
        description="Reach 4L(n+1)|cos((θ2−θ1)/2)| on the branch 0 < θ2 − θ1 < π and inertia vs cells.",
        epilog="examples:\n  sepa study workspace --cells 2\n"
        "  sepa study workspace --cells 3 --singularity-margin 0.26 --plot workspace.png",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    w.add_argument("--cells", type=int, required=True, metavar="C", help="number of cells (n = C − 1 junctions)")
    w.add_argument("--half-length", type=float, metavar="M", help="link half-length L, m (default: the rig's)")
    w.add_argument("--mass", type=float, metavar="KG", help="link mass m for inertia in kg·m² (default: the rig's)")
    w.add_argument(
        "--singularity-margin",
        type=float,
        metavar="S",
        help="smallest allowed |sin(θ2 − θ1)|, 0 ≤ S < 1 (default 0: whole open disc)",
    )
    w.add_argument("--json", action="store_true", help="print the result as JSON")
    w.add_argument("--plot", metavar="FILE.png", help="draw the reachable region for several cell counts")
    w.set_defaults(func=_cmd_workspace)

    add_experiments_parser(sub)
