"""`sepa model torque` / `sepa model kinematics`: numbers cross-checked against the source's
equations (written out here, not taken from sepa.robots), and bad input refused with exit 2
and a message naming the argument."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sepa.cli import main

G = 9.81
# design-study SEPA parameters (docs/domain/robots.md#sepa-robot) and the rig's (docs/domain/robots.md#two-cell-rig)
SEPA_M, SEPA_L, SEPA_MM = 0.25, 0.125, 0.44
RIG_J, RIG_M = 4e-4, 0.1467
RIG_L = math.sqrt(3 * RIG_J / RIG_M)


# --- the source's equations ------------------------------------------------------------------------


def spec_sepa_parallel(m, L, mm, ml, q, qd, qdd):
    J = m * L * L / 3
    xi1 = 10 * J + 2 * ml * L**2
    xi2 = xi1 + 2 * mm * L**2
    xi3 = 12 * J + 4 * ml * L**2
    c, s = math.cos(q[1] - q[0]), math.sin(q[1] - q[0])
    M = [[2 * xi1, xi3 * c], [xi3 * c, 2 * xi2]]
    V = [-xi3 * s * qd[1] ** 2, xi3 * s * qd[0] ** 2]
    return M, V


def spec_sepa_serial(m, L, mm, ml, q, qd, qdd):
    J = m * L * L / 3
    l1 = 16 * J + 2 * (ml + mm) * L**2
    l2 = 4 * J + 2 * ml * L**2
    l3 = 12 * J + 4 * ml * L**2
    c, s = math.cos(q[1] - q[0]), math.sin(q[1] - q[0])
    M = [[2 * l1, l3 * c], [l3 * c, 2 * l2]]
    V = [-l3 * s * qd[1] ** 2, l3 * s * qd[0] ** 2]
    return M, V


def spec_multicell(n, m, L, q, qd, balanced=False):
    J = m * L * L / 3
    if balanced:
        xi, psi = 8 * n**3 + 36 * n**2 + 50 * n + 20, 16 * n**3 + 72 * n**2 + 92 * n + 24
    else:
        xi, psi = 8 * n**3 + 24 * n**2 + 26 * n + 10, 16 * n**3 + 48 * n**2 + 44 * n + 12
    c, s = math.cos(q[1] - q[0]), math.sin(q[1] - q[0])
    M = [[J * 2 * xi, J * psi * c], [J * psi * c, J * 2 * xi]]
    V = [-J * psi * s * qd[1] ** 2, J * psi * s * qd[0] ** 2]
    return M, V


def spec_multicell_gravity(n, m, L, q):
    phig = 4 * n**2 + 8 * n + 4
    return [m * G * L * phig * math.cos(q[0]), m * G * L * phig * math.cos(q[1])]


def spec_rig(q, qd):
    c, s = math.cos(q[1] - q[0]), math.sin(q[1] - q[0])
    M = [[RIG_J * 162, RIG_J * 142 * c], [RIG_J * 142 * c, RIG_J * 162]]
    V = [-RIG_J * 142 * s * qd[1] ** 2, RIG_J * 142 * s * qd[0] ** 2]
    sg = [0.0 if x == 0 else math.copysign(1.0, x) for x in qd]
    F = [0.09 * sg[0] + 0.01 * qd[0], 0.10 * sg[1] + 0.01 * qd[1]]
    return M, V, F


def tau_of(M, V, G_, F, qdd):
    return np.asarray(M) @ np.asarray(qdd) + np.asarray(V) + np.asarray(G_) + np.asarray(F)


# --- helpers -------------------------------------------------------------------------------------


def csv(v):
    return ",".join(repr(float(x)) for x in v)


def run(capsys, argv):
    """(exit code, stdout, stderr) of `sepa argv`, argparse exits included."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def torque_json(capsys, robot_args, q, qd, qdd):
    code, out, err = run(
        capsys, ["model", "torque", *robot_args, f"--q={csv(q)}", f"--qd={csv(qd)}", f"--qdd={csv(qdd)}", "--json"]
    )
    assert code == 0, err
    return json.loads(out)  # exactly one JSON object: json.loads refuses trailing data


def states(count, seed):
    g = np.random.default_rng(seed)
    for _ in range(count):
        yield g.uniform(-3, 3, 2), g.uniform(-4, 4, 2), g.uniform(-20, 20, 2)


def assert_torque_output(data, M, V, G_, F, qdd, keys=("tau", "M", "V", "G", "F")):
    assert set(data) == set(keys)
    np.testing.assert_allclose(data["M"], M, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(data["V"], V, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(data["G"], G_, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(data["F"], F, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(data["tau"], tau_of(M, V, G_, F, qdd), rtol=1e-12, atol=1e-14)


# --- torque ---------------------------------------------------------------------------------------


def test_torque_sepa_redundant_defaults_and_minimum_norm_split(capsys):
    for q, qd, qdd in states(5, seed=1):
        data = torque_json(capsys, ["--robot", "sepa-redundant"], q, qd, qdd)
        M, V = spec_sepa_parallel(SEPA_M, SEPA_L, SEPA_MM, 0.0, q, qd, qdd)
        assert_torque_output(data, M, V, [0, 0], [0, 0], qdd, keys=("tau", "M", "V", "G", "F", "motor_torques"))
        t1, t2 = data["tau"]
        mt = data["motor_torques"]
        assert set(mt) == {"A", "B", "C"}
        assert mt["A"] == pytest.approx((2 * t1 + t2) / 3, rel=1e-12, abs=1e-15)
        assert mt["B"] == pytest.approx((t1 + 2 * t2) / 3, rel=1e-12, abs=1e-15)
        assert mt["C"] == pytest.approx((t1 - t2) / 3, rel=1e-12, abs=1e-15)
        # τ1 = τA + τC, τ2 = τB − τC
        assert mt["A"] + mt["C"] == pytest.approx(t1, abs=1e-14)
        assert mt["B"] - mt["C"] == pytest.approx(t2, abs=1e-14)


def test_torque_sepa_normal_defaults_to_motor_c_removed(capsys):
    q, qd, qdd = (-0.5, 1.2), (0.3, -1.0), (2.0, 0.5)
    data = torque_json(capsys, ["--robot", "sepa-normal"], q, qd, qdd)
    M, V = spec_sepa_parallel(SEPA_M, SEPA_L, 0.0, 0.0, q, qd, qdd)
    assert_torque_output(data, M, V, [0, 0], [0, 0], qdd)  # no motor_torques key for direct drive
    assert data["M"][0][0] == pytest.approx(data["M"][1][1])
    # motor C idle but riding on the arm, with a payload
    data = torque_json(capsys, ["--robot", "sepa-normal", "--motor-mass", "0.44", "--payload", "0.8"], q, qd, qdd)
    M, V = spec_sepa_parallel(SEPA_M, SEPA_L, 0.44, 0.8, q, qd, qdd)
    assert_torque_output(data, M, V, [0, 0], [0, 0], qdd)


def test_torque_sepa_serial_with_payload_and_split(capsys):
    args = [
        "--robot",
        "sepa-serial",
        "--mass",
        "0.3",
        "--half-length",
        "0.15",
        "--payload",
        "0.5",
        "--motor-mass",
        "0.6",
    ]
    for q, qd, qdd in states(5, seed=2):
        data = torque_json(capsys, args, q, qd, qdd)
        M, V = spec_sepa_serial(0.3, 0.15, 0.6, 0.5, q, qd, qdd)
        assert_torque_output(data, M, V, [0, 0], [0, 0], qdd, keys=("tau", "M", "V", "G", "F", "motor_torques"))
        t1, t3 = data["tau"]
        mt = data["motor_torques"]
        assert mt["A"] == pytest.approx((t1 + t3) / 2) and mt["B"] == pytest.approx((t1 + t3) / 2)
        assert mt["C"] == pytest.approx(t3)
        assert mt["A"] + mt["B"] - mt["C"] == pytest.approx(t1)


def test_torque_multicell_default_is_one_cell_of_rig_links(capsys):
    q, qd, qdd = (0.2, 1.7), (1.0, -2.0), (3.0, 4.0)
    data = torque_json(capsys, ["--robot", "multicell"], q, qd, qdd)
    M, V = spec_multicell(0, RIG_M, RIG_L, q, qd)
    assert_torque_output(data, M, V, [0, 0], [0, 0], qdd)
    assert data["M"][0][0] == pytest.approx(20 * RIG_J, rel=1e-12)  # 2ξ = 20 at n = 0, J = 4e-4


@pytest.mark.parametrize("cells", [1, 2, 4])
def test_torque_multicell_vertical(capsys, cells):
    n = cells - 1
    args = [
        "--robot",
        "multicell",
        "--cells",
        str(cells),
        "--orientation",
        "vertical",
        "--mass",
        "0.2",
        "--half-length",
        "0.1",
    ]
    for q, qd, qdd in states(3, seed=cells):
        data = torque_json(capsys, args, q, qd, qdd)
        M, V = spec_multicell(n, 0.2, 0.1, q, qd)
        assert_torque_output(data, M, V, spec_multicell_gravity(n, 0.2, 0.1, q), [0, 0], qdd)


def test_torque_multicell_balanced(capsys):
    n = 2
    args = ["--robot", "multicell", "--cells", "3", "--balanced", "--mass", "0.2", "--half-length", "0.1"]
    q, qd, qdd = (0.4, 2.0), (-1.0, 0.5), (1.0, -1.0)
    data = torque_json(capsys, args, q, qd, qdd)
    M, V = spec_multicell(n, 0.2, 0.1, q, qd, balanced=True)
    assert_torque_output(data, M, V, [0, 0], [0, 0], qdd)  # vertical by default, gravity cancelled


def test_torque_rig_fixed_model_with_friction(capsys):
    for q, qd, qdd in states(5, seed=3):
        data = torque_json(capsys, ["--robot", "rig"], q, qd, qdd)
        M, V, F = spec_rig(q, qd)
        assert_torque_output(data, M, V, [0, 0], F, qdd)
    data = torque_json(capsys, ["--robot", "rig"], (0.3, 1.5), (0.0, 0.0), (0.0, 0.0))
    assert data["F"] == [0.0, 0.0]  # friction at zero speed is zero
    assert data["tau"] == [0.0, 0.0]


def test_negative_values_after_equals(capsys):
    data = torque_json(capsys, ["--robot", "sepa-normal"], (-0.5, -1.2), (-1.0, -2.0), (-3.0, -4.0))
    M, V = spec_sepa_parallel(SEPA_M, SEPA_L, 0.0, 0.0, (-0.5, -1.2), (-1.0, -2.0), (-3.0, -4.0))
    np.testing.assert_allclose(data["tau"], tau_of(M, V, [0, 0], [0, 0], (-3.0, -4.0)), rtol=1e-12)


def test_torque_text_form_is_labelled_with_units(capsys):
    code, out, err = run(
        capsys, ["model", "torque", "--robot", "sepa-redundant", "--q=-0.5,1.2", "--qd=0.3,-1", "--qdd=2,0"]
    )
    assert code == 0, err
    for label in (
        "sepa-redundant",
        "tau",
        "N*m",
        "kg*m^2",
        "rad/s",
        "Coriolis",
        "gravity",
        "friction",
        "motor torques",
        "A ",
        "B ",
        "C ",
        "m = 0.25 kg",
        "L = 0.125 m",
        "m_m = 0.44 kg",
    ):
        assert label in out
    M, V = spec_sepa_parallel(SEPA_M, SEPA_L, SEPA_MM, 0.0, (-0.5, 1.2), (0.3, -1), (2, 0))
    t1 = tau_of(M, V, [0, 0], [0, 0], (2, 0))[0]
    assert f"{t1:.6g}" in out
    code, out, _ = run(capsys, ["model", "torque", "--robot", "sepa-serial", "--q=0,1", "--qd=0,0", "--qdd=0,0"])
    assert code == 0 and "theta3" in out


# --- kinematics -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "robot_args, leg",
    [
        (["--robot", "rig"], 4 * RIG_L),
        (["--robot", "multicell", "--cells", "3", "--half-length", "0.1"], 2 * 0.1 * 3),
        (["--robot", "sepa-serial"], 2 * SEPA_L),
    ],
)
def test_kinematics_forward(capsys, robot_args, leg):
    for q, _, _ in states(4, seed=4):
        code, out, err = run(capsys, ["model", "kinematics", *robot_args, f"--q={csv(q)}", "--json"])
        assert code == 0, err
        data = json.loads(out)
        assert set(data) == {"tip", "jacobian", "singularity_measure"}
        tip = [leg * (math.cos(q[0]) + math.cos(q[1])), leg * (math.sin(q[0]) + math.sin(q[1]))]
        jac = [[-leg * math.sin(q[0]), -leg * math.sin(q[1])], [leg * math.cos(q[0]), leg * math.cos(q[1])]]
        np.testing.assert_allclose(data["tip"], tip, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(data["jacobian"], jac, rtol=1e-12, atol=1e-15)
        assert data["singularity_measure"] == pytest.approx(abs(math.sin(q[1] - q[0])), abs=1e-15)


@pytest.mark.parametrize("branch, sign", [("+", 1), ("-", -1)])
def test_kinematics_inverse_both_branches(capsys, branch, sign):
    leg = 2 * SEPA_L
    for tip in ((0.1, -0.3), (-0.35, 0.2), (0.0, 0.45)):
        code, out, err = run(
            capsys, ["model", "kinematics", "--robot", "sepa-normal", f"--tip={csv(tip)}", "--branch", branch, "--json"]
        )
        assert code == 0, err
        data = json.loads(out)
        assert set(data) == {"q", "tip", "singularity_measure"}
        q = data["q"]
        fk = [leg * (math.cos(q[0]) + math.cos(q[1])), leg * (math.sin(q[0]) + math.sin(q[1]))]
        np.testing.assert_allclose(fk, tip, atol=1e-12)
        np.testing.assert_allclose(data["tip"], tip, atol=1e-12)
        assert sign * (q[1] - q[0]) > 0
        r = math.hypot(*tip)
        assert abs(q[1] - q[0]) == pytest.approx(2 * math.acos(r / (2 * leg)), abs=1e-12)
        assert data["singularity_measure"] == pytest.approx(abs(math.sin(q[1] - q[0])))


def test_kinematics_text_form(capsys):
    code, out, err = run(capsys, ["model", "kinematics", "--robot", "rig", "--q=-0.5,1.2"])
    assert code == 0, err
    for label in ("tip", " m", "jacobian", "m/rad", "singularity", "rad"):
        assert label in out
    code, out, err = run(capsys, ["model", "kinematics", "--robot", "rig", "--tip=0.2,0.3", "--branch", "+"])
    assert code == 0, err
    assert "theta1 =" in out and "theta2 =" in out and "branch +" in out


# --- bad input ------------------------------------------------------------------------------------

TORQUE_STATE = ["--q=0.1,1.0", "--qd=0,0", "--qdd=0,0"]


@pytest.mark.parametrize(
    "argv, fragments",
    [
        (["model", "torque", "--robot", "scara", *TORQUE_STATE], ["--robot", "scara"]),
        (
            ["model", "torque", "--robot", "sepa-normal", "--mass=-0.2", *TORQUE_STATE],
            ["--mass", "greater than or equal to 0.001"],
        ),
        (["model", "torque", "--robot", "sepa-normal", "--half-length", "0", *TORQUE_STATE], ["--half-length"]),
        (["model", "torque", "--robot", "sepa-serial", "--payload=-1", *TORQUE_STATE], ["--payload"]),
        (["model", "torque", "--robot", "rig", "--q=abc,1", "--qd=0,0", "--qdd=0,0"], ["--q: 'abc' is not a number"]),
        (["model", "torque", "--robot", "rig", "--q=0.1,1", "--qd=1,x", "--qdd=0,0"], ["--qd: 'x' is not a number"]),
        (["model", "torque", "--robot", "rig", "--q=0.1,1,2", "--qd=0,0", "--qdd=0,0"], ["--q", "2", "got 3"]),
        (["model", "torque", "--robot", "rig", "--q=0.1", "--qd=0,0", "--qdd=0,0"], ["--q", "got 1"]),
        (["model", "torque", "--robot", "rig", "--q=nan,1", "--qd=0,0", "--qdd=0,0"], ["--q", "finite"]),
        (["model", "torque", "--robot", "rig", "--q", "-0.5,1", "--qd=0,0", "--qdd=0,0"], ["--q", "--q=-0.5,1.2"]),
        (["model", "torque", "--robot", "rig", "--qd=0,0", "--qdd=0,0"], ["--q"]),
        (
            ["model", "torque", "--robot", "rig", "--mass", "0.2", *TORQUE_STATE],
            ["--mass", "rig", "fixed coefficients"],
        ),
        (["model", "torque", "--robot", "rig", "--payload", "0.2", *TORQUE_STATE], ["--payload", "rig"]),
        (["model", "torque", "--robot", "rig", "--cells", "2", *TORQUE_STATE], ["--cells", "rig"]),
        (
            ["model", "torque", "--robot", "sepa-redundant", "--balanced", *TORQUE_STATE],
            ["--balanced", "sepa-redundant"],
        ),
        (["model", "torque", "--robot", "sepa-serial", "--cells", "2", *TORQUE_STATE], ["--cells", "sepa-serial"]),
        (["model", "torque", "--robot", "sepa-normal", "--orientation", "vertical", *TORQUE_STATE], ["--orientation"]),
        (
            ["model", "torque", "--robot", "multicell", "--motor-mass", "0.4", *TORQUE_STATE],
            ["--motor-mass", "multicell"],
        ),
        (["model", "torque", "--robot", "multicell", "--cells", "0", *TORQUE_STATE], ["--cells"]),
        (["model", "torque", "--robot", "multicell", "--cells", "two", *TORQUE_STATE], ["--cells", "'two'"]),
        (["model", "kinematics", "--robot", "sepa-normal", "--tip=0.1,0.2"], ["--tip", "--branch"]),
        (["model", "kinematics", "--robot", "sepa-normal", "--q=0.1,0.2", "--branch", "+"], ["--branch"]),
        (["model", "kinematics", "--robot", "sepa-normal", "--q=0.1,0.2", "--tip=0.1,0.2"], ["--q", "--tip"]),
        (["model", "kinematics", "--robot", "sepa-normal"], ["--q", "--tip"]),
        (["model", "kinematics", "--robot", "rig", "--half-length", "0.1", "--q=0,1"], ["--half-length", "rig"]),
    ],
)
def test_bad_input_exits_2_naming_the_argument(capsys, argv, fragments):
    code, out, err = run(capsys, argv)
    assert code == 2
    assert out == ""
    for fragment in fragments:
        assert fragment in err, (fragment, err)


def test_help_shows_how_to_write_negative_values(capsys):
    for action in ("torque", "kinematics"):
        code, out, _ = run(capsys, ["model", action, "--help"])
        assert code == 0
        assert "--q=-0.5,1.2" in out
        assert "sepa-normal" in out and "motor C removed" in out
    code, _, err = run(capsys, ["model"])
    assert code == 2 and "torque" in err and "kinematics" in err


# --- through a real process -----------------------------------------------------------------------

SEPA_SCRIPT = Path(sys.executable).with_name("sepa")


def test_console_script_torque_subprocess():
    assert SEPA_SCRIPT.exists(), f"console script not installed at {SEPA_SCRIPT}"
    q, qd, qdd = (-0.7, 0.9), (1.5, -2.5), (4.0, -3.0)
    proc = subprocess.run(
        [
            str(SEPA_SCRIPT),
            "model",
            "torque",
            "--robot",
            "sepa-serial",
            f"--q={csv(q)}",
            f"--qd={csv(qd)}",
            f"--qdd={csv(qdd)}",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ),
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    M, V = spec_sepa_serial(SEPA_M, SEPA_L, SEPA_MM, 0.0, q, qd, qdd)
    np.testing.assert_allclose(data["tau"], tau_of(M, V, [0, 0], [0, 0], qdd), rtol=1e-12)
    t1, t3 = data["tau"]
    assert data["motor_torques"]["C"] == pytest.approx(t3)
    assert data["motor_torques"]["A"] == pytest.approx((t1 + t3) / 2)


def test_console_script_bad_input_subprocess():
    proc = subprocess.run(
        [str(SEPA_SCRIPT), "model", "torque", "--robot", "rig", "--mass", "1", "--q=0,1", "--qd=0,0", "--qdd=0,0"],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ),
    )
    assert proc.returncode == 2
    assert "--mass" in proc.stderr and proc.stdout == ""
