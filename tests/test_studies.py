"""Design studies (sepa.studies) and the `sepa study` command, checked against independent derivations."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import sepa.cli as sepa_cli
from sepa.robots import GRAVITY_M_S2, RIG_LINK_MASS_KG, multicell, sepa
from sepa.studies import balance, payload, redundancy, workspace

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def sepa_main(monkeypatch):
    """Run `sepa ...` through sepa.cli.main with only the study commands registered (other
    engineers' command modules are built concurrently and must not break these tests).
    Returns (exit code, stdout, stderr); argparse's own usage errors arrive as SystemExit."""

    monkeypatch.setattr(sepa_cli, "COMMAND_MODULES", ["sepa.cli.study"])

    def run(capsys, *argv: str) -> tuple[int, str, str]:
        capsys.readouterr()
        try:
            rc = sepa_cli.main(list(argv))
        except SystemExit as exc:
            rc = exc.code
        out = capsys.readouterr()
        return rc, out.out, out.err

    return run


def assert_png(path) -> None:
    assert path.is_file(), f"{path} was not written"
    assert path.stat().st_size > 1000
    assert path.read_bytes()[:8] == PNG_SIGNATURE


# --- payload study --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def payload_result() -> payload.PayloadStudyResult:
    return payload.run_payload_study()


def test_quintic_meets_its_boundary_conditions_and_derivatives():
    p = payload.PayloadStudyParams()
    q0, qd0, qdd0 = payload.quintic_motion(np.array([0.0, p.duration_s]), p.theta0_rad, p.thetaf_rad, p.duration_s)
    np.testing.assert_allclose(q0[0], p.theta0_rad)
    np.testing.assert_allclose(q0[1], p.thetaf_rad)
    np.testing.assert_allclose(qd0, 0.0, atol=1e-12)
    np.testing.assert_allclose(qdd0, 0.0, atol=1e-12)
    t = np.linspace(0.05, 0.95, 19)
    h = 1e-5
    q, qd, qdd = payload.quintic_motion(t, p.theta0_rad, p.thetaf_rad, p.duration_s)
    qp, qdp, _ = payload.quintic_motion(t + h, p.theta0_rad, p.thetaf_rad, p.duration_s)
    qm, qdm, _ = payload.quintic_motion(t - h, p.theta0_rad, p.thetaf_rad, p.duration_s)
    np.testing.assert_allclose(qd, (qp - qm) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(qdd, (qdp - qdm) / (2 * h), atol=1e-6)


def _direct_peak(mode: str, payload_kg: float, samples: int = 20001) -> float:
    """Peak |motor torque| built here from sepa.robots.sepa directly, without the study's code paths."""
    motor_mass = 0.0 if mode == "normal" else 0.44
    model = sepa(mode, mass_kg=0.25, half_length_m=0.125, motor_mass_kg=motor_mass, payload_kg=payload_kg)
    t = np.linspace(0.0, 1.0, samples)
    q, qd, qdd = payload.quintic_motion(t, (0.1745, 0.7854), (1.5708, 2.8798), 1.0)
    return max(
        float(np.max(np.abs(model.motor_torques(model.inverse_dynamics(q[i], qd[i], qdd[i]))))) for i in range(samples)
    )


@pytest.mark.parametrize("mode", payload.MODES)
def test_reported_payload_is_the_heaviest_whole_gram_within_the_limit(payload_result, mode):
    cap = payload_result.modes[mode]
    limit = payload_result.params.torque_limit_nm
    assert cap.payload_kg is not None and cap.payload_kg > 0
    assert _direct_peak(mode, cap.payload_kg) <= limit
    assert _direct_peak(mode, cap.payload_kg + 0.001) > limit
    # the exact crossing found on the grid sits inside that gram and reaches the limit there
    assert cap.payload_kg <= cap.payload_exact_kg < cap.payload_kg + 0.001
    assert _direct_peak(mode, cap.payload_exact_kg) == pytest.approx(limit, abs=1e-5)


def test_payload_is_stable_under_grid_refinement(payload_result):
    coarse = payload.run_payload_study(payload.PayloadStudyParams(samples=11))  # 0.1 s steps: must be refined
    fine = payload.run_payload_study(payload.PayloadStudyParams(samples=16001))
    for mode in payload.MODES:
        assert coarse.modes[mode].samples > 11
        assert coarse.modes[mode].payload_kg == payload_result.modes[mode].payload_kg == fine.modes[mode].payload_kg
        assert abs(fine.modes[mode].payload_exact_kg - payload_result.modes[mode].payload_exact_kg) < 1e-5


def test_peak_torque_is_affine_per_sample_as_the_closed_form_assumes():
    params = payload.PayloadStudyParams(samples=201)
    for mode in payload.MODES:
        aff = payload.affine_torques(mode, params)
        q, qd, qdd = payload.quintic_motion(aff.t_s, params.theta0_rad, params.thetaf_rad, params.duration_s)
        direct = payload.motor_torque_history(payload.mode_model(mode, params, 2.7), q, qd, qdd)
        np.testing.assert_allclose(aff.base_nm + 2.7 * aff.per_kg_nm, direct, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("mode", payload.MODES)
def test_motor_split_reproduces_the_generalised_torques(mode):
    params = payload.PayloadStudyParams()
    model = payload.mode_model(mode, params, 1.3)
    t = np.linspace(0, 1, 51)
    q, qd, qdd = payload.quintic_motion(t, params.theta0_rad, params.thetaf_rad, params.duration_s)
    motors = payload.motor_torque_history(model, q, qd, qdd)
    assert motors.shape == (51, 2 if mode == "normal" else 3)
    for i in range(len(t)):
        np.testing.assert_allclose(
            model.generalized_torques(motors[i]), model.inverse_dynamics(q[i], qd[i], qdd[i]), atol=1e-12
        )
        if mode == "redundant":  # minimum norm: no component along the null space (−1, 1, 1) of (A+C, B−C)
            assert abs(motors[i] @ np.array([-1.0, 1.0, 1.0])) < 1e-12
        if mode == "serial":  # main motors share equally, C drives the outer link (θ3)
            assert motors[i, 0] == pytest.approx(motors[i, 1])
            assert motors[i, 2] == pytest.approx(model.inverse_dynamics(q[i], qd[i], qdd[i])[1])


def test_source_finding_redundant_and_serial_carry_more_by_a_few_per_cent(payload_result):
    normal = payload_result.modes["normal"].payload_exact_kg
    for mode in ("redundant", "serial"):
        gain = payload_result.gain_over_normal(mode)
        assert payload_result.modes[mode].payload_exact_kg > normal
        assert 0.0 < gain < 0.10, f"{mode} gain {gain:.1%} is not 'a few per cent'"


def test_source_finding_redundant_is_worse_unloaded_because_motor_c_rides_on_the_arm(payload_result):
    normal, red = payload_result.modes["normal"], payload_result.modes["redundant"]
    assert red.unloaded_peak_nm > normal.unloaded_peak_nm
    assert _direct_peak("redundant", 0.0, 4001) > _direct_peak("normal", 0.0, 4001)
    # the split alone is never worse: with a massless motor C the redundant peak is below the normal one
    massless = payload.PayloadStudyParams(motor_mass_kg=0.0)
    assert payload.peak_motor_torque_nm("redundant", massless, 0.0) < payload.peak_motor_torque_nm(
        "normal", massless, 0.0
    )
    # "slightly": the penalty is small against the limit, and the modes' order flips as the payload grows
    assert red.unloaded_peak_nm - normal.unloaded_peak_nm < 0.05 * payload_result.params.torque_limit_nm
    params = payload_result.params
    assert payload.peak_motor_torque_nm("redundant", params, 5.0) < payload.peak_motor_torque_nm("normal", params, 5.0)


def test_capacity_scales_with_the_torque_limit_and_is_none_when_unloaded_motion_exceeds_it():
    low = payload.run_payload_study(payload.PayloadStudyParams(torque_limit_nm=0.5))
    # unloaded peaks: normal ≈ 0.43, redundant ≈ 0.62 N·m
    assert low.modes["redundant"].payload_kg is None
    assert low.modes["normal"].payload_kg is not None and 0 < low.modes["normal"].payload_kg < 0.1
    assert low.to_json_dict()["modes"]["redundant"] is None
    high = payload.run_payload_study(payload.PayloadStudyParams(torque_limit_nm=13.0)).modes["normal"]
    assert _direct_peak("normal", high.payload_kg, 4001) <= 13.0 < _direct_peak("normal", high.payload_kg + 0.001, 4001)


def test_cli_payload_json_shape(sepa_main, capsys, payload_result):
    rc, out, _ = sepa_main(capsys, "study", "payload", "--json")
    assert rc == 0
    doc = json.loads(out)
    assert set(doc) == {"torque_limit_nm", "modes"}
    assert doc["torque_limit_nm"] == 6.5
    assert set(doc["modes"]) == {"normal", "redundant", "serial"}
    for mode, kg in doc["modes"].items():
        assert kg == payload_result.modes[mode].payload_kg
        assert kg == round(kg, 3)


def test_cli_payload_options_change_the_model(sepa_main, capsys):
    rc, out, _ = sepa_main(
        capsys,
        "study",
        "payload",
        "--json",
        "--torque-limit",
        "3",
        "--motor-mass",
        "0",
        "--mass",
        "0.3",
        "--half-length",
        "0.1",
    )
    assert rc == 0
    doc = json.loads(out)
    expected = payload.run_payload_study(
        payload.PayloadStudyParams(torque_limit_nm=3, motor_mass_kg=0, mass_kg=0.3, half_length_m=0.1)
    )
    assert doc["torque_limit_nm"] == 3
    assert doc["modes"] == {m: c.payload_kg for m, c in expected.modes.items()}


def test_cli_payload_text_and_plot(sepa_main, capsys, tmp_path):
    png = tmp_path / "payload.png"
    rc, out, _ = sepa_main(capsys, "study", "payload", "--plot", str(png))
    assert rc == 0
    for mode in payload.MODES:
        assert mode in out
    assert "5.0" in out  # payloads of about five kilograms
    assert_png(png)


# --- redundant-motor placement study -----------------------------------------------------------


def _rod_mass_matrix(p: redundancy.RedundantCellParams, q: np.ndarray) -> np.ndarray:
    """M(θ) from first principles: four uniform rods (mass m, length 2ℓ) and point masses, summed
    as Σ m Jvᵀ Jv + I Jωᵀ Jω. AD, BC pivot at the base (θ1, θ2); DP from D at θ2; CP from C at θ1;
    m_n at D; m_m + m_p at P."""
    ell, m = p.half_length_m, p.mass_kg
    inertia = m * ell**2 / 3.0
    e1 = np.array([-math.sin(q[0]), math.cos(q[0])])  # d/dθ1 of the unit vector at θ1
    e2 = np.array([-math.sin(q[1]), math.cos(q[1])])
    zero = np.zeros(2)
    # (centre-of-mass velocity Jacobian columns, angular velocity Jacobian) per rod
    rods = [
        (np.column_stack([ell * e1, zero]), np.array([1.0, 0.0])),  # AD
        (np.column_stack([zero, ell * e2]), np.array([0.0, 1.0])),  # BC
        (np.column_stack([2 * ell * e1, ell * e2]), np.array([0.0, 1.0])),  # DP, hangs from D
        (np.column_stack([ell * e1, 2 * ell * e2]), np.array([1.0, 0.0])),  # CP, hangs from C
    ]
    mass = np.zeros((2, 2))
    for jv, jw in rods:
        mass += m * jv.T @ jv + inertia * np.outer(jw, jw)
    jd = np.column_stack([2 * ell * e1, zero])
    jp = np.column_stack([2 * ell * e1, 2 * ell * e2])
    mass += p.middle_motor_mass_kg * jd.T @ jd + (p.tip_motor_mass_kg + p.payload_kg) * jp.T @ jp
    return mass


def _tip(ell: float, q: np.ndarray) -> np.ndarray:
    return 2 * ell * np.array([math.cos(q[0]) + math.cos(q[1]), math.sin(q[0]) + math.sin(q[1])])


def _numeric_jacobian(fun, q: np.ndarray, h: float = 1e-6) -> np.ndarray:
    cols = [(fun(q + h * e) - fun(q - h * e)) / (2 * h) for e in np.eye(2)]
    return np.stack(cols, axis=-1)


def test_reduced_equations_match_a_lagrangian_of_the_rods():
    rng = np.random.default_rng(7)
    for _ in range(25):
        p = redundancy.RedundantCellParams(
            mass_kg=rng.uniform(0.1, 1.0),
            half_length_m=rng.uniform(0.03, 0.2),
            middle_motor_mass_kg=rng.uniform(0, 1),
            tip_motor_mass_kg=rng.uniform(0, 1),
            payload_kg=rng.uniform(0, 1),
            tip_force_n=tuple(rng.uniform(-10, 10, 2)),
        )
        q = rng.uniform(-math.pi, math.pi, 2)
        qd = rng.uniform(-3, 3, 2)
        qdd = rng.uniform(-5, 5, 2)
        mass = _rod_mass_matrix(p, q)
        # Coriolis from the Christoffel symbols of the rod mass matrix (numerical derivatives)
        dm = [(_rod_mass_matrix(p, q + 1e-6 * e) - _rod_mass_matrix(p, q - 1e-6 * e)) / 2e-6 for e in np.eye(2)]
        coriolis = np.array(
            [
                sum((dm[k][i, j] - 0.5 * dm[i][j, k]) * qd[j] * qd[k] for j in range(2) for k in range(2))
                for i in range(2)
            ]
        )
        force = _numeric_jacobian(lambda x, p=p: _tip(p.half_length_m, x), q).T @ np.array(p.tip_force_n)
        expected = mass @ qdd + coriolis - force
        np.testing.assert_allclose(redundancy.reduced_equations(p, q, qd, qdd), expected, rtol=1e-6, atol=1e-8)


def test_reduced_equations_without_motor_mass_equal_the_sepa_normal_model():
    rng = np.random.default_rng(3)
    for _ in range(20):
        m, ell, mp, mm = rng.uniform(0.1, 1), rng.uniform(0.03, 0.2), rng.uniform(0, 2), rng.uniform(0, 1)
        q, qd, qdd = rng.uniform(-3, 3, 2), rng.uniform(-3, 3, 2), rng.uniform(-5, 5, 2)
        bare = redundancy.RedundantCellParams(mass_kg=m, half_length_m=ell, payload_kg=mp)
        plain = sepa("normal", mass_kg=m, half_length_m=ell, motor_mass_kg=0.0, payload_kg=mp)
        np.testing.assert_allclose(
            redundancy.reduced_equations(bare, q, qd, qdd), plain.inverse_dynamics(q, qd, qdd), rtol=1e-10, atol=1e-12
        )
        # a motor at the tip is a point mass at P, like the payload
        tip = bare.model_copy(update={"tip_motor_mass_kg": mm})
        np.testing.assert_allclose(
            redundancy.reduced_equations(tip, q, qd, qdd),
            sepa("normal", mass_kg=m, half_length_m=ell, motor_mass_kg=0.0, payload_kg=mp + mm).inverse_dynamics(
                q, qd, qdd
            ),
            rtol=1e-10,
            atol=1e-12,
        )
        # a motor at the middle joint D is SEPA's motor C (at C) mirrored: swap the two coordinates
        mid = bare.model_copy(update={"middle_motor_mass_kg": mm})
        mirrored = sepa("normal", mass_kg=m, half_length_m=ell, motor_mass_kg=mm, payload_kg=mp)
        np.testing.assert_allclose(
            redundancy.reduced_equations(mid, q, qd, qdd),
            mirrored.inverse_dynamics(q[::-1], qd[::-1], qdd[::-1])[::-1],
            rtol=1e-10,
            atol=1e-12,
        )


def test_static_tip_force_term_is_the_virtual_work_of_the_force():
    rng = np.random.default_rng(11)
    for _ in range(20):
        f = rng.uniform(-10, 10, 2)
        p = redundancy.RedundantCellParams(tip_force_n=tuple(f), payload_kg=0.7, tip_motor_mass_kg=0.44)
        q = rng.uniform(-math.pi, math.pi, 2)
        u = redundancy.reduced_equations(p, q, np.zeros(2), np.zeros(2))
        jac = sepa("normal", half_length_m=p.half_length_m).jacobian(q)  # P = 2ℓ(cos θ1 + cos θ2, …)
        np.testing.assert_allclose(u, -jac.T @ f, atol=1e-12)
        # equilibrium: the motors' virtual work cancels the force's for any small displacement
        dq = rng.normal(size=2) * 1e-6
        dp = _tip(p.half_length_m, q + dq) - _tip(p.half_length_m, q)
        assert abs(u @ dq + f @ dp) < 1e-10


@pytest.mark.parametrize("placement,null", [("middle", (1.0, -1.0, 1.0)), ("tip", (-1.0, 1.0, 1.0))])
def test_splits_are_the_minimum_norm_solutions(placement, null):
    rng = np.random.default_rng(5)
    u = rng.normal(size=(50, 2))
    motors = redundancy.split_torques(placement, u)
    np.testing.assert_allclose(redundancy.generalized_from_motors(placement, motors), u, atol=1e-12)
    null = np.array(null)
    np.testing.assert_allclose(redundancy.generalized_from_motors(placement, null[None, :]), 0.0, atol=1e-15)
    np.testing.assert_allclose(motors @ null, 0.0, atol=1e-12)
    for alpha in (-0.3, 0.1, 2.0):
        assert np.all(np.linalg.norm(motors + alpha * null, axis=1) > np.linalg.norm(motors, axis=1))
    with pytest.raises(Exception, match="placement"):
        redundancy.split_torques("base", u)


def test_cubic_meets_its_boundary_conditions():
    p = redundancy.RedundancyStudyParams()
    q, qd, _ = redundancy.cubic_motion(np.array([0.0, p.duration_s]), p.theta0_rad, p.thetaf_rad, p.duration_s)
    np.testing.assert_allclose(q, [p.theta0_rad, p.thetaf_rad])
    np.testing.assert_allclose(qd, 0.0, atol=1e-12)
    t = np.linspace(0.1, 1.9, 10)
    h = 1e-5
    _, qd, qdd = redundancy.cubic_motion(t, p.theta0_rad, p.thetaf_rad, p.duration_s)
    qp, qdp, _ = redundancy.cubic_motion(t + h, p.theta0_rad, p.thetaf_rad, p.duration_s)
    qm, qdm, _ = redundancy.cubic_motion(t - h, p.theta0_rad, p.thetaf_rad, p.duration_s)
    np.testing.assert_allclose(qd, (qp - qm) / (2 * h), atol=1e-7)
    np.testing.assert_allclose(qdd, (qdp - qdm) / (2 * h), atol=1e-6)


def test_source_parameters():
    p = redundancy.RedundantCellParams()
    assert p.j_kgm2 == pytest.approx(0.0004, rel=0.01)
    assert redundancy.RedundancyStudyParams(case="II").motor_mass_kg == 0.88
    mid = redundancy.placement_params("middle", redundancy.RedundancyStudyParams(), redundancy.LOAD_TESTS[7])
    tip = redundancy.placement_params("tip", redundancy.RedundancyStudyParams(), redundancy.LOAD_TESTS[7])
    assert (mid.middle_motor_mass_kg, mid.tip_motor_mass_kg) == (0.44, 0.0)
    assert (tip.middle_motor_mass_kg, tip.tip_motor_mass_kg) == (0.0, 0.44)
    assert mid.payload_kg == tip.payload_kg == 0.5 and mid.tip_force_n == (5.0, 5.0)


@pytest.fixture(scope="module", params=["I", "II"])
def redundancy_result(request) -> redundancy.RedundancyStudyResult:
    return redundancy.run_redundancy_study(redundancy.RedundancyStudyParams(case=request.param))


def test_summaries_are_the_peak_and_rms_of_the_summed_torque(redundancy_result):
    for cmp in redundancy_result.tests:
        for placement, s in cmp.placements.items():
            t, total = redundancy.summed_torque_history(placement, redundancy_result.params, cmp.test)
            assert s.peak_nm == pytest.approx(total.max())
            # RMS by a plain Riemann mean on the same grid agrees with the trapezoidal one
            assert s.rms_nm == pytest.approx(math.sqrt(np.mean(total**2)), rel=2e-3)
            assert total.min() <= s.rms_nm <= s.peak_nm
        assert cmp.better == redundancy.better_placement(cmp.placements)
        other = "tip" if cmp.better == "middle" else "middle"
        assert cmp.placements[cmp.better].peak_nm <= cmp.placements[other].peak_nm


def test_tie_breaking_rule():
    s = redundancy.PlacementSummary
    assert redundancy.better_placement({"middle": s(1.0, 0.5), "tip": s(0.9, 0.8)}) == "tip"
    assert redundancy.better_placement({"middle": s(1.0, 0.5), "tip": s(1.0, 0.4)}) == "tip"
    assert redundancy.better_placement({"middle": s(1.0, 0.4), "tip": s(1.0, 0.5)}) == "middle"
    assert redundancy.better_placement({"middle": s(1.0, 0.5), "tip": s(1.0, 0.5)}) == "middle"


def test_source_finding_middle_joint_better_for_free_motion_and_less_so_with_payload(redundancy_result):
    free = [c for c in redundancy_result.tests if c.test.fx_n == 0 and c.test.fy_n == 0]
    assert [c.test.number for c in free] == [1, 2, 3]
    assert all(c.better == "middle" for c in free)
    gaps = [c.peak_gap for c in free]  # payload 0, 0.5, 1 kg
    assert gaps[0] > gaps[1] > gaps[2] > 0


def test_source_finding_contact_forces_make_placement_hardly_matter(redundancy_result):
    free_gap = redundancy_result.tests[0].peak_gap
    contact = [c for c in redundancy_result.tests if c.test.fx_n or c.test.fy_n]
    assert [c.test.number for c in contact] == [4, 5, 6, 7, 8]
    for c in contact:
        assert abs(c.peak_gap) < 0.1
        assert abs(c.peak_gap) < free_gap / 5


def test_second_equation_uses_theta1_dot_squared():
    """The source script's θ̇2² in the second equation would give different torques."""
    p = redundancy.RedundantCellParams()
    q, qd = np.array([0.3, 1.4]), np.array([2.0, 0.0])
    u = redundancy.reduced_equations(p, q, qd, np.zeros(2))
    j, (_, k2, _) = p.j_kgm2, p.k
    assert u[1] == pytest.approx(-6 * j * (k2 + 1) * math.sin(q[0] - q[1]) * qd[0] ** 2)
    assert abs(u[1]) > 1e-3  # nonzero although θ̇2 = 0


@pytest.mark.parametrize("case,mass", [("I", 0.44), ("ii", 0.88)])
def test_cli_redundancy_json_shape(sepa_main, capsys, case, mass):
    rc, out, _ = sepa_main(capsys, "study", "redundancy", "--case", case, "--json")
    assert rc == 0
    doc = json.loads(out)
    assert set(doc) == {"case", "motor_mass_kg", "tests"}
    assert doc["case"] == case.upper() and doc["motor_mass_kg"] == mass
    assert [row["test"] for row in doc["tests"]] == list(range(1, 9))
    expected = redundancy.run_redundancy_study(redundancy.RedundancyStudyParams(case=case.upper()))
    for row, cmp in zip(doc["tests"], expected.tests):
        assert set(row) == {"test", "payload_kg", "fx_n", "fy_n", "middle", "tip", "better"}
        assert (row["payload_kg"], row["fx_n"], row["fy_n"]) == (cmp.test.payload_kg, cmp.test.fx_n, cmp.test.fy_n)
        for placement in ("middle", "tip"):
            assert set(row[placement]) == {"peak_nm", "rms_nm"}
            assert row[placement]["peak_nm"] == pytest.approx(cmp.placements[placement].peak_nm, abs=1e-6)
        assert row["better"] == cmp.better


def test_cli_redundancy_text_and_plot(sepa_main, capsys, tmp_path):
    png = tmp_path / "placement.png"
    rc, out, _ = sepa_main(capsys, "study", "redundancy", "--plot", str(png))
    assert rc == 0
    assert "middle" in out and "tip" in out and "case I" in out
    assert len([line for line in out.splitlines() if line.strip()[:1].isdigit()]) == 8
    assert_png(png)


# --- static balancing ----------------------------------------------------------------------------


@pytest.mark.parametrize("junctions,counter_over_m,xi,psi", [(0, 0, 20, 24), (1, 6, 114, 204), (2, 16, 328, 624)])
def test_balance_values(junctions, counter_over_m, xi, psi):
    m = 0.2
    r = balance.run_balance_study(balance.BalanceStudyParams(cells=junctions + 1, mass_kg=m, half_length_m=0.1))
    assert r.counter_mass_kg == pytest.approx(counter_over_m * m)
    assert (r.xi_balanced, r.psi_balanced) == (xi, psi)
    # independent derivation: the counter-cell is a one-cell mechanism (2ξ += 20, ψ += 12, in units of J)
    # and Mc at Q (|Q| = 2L from the base) adds Mc (2L)² = 12 (Mc/m) J to M11 and to the coupling
    mc_over_m = r.counter_mass_kg / m
    assert 2 * r.xi_balanced == pytest.approx(2 * r.xi + 20 + 12 * mc_over_m)
    assert r.psi_balanced == pytest.approx(r.psi + 12 + 12 * mc_over_m)
    # gravity: main robot m g L 4(n+1)²; counter-cell −4 m g L and Mc at Q −2 Mc g L: they cancel
    n = junctions
    assert m * 4 * (n + 1) ** 2 - 4 * m - 2 * r.counter_mass_kg == pytest.approx(0.0, abs=1e-12)
    assert r.gravity_nm == pytest.approx(m * GRAVITY_M_S2 * 0.1 * 4 * (n + 1) ** 2)
    assert r.gravity_balanced_nm == 0.0
    j = m * 0.1**2 / 3
    assert r.m11_balanced_kgm2 == pytest.approx(2 * xi * j) and r.m12_balanced_kgm2 == pytest.approx(psi * j)


def test_cli_balance_json_shape(sepa_main, capsys):
    rc, out, _ = sepa_main(capsys, "study", "balance", "--cells", "3", "--json")
    assert rc == 0
    doc = json.loads(out)
    assert set(doc) == {"counter_mass_kg", "xi", "psi"}
    assert doc["counter_mass_kg"] == pytest.approx(2 * RIG_LINK_MASS_KG * 2 * 4)
    assert (doc["xi"], doc["psi"]) == (328, 624)
    rc, out, _ = sepa_main(capsys, "study", "balance", "--cells", "2", "--mass", "0.5", "--json")
    assert json.loads(out)["counter_mass_kg"] == pytest.approx(3.0)


def test_cli_balance_text_lists_unbalanced_and_balanced_inertia(sepa_main, capsys):
    rc, out, _ = sepa_main(capsys, "study", "balance", "--cells", "2")
    assert rc == 0
    assert "unbalanced" in out and "balanced" in out
    assert " 68 " in out and " 114 " in out  # ξ and ξ̃ for n = 1
    assert "0.0912" in out  # balanced M11 = 2 · 114 · 4e-4 kg·m² with the rig's m and L


# --- workspace -----------------------------------------------------------------------------------


def test_reach_radius_is_the_distance_of_the_model_tip():
    rng = np.random.default_rng(2)
    for cells in (1, 2, 5):
        model = multicell(cells=cells, half_length_m=0.09)
        for _ in range(10):
            q = rng.uniform(-math.pi, math.pi, 2)
            assert workspace.reach_radius_m(cells, 0.09, q[0], q[1]) == pytest.approx(
                np.linalg.norm(model.tip_position(q))
            )
        assert workspace.max_reach_m(cells, 0.09) == pytest.approx(model.max_reach_m())


@pytest.mark.parametrize("margin", [0.0, 0.2, 0.7])
def test_reachable_radii_bound_the_sampled_branch(margin):
    inner, outer = workspace.reachable_radii_m(3, 0.1, margin)
    delta = np.linspace(1e-9, math.pi - 1e-9, 200001)
    delta = delta[np.abs(np.sin(delta)) >= margin]
    r = workspace.reach_radius_m(3, 0.1, 0.0, delta)
    assert r.min() == pytest.approx(inner, abs=1e-4)
    assert r.max() == pytest.approx(outer, abs=1e-4)
    if margin == 0.0:
        assert (inner, outer) == (0.0, pytest.approx(1.2))


def test_inertia_grows_as_n_cubed_while_reach_grows_linearly():
    r = workspace.run_workspace_study(workspace.WorkspaceStudyParams(cells=30))
    assert [g.reach_ratio for g in r.growth] == [float(k) for k in range(1, 31)]
    big = r.growth[-1]
    n = big.cells - 1
    assert big.inertia_ratio / n**3 == pytest.approx(16 / 20, rel=0.15)  # 2ξ ≈ 16 n³ against 2ξ(0) = 20
    assert big.m11_kgm2 == pytest.approx(multicell(cells=30).a11)


def test_cli_workspace_json_and_plot(sepa_main, capsys, tmp_path):
    png = tmp_path / "ws.png"
    rc, out, _ = sepa_main(
        capsys, "study", "workspace", "--cells", "3", "--singularity-margin", "0.25", "--json", "--plot", str(png)
    )
    assert rc == 0
    doc = json.loads(out)
    assert doc["cells"] == 3 and doc["region"]["shape"] == "annulus"
    assert doc["max_reach_m"] == pytest.approx(4 * doc["half_length_m"] * 3)
    assert 0 < doc["region"]["inner_radius_m"] < doc["region"]["outer_radius_m"] < doc["max_reach_m"]
    assert [g["cells"] for g in doc["growth"]] == [1, 2, 3]
    assert_png(png)
    rc, out, _ = sepa_main(capsys, "study", "workspace", "--cells", "2", "--half-length", "0.1")
    assert rc == 0 and "open disc" in out and "0.4000" in out


# --- bad input -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv,option",
    [
        (["balance", "--cells", "0"], "--cells"),
        (["workspace", "--cells", "-2"], "--cells"),
        (["balance", "--cells", "2", "--mass=-0.1"], "--mass"),
        (["payload", "--mass=-1"], "--mass"),
        (["payload", "--motor-mass=-0.44"], "--motor-mass"),
        (["payload", "--torque-limit", "0"], "--torque-limit"),
        (["workspace", "--cells", "2", "--half-length", "0"], "--half-length"),
        (["workspace", "--cells", "2", "--singularity-margin", "1"], "--singularity-margin"),
        (["redundancy", "--case", "III"], "--case"),
        (["balance"], "--cells"),
        (["payload", "--plot", "figure.svg"], "--plot"),
        (["redundancy", "--plot", "/no/such/dir/p.png"], "--plot"),
    ],
)
def test_bad_input_exits_2_naming_the_option(sepa_main, capsys, argv, option):
    rc, out, err = sepa_main(capsys, "study", *argv)
    assert rc == 2
    assert option in err
    assert out == ""


def test_study_without_subcommand_is_usage_error(sepa_main, capsys):
    rc, _, err = sepa_main(capsys, "study")
    assert rc == 2 and "payload" in err
