"""`sepa model torque` and `sepa model kinematics`: the robot model library as a calculator.

Both commands build the robot from the same options through ``RobotParams`` (so a value is
validated in exactly one place, the same place the configuration file is validated) and print
either a labelled text form with units or, with ``--json``, exactly one JSON object:

    torque      {"tau": [t1, t2], "M": [[..], [..]], "V": [..], "G": [..], "F": [..]}
                + "motor_torques": {"A": .., "B": .., "C": ..}  (sepa-redundant, sepa-serial)
    kinematics  {"tip": [x, y], "jacobian": [[..], [..]], "singularity_measure": s}   (--q)
                {"q": [q1, q2], "tip": [x, y], "singularity_measure": s}            (--tip)

Units: rad, rad/s, rad/s², N·m, kg·m², m, m/rad.  Bad input exits with status 2 and a message
naming the option (argparse errors, or ``UsageError`` mapped by sepa.cli); a well-formed question
the model refuses (torques at a singularity, a tip outside the workspace) exits with status 1.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any, Sequence

from sepa.cli._args import integer as _integer
from sepa.cli._args import number as _number
from sepa.cli._args import number_pair as _number_pair
from sepa.errors import SepaError, UsageError

#: The verb this module adds, and its line in `sepa --help` (also shown before it is registered).
VERB = "model"
HELP = "robot model calculator: joint torques, kinematics"


if TYPE_CHECKING:
    from pydantic import ValidationError

    from sepa.robots import RobotModel, RobotParams

#: ``sepa.robots.ROBOT_KINDS``, spelled out so that parsing does not import the model library
#: (numpy); tests/test_cli_imports.py holds the two equal.
ROBOT_KINDS = ("multicell", "sepa-normal", "sepa-redundant", "sepa-serial", "rig")

#: The command-line spelling of each RobotParams field.
OPTION_FOR_FIELD = {
    "kind": "--robot",
    "cells": "--cells",
    "orientation": "--orientation",
    "balanced": "--balanced",
    "mass_kg": "--mass",
    "half_length_m": "--half-length",
    "payload_kg": "--payload",
    "motor_mass_kg": "--motor-mass",
}

_NEGATIVE_NUMBERS_EPILOG = """\
Negative numbers: write the value after '=', e.g. --q=-0.5,1.2 (argparse reads
'--q -0.5,1.2' as two options).  Angles are measured from the x axis, counter-clockwise.
"""

_ROBOTS_HELP = """\
robots and their default parameters:
  multicell       n+1 cells of the lazy-tongs manipulator (docs/domain/robots.md#multi-cell-manipulator); defaults: one cell
                  (--cells 1), the rig's link mass 0.1467 kg and half-length sqrt(3J/m)
                  = 0.0904 m, horizontal plane (vertical when --balanced)
  sepa-normal     SEPA, motors A and B; motor C removed by default (--motor-mass 0), as in
                  the payload study; m = 0.25 kg, L = 0.125 m
  sepa-redundant  SEPA, motors A, B and C (minimum-norm split); m = 0.25 kg, L = 0.125 m,
                  motor C mass 0.44 kg
  sepa-serial     SEPA in serial mode, coordinates (theta1, theta3); same defaults as
                  sepa-redundant
  rig             the two-cell experimental rig's fixed refined model with friction
                  (docs/domain/robots.md#two-cell-rig); no physical option may be given
"""


class _ModelParser(argparse.ArgumentParser):
    """argparse with a hint where a negative value was read as an option."""

    def error(self, message: str):  # type: ignore[override]
        if message.endswith("expected one argument"):
            message += " (a negative value goes after '=', e.g. --q=-0.5,1.2)"
        super().error(message)


# --- parser -----------------------------------------------------------------------------------


def _add_robot_options(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("robot (the physical options are refused for --robot rig: fixed coefficients)")
    g.add_argument("--robot", required=True, choices=ROBOT_KINDS, help="robot variant (see below)")
    g.add_argument(
        "--cells", type=_integer, metavar="C", help="multicell: number of cells C >= 1 (junctions n = C - 1); default 1"
    )
    g.add_argument(
        "--orientation",
        choices=("horizontal", "vertical"),
        help="multicell: plane of motion; default horizontal, vertical when --balanced",
    )
    g.add_argument(
        "--balanced",
        action="store_true",
        default=None,
        help="multicell only: statically balanced by a counter-cell and mass Mc = 2 m n (n+2)",
    )
    g.add_argument(
        "--mass", type=_number, metavar="KG", help="link mass m, kg (default 0.25 for sepa-*, 0.1467 for multicell)"
    )
    g.add_argument(
        "--half-length",
        type=_number,
        metavar="M",
        help="link half-length L, m; links are 2L long (default 0.125 for sepa-*, 0.0904 for multicell)",
    )
    g.add_argument("--payload", type=_number, metavar="KG", help="point payload at the tip, kg (default 0)")
    g.add_argument(
        "--motor-mass",
        type=_number,
        metavar="KG",
        help="sepa-*: mass m_m of motor C at joint C, kg (default 0.44; 0 for sepa-normal, "
        "motor C removed as in the payload study)",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add `sepa model torque` and `sepa model kinematics`."""
    fmt = argparse.RawDescriptionHelpFormatter
    model = subparsers.add_parser(
        VERB,
        formatter_class=fmt,
        help=HELP,
        description="Evaluate a robot model (docs/domain/robots.md): inverse dynamics or kinematics.",
        epilog=_NEGATIVE_NUMBERS_EPILOG,
    )
    actions = model.add_subparsers(dest="model_command", metavar="ACTION", parser_class=_ModelParser)

    def usage(_args: argparse.Namespace) -> int:
        model.print_help(sys.stderr)
        return 2

    model.set_defaults(func=usage)

    torque = actions.add_parser(
        "torque",
        formatter_class=fmt,
        help="generalised torques tau = M(q) qdd + V(q, qd) + G(q) + F(qd)",
        description="Inverse dynamics: tau = M(q) qdd + V(q, qd) + G(q) + F(qd), N*m, for the robot's two\n"
        "coordinates (for sepa-serial the second coordinate is theta3), with the motor torques\n"
        "(A, B, C) for sepa-redundant (minimum-norm split) and sepa-serial (tauA = tauB).\n\nexample:\n"
        "  sepa model torque --robot sepa-redundant --q=-0.5,1.2 --qd=0.3,-1 --qdd=2,0 --json",
        epilog=_ROBOTS_HELP + "\n" + _NEGATIVE_NUMBERS_EPILOG,
    )
    _add_robot_options(torque)
    s = torque.add_argument_group("state")
    s.add_argument(
        "--q",
        type=_number_pair,
        required=True,
        metavar="A,B",
        help="joint angles (theta1, theta2), rad; sepa-serial: (theta1, theta3)",
    )
    s.add_argument("--qd", type=_number_pair, required=True, metavar="A,B", help="joint rates, rad/s")
    s.add_argument("--qdd", type=_number_pair, required=True, metavar="A,B", help="joint accelerations, rad/s^2")
    torque.set_defaults(func=run_torque)

    kin = actions.add_parser(
        "kinematics",
        formatter_class=fmt,
        help="tip position, Jacobian, singularity measure; or inverse kinematics",
        description="Forward kinematics from --q (tip, Jacobian dP/dq, singularity measure |sin(q2 - q1)|),\n"
        "or inverse kinematics from --tip on the assembly branch --branch (+: q2 - q1 > 0,\n"
        "-: q2 - q1 < 0).\n\n"
        "examples:\n  sepa model kinematics --robot rig --q=-0.5,1.2\n"
        "  sepa model kinematics --robot sepa-normal --tip=0.1,-0.3 --branch +",
        epilog=_ROBOTS_HELP + "\n" + _NEGATIVE_NUMBERS_EPILOG,
    )
    _add_robot_options(kin)
    s = kin.add_argument_group("configuration (one of --q or --tip)")
    which = s.add_mutually_exclusive_group(required=True)
    which.add_argument(
        "--q",
        type=_number_pair,
        metavar="A,B",
        help="joint angles (theta1, theta2), rad; sepa-serial: (theta1, theta3)",
    )
    which.add_argument("--tip", type=_number_pair, metavar="X,Y", help="tip position, m (inverse kinematics)")
    s.add_argument(
        "--branch",
        choices=("+", "-"),
        help="with --tip: assembly branch, + gives q2 - q1 > 0 (the rig's branch), - gives q2 - q1 < 0",
    )
    kin.set_defaults(func=run_kinematics)


# --- building the robot ---------------------------------------------------------------------


def robot_params_from_args(args: argparse.Namespace) -> RobotParams:
    """RobotParams from the parsed options; a refusal is a UsageError naming the option."""
    from pydantic import ValidationError

    from sepa.robots import RobotParams

    given = {
        "cells": args.cells,
        "orientation": args.orientation,
        "balanced": args.balanced,
        "mass_kg": args.mass,
        "half_length_m": args.half_length,
        "payload_kg": args.payload,
        "motor_mass_kg": args.motor_mass,
    }
    try:
        return RobotParams(kind=args.robot, **{k: v for k, v in given.items() if v is not None})
    except ValidationError as exc:
        raise UsageError(_describe_validation_error(exc, args.robot)) from None


def _describe_validation_error(exc: ValidationError, kind: str) -> str:
    messages = []
    for err in exc.errors(include_url=False):
        if err["type"] == "not_applicable":
            option = OPTION_FOR_FIELD.get(err["ctx"]["field"], err["ctx"]["field"])
            messages.append(f"{option} cannot be used with --robot {kind}: {err['ctx']['why']}")
            continue
        field = str(err["loc"][0]) if err["loc"] else ""
        option = OPTION_FOR_FIELD.get(field, field or "--robot")
        text = err["msg"]
        if text.startswith("Input should be "):
            text = "must be " + text.removeprefix("Input should be ")
        messages.append(f"{option}: {text}, got {err['input']!r}")
    return "; ".join(messages)


def _parameter_summary(params: RobotParams, model: RobotModel) -> str:
    from sepa import robots

    if params.kind == "rig":
        j = robots.RIG_J_KGM2
        return (
            f"fixed refined model: J = {j:g} kg*m^2, M11 = M22 = {model.a11 / j:g} J, "
            f"coupling {model.a12 / j:g} J; Coulomb friction {model.coulomb_nm[0]:g}, "
            f"{model.coulomb_nm[1]:g} N*m; viscous {model.viscous_nms[0]:g}, {model.viscous_nms[1]:g} N*m*s/rad; "
            f"half-length L = {model.half_length_m:.4g} m"
        )
    p = params.resolved()
    common = f"link mass m = {p.mass_kg:g} kg, half-length L = {p.half_length_m:g} m, payload {p.payload_kg:g} kg"
    if p.kind == "multicell":
        n = p.cells - 1  # type: ignore[operator]
        extra = f"{p.cells} cell(s) (n = {n} junctions), {p.orientation}"
        if p.balanced:
            extra += f", statically balanced (Mc = {robots.balancing_mass_kg(n, p.mass_kg):g} kg)"  # type: ignore[arg-type]
        return f"{extra}; {common}"
    return f"{common}, motor C mass m_m = {p.motor_mass_kg:g} kg"


def _build(args: argparse.Namespace) -> tuple[RobotParams, RobotModel]:
    from sepa.robots import ModelError

    params = robot_params_from_args(args)
    try:
        return params, params.build()
    except ModelError as exc:  # RobotParams already checks every field; this is a safety net
        raise UsageError(str(exc)) from None


# --- formatting -----------------------------------------------------------------------------


def _fmt(x: float) -> str:
    return f"{x + 0.0:.6g}"  # + 0.0 turns -0.0 into 0.0


def _vec(v: Sequence[float]) -> str:
    return "[" + ", ".join(_fmt(x) for x in v) + "]"


def _mat(m: Any) -> str:
    return "[" + ", ".join(_vec(row) for row in m) + "]"


def _floats(v: Any) -> list:
    """Plain floats for JSON (-0.0 printed as 0.0)."""
    if getattr(v, "ndim", 1) == 2:
        return [[float(x) + 0.0 for x in row] for row in v]
    return [float(x) + 0.0 for x in v]


def _header(params: RobotParams, model: RobotModel) -> list[str]:
    return [
        f"robot            {params.kind}: {model.description}",
        f"parameters       {_parameter_summary(params, model)}",
        f"coordinates      {model.coordinates[0]}, {model.coordinates[1]}",
    ]


# --- commands -------------------------------------------------------------------------------

#: |sin(q2 − q1)| below which a configuration is at its singularity to rounding (a few ulps of
#: the angles): no torque answer is given there.
SINGULAR_MEASURE = 1e-9


def _refuse_singular(model: RobotModel, q: Sequence[float]) -> None:
    """SepaError (exit 1, refused) when ``q`` is at the singularity of the model's coordinates: the
    mechanism's tip force there is undefined, so printed torques would be a number with no meaning."""
    s = model.singularity_measure(q)
    if s < SINGULAR_MEASURE:
        q1, q2 = model.coordinates
        raise SepaError(
            f"refused: --q={_fmt(q[0])},{_fmt(q[1])} is at the singularity {q2} − {q1} = kπ "
            f"(|sin({q2} − {q1})| = {_fmt(s)}): the mechanism cannot be driven there and its "
            f"torques are not defined; move {q2} away from {q1} (e.g. --q={_fmt(q[0])},{_fmt(q[1] + 0.5)})"
        )


def run_torque(args: argparse.Namespace) -> int:
    """`sepa model torque`: τ = M q̈ + V + G + F at the given state."""
    params, model = _build(args)
    q, qd, qdd = args.q, args.qd, args.qdd
    _refuse_singular(model, q)
    M = model.mass_matrix(q)
    V, G, F = model.coriolis(q, qd), model.gravity(q), model.friction(qd)
    tau = model.inverse_dynamics(q, qd, qdd)
    motor = None
    if model.distribution in ("redundant", "serial"):
        motor = dict(zip(model.motors, (float(x) + 0.0 for x in model.motor_torques(tau))))
    if args.json:
        out: dict[str, Any] = {"tau": _floats(tau), "M": _floats(M), "V": _floats(V), "G": _floats(G), "F": _floats(F)}
        if motor is not None:
            out["motor_torques"] = motor
        print(json.dumps(out))
        return 0
    lines = _header(params, model) + [
        f"q                {_vec(q)} rad",
        f"qd               {_vec(qd)} rad/s",
        f"qdd              {_vec(qdd)} rad/s^2",
        f"tau              {_vec(tau)} N*m  (generalised torque = M qdd + V + G + F)",
        f"M  inertia       {_mat(M)} kg*m^2",
        f"V  Coriolis      {_vec(V)} N*m",
        f"G  gravity       {_vec(G)} N*m",
        f"F  friction      {_vec(F)} N*m",
    ]
    if motor is not None:
        split = "minimum-norm split" if model.distribution == "redundant" else "serial split, tauA = tauB"
        lines.append("motor torques    " + ", ".join(f"{k} {_fmt(v)} N*m" for k, v in motor.items()) + f"  ({split})")
    print("\n".join(lines))
    return 0


def run_kinematics(args: argparse.Namespace) -> int:
    """`sepa model kinematics`: forward (--q) or inverse (--tip, --branch) kinematics."""
    if args.tip is not None and args.branch is None:
        raise UsageError("--tip needs --branch + or - (the assembly branch: + gives q2 - q1 > 0)")
    if args.q is not None and args.branch is not None:
        raise UsageError("--branch applies only with --tip (a --q configuration fixes its own branch)")
    params, model = _build(args)
    q1, q2 = model.coordinates
    if args.q is not None:
        q = args.q
        tip, jac, sing = model.tip_position(q), model.jacobian(q), model.singularity_measure(q)
        if args.json:
            print(json.dumps({"tip": _floats(tip), "jacobian": _floats(jac), "singularity_measure": float(sing)}))
            return 0
        lines = _header(params, model) + [
            f"q                {_vec(q)} rad",
            f"tip              x = {_fmt(tip[0])} m, y = {_fmt(tip[1])} m  (reach {_fmt(model.max_reach_m())} m)",
            f"jacobian dP/dq   {_mat(jac)} m/rad",
            f"singularity      |sin({q2} - {q1})| = {_fmt(sing)}  (1 farthest from, 0 at a singularity)",
        ]
        print("\n".join(lines))
        return 0
    from sepa.robots import ModelError

    try:
        q = model.inverse_kinematics(args.tip, args.branch)
    except ModelError as exc:  # well-formed but unreachable: a refusal (1), not bad usage (2)
        raise SepaError(f"refused: --tip: {exc}") from None
    tip, sing = model.tip_position(q), model.singularity_measure(q)
    if args.json:
        print(json.dumps({"q": _floats(q), "tip": _floats(tip), "singularity_measure": float(sing)}))
        return 0
    lines = _header(params, model) + [
        f"tip (asked)      x = {_fmt(args.tip[0])} m, y = {_fmt(args.tip[1])} m, branch {args.branch}",
        f"q                {q1} = {_fmt(q[0])} rad, {q2} = {_fmt(q[1])} rad",
        f"tip (reached)    x = {_fmt(tip[0])} m, y = {_fmt(tip[1])} m",
        f"singularity      |sin({q2} - {q1})| = {_fmt(sing)}  (1 farthest from, 0 at a singularity)",
    ]
    print("\n".join(lines))
    return 0
