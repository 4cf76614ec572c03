"""Tests of sepa.trajectories: analytic references, tables, and validation before motion."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from sepa import robots
from sepa.errors import SepaError, UsageError
from sepa.trajectories import (
    PointToPointTrajectory,
    SineTrajectory,
    StepsTrajectory,
    TableTrajectory,
    TrajectoryError,
    TrajectoryLimits,
    TrajectoryParams,
    TrajectoryRefused,
    build_trajectory,
    load_table,
    quintic_between,
    quintic_min_duration_s,
    shifted,
    validate_trajectory,
    validation_horizon_s,
)

PI = math.pi


def numeric_derivatives(traj, t, h=1e-5):
    """Central differences of sample() (the test's independent check of the analytic ones)."""
    qp, qm, q0 = traj.sample(t + h)[0], traj.sample(t - h)[0], traj.sample(t)[0]
    dp, dm = traj.sample(t + h)[1], traj.sample(t - h)[1]
    return (qp - qm) / (2 * h), (dp - dm) / (2 * h), (qp - 2 * q0 + qm) / (h * h)


def assert_derivatives_consistent(traj, times, tol_v=1e-6, tol_a=1e-5):
    for t in times:
        q, qd, qdd = traj.sample(t)
        nv, na, na2 = numeric_derivatives(traj, t)
        scale_v = 1 + np.max(np.abs(qd))
        scale_a = 1 + np.max(np.abs(qdd))
        assert qd == pytest.approx(nv, abs=tol_v * scale_v), f"speed at t={t}"
        assert qdd == pytest.approx(na, abs=tol_a * scale_a), f"acceleration at t={t}"
        assert qdd == pytest.approx(na2, abs=1e-3 * scale_a), f"acceleration (2nd difference of q) at t={t}"


def assert_sample_many_agrees(traj, times):
    Q, QD, QDD = traj.sample_many(np.asarray(times))
    for i, t in enumerate(times):
        q, qd, qdd = traj.sample(t)
        np.testing.assert_allclose(Q[i], q, atol=1e-12)
        np.testing.assert_allclose(QD[i], qd, atol=1e-10)
        np.testing.assert_allclose(QDD[i], qdd, atol=1e-8)


# --- sine ----------------------------------------------------------------------------------------
def test_sine_defaults_start_and_constant_difference():
    tr = build_trajectory(TrajectoryParams())
    assert isinstance(tr, SineTrajectory)
    assert tr.omega_rad_s == pytest.approx(PI / 4)
    assert tr.duration_s == math.inf and tr.period_s == pytest.approx(8.0)
    q0, qd0, qdd0 = tr.sample(0.0)
    assert q0 == pytest.approx([PI / 4, 3 * PI / 4]) and tr.start() == pytest.approx([PI / 4, 3 * PI / 4])
    assert qd0 == pytest.approx([0.0, 0.0])
    for t in np.linspace(0, 40, 401):
        q, qd, qdd = tr.sample(t)
        assert q[1] - q[0] == pytest.approx(PI / 2, abs=1e-12)
        assert qd[1] == pytest.approx(qd[0]) and qdd[1] == pytest.approx(qdd[0])
    # spec formula at one time
    t = 3.3
    assert tr.sample(t)[0] == pytest.approx(
        [PI / 2 - PI / 4 * math.cos(PI / 4 * t), PI - PI / 4 * math.cos(PI / 4 * t)]
    )


@pytest.mark.parametrize("speed,omega", [("slow", PI / 8), ("medium", PI / 4), ("fast", PI / 2)])
def test_sine_named_speeds(speed, omega):
    tr = build_trajectory(TrajectoryParams(speed=speed))
    assert tr.omega_rad_s == pytest.approx(omega)
    assert speed in tr.describe()


def test_sine_derivatives_are_analytic():
    tr = SineTrajectory(1.3, (1.0, 2.0), (0.3, 0.5))
    times = list(np.linspace(0.01, 12, 37))
    assert_derivatives_consistent(tr, times)
    assert_sample_many_agrees(tr, [-1.0, 0.0] + times)


def test_finite_sine_holds_its_final_value_and_before_start_is_at_rest():
    tr = build_trajectory(TrajectoryParams(omega_rad_s=1.0, duration_s=5.0))
    assert tr.duration_s == 5.0
    q_end = tr.sample(5.0 - 1e-12)[0]
    for t in (5.0, 6.0, 100.0):
        q, qd, qdd = tr.sample(t)
        assert q == pytest.approx(q_end, abs=1e-9) and not qd.any() and not qdd.any()
    q, qd, qdd = tr.sample(-0.5)
    assert q == pytest.approx(tr.start()) and not qd.any() and not qdd.any()
    assert_sample_many_agrees(tr, [-0.5, 0.0, 2.0, 5.0, 7.0])


# --- quintic, cubic ------------------------------------------------------------------------------
def test_quintic_defaults_and_boundary_conditions():
    tr = build_trajectory(TrajectoryParams(kind="quintic"))
    assert tr.duration_s == 1.0
    q, qd, qdd = tr.sample(0.0)
    assert q == pytest.approx([0.1745, 0.7854]) and qd == pytest.approx([0, 0]) and qdd == pytest.approx([0, 0])
    q, qd, qdd = tr.sample(1.0 - 1e-9)
    assert q == pytest.approx([1.5708, 2.8798], abs=1e-8)
    assert qd == pytest.approx([0, 0], abs=1e-6) and qdd == pytest.approx([0, 0], abs=1e-5)
    # spec formula in the middle, peak speed 1.875 Δ/tf at τ = 1/2
    q, qd, _ = tr.sample(0.5)
    d = np.array([1.5708 - 0.1745, 2.8798 - 0.7854])
    assert q == pytest.approx(np.array([0.1745, 0.7854]) + 0.5 * d)
    assert qd == pytest.approx(1.875 * d)
    assert_derivatives_consistent(tr, list(np.linspace(0.01, 0.99, 25)))
    assert_sample_many_agrees(tr, [-1, 0, 0.3, 0.77, 1.0, 2.0])


def test_cubic_defaults_and_boundary_conditions():
    tr = build_trajectory(TrajectoryParams(kind="cubic"))
    assert tr.duration_s == 2.0
    q0, qd0, qdd0 = tr.sample(0.0)
    assert q0 == pytest.approx([PI / 18, PI / 4]) and qd0 == pytest.approx([0, 0])
    d = np.array([PI / 2 - PI / 18, 2 * PI / 3 - PI / 4])
    assert qdd0 == pytest.approx(6 * d / 4.0)  # the cubic starts with a finite acceleration
    q, qd, _ = tr.sample(2.0 - 1e-9)
    assert q == pytest.approx([PI / 2, 2 * PI / 3], abs=1e-8) and qd == pytest.approx([0, 0], abs=1e-6)
    tau = 0.3
    assert tr.sample(0.6)[0] == pytest.approx(q0 + d * (3 * tau**2 - 2 * tau**3))
    assert_derivatives_consistent(tr, list(np.linspace(0.02, 1.98, 25)))
    assert_sample_many_agrees(tr, [-1, 0, 0.3, 1.5, 2.0, 3.0])


def test_after_the_end_hold_with_zero_speed_and_acceleration():
    tr = quintic_between((0.2, 0.9), (1.0, 2.0), 0.7)
    for t in (0.7, 0.8, 50.0):
        q, qd, qdd = tr.sample(t)
        assert q == pytest.approx([1.0, 2.0]) and not qd.any() and not qdd.any()


def test_quintic_min_duration_meets_the_limits_exactly():
    q0, qf = (0.2, 0.9), (1.4, 1.3)
    vmax, amax = (2.0, 2.0), (50.0, 50.0)
    tf = quintic_min_duration_s(q0, qf, vmax, amax)
    tr = quintic_between(q0, qf, tf)
    _, QD, QDD = tr.sample_many(np.linspace(0, tf, 4001))
    assert np.max(np.abs(QD)) == pytest.approx(2.0, rel=1e-4)  # speed-bound here
    assert np.max(np.abs(QDD)) <= 50.0
    tf_a = quintic_min_duration_s(q0, qf, (100.0, 100.0), (3.0, 3.0))
    _, _, QDD = quintic_between(q0, qf, tf_a).sample_many(np.linspace(0, tf_a, 4001))
    assert np.max(np.abs(QDD)) == pytest.approx(3.0, rel=1e-4)  # acceleration-bound here
    assert quintic_min_duration_s(q0, q0, vmax, amax, min_duration_s=0.5) == 0.5


def test_quintic_from_a_moving_start_meets_its_six_boundary_conditions():
    q0, v0, qf, tf = (0.2, 0.9), (0.8, -0.5), (1.0, 1.3), 0.9
    tr = quintic_between(q0, qf, tf, v0)
    q, qd, qdd = tr.sample(0.0)
    assert np.allclose(q, q0, atol=1e-15) and np.allclose(qd, v0, atol=1e-15) and np.allclose(qdd, 0.0, atol=1e-15)
    q, qd, qdd = tr.sample(tf * (1 - 1e-12))
    assert np.allclose(q, qf, atol=1e-9) and np.allclose(qd, 0.0, atol=1e-9) and np.allclose(qdd, 0.0, atol=1e-7)
    for t in (tf, 5.0):  # at rest at the target afterwards
        q, qd, qdd = tr.sample(t)
        assert np.allclose(q, qf) and not qd.any() and not qdd.any()
    # speed and acceleration are the derivatives of what it returns (central differences)
    h = 1e-6
    for t in (0.1, 0.45, 0.8):
        (qa, va, _), (qb, vb, _), (_, v, a) = tr.sample(t - h), tr.sample(t + h), tr.sample(t)
        assert np.allclose((qb - qa) / (2 * h), v, atol=1e-6) and np.allclose((vb - va) / (2 * h), a, atol=1e-5)
    assert_sample_many_agrees(tr, [-1, 0, 0.3, 0.9, 2.0])
    # with no speed it is the rest-to-rest quintic, value for value
    rest, general = quintic_between(q0, qf, tf), quintic_between(q0, qf, tf, (0.0, 0.0))
    t = np.linspace(0, tf, 50)
    assert all(np.allclose(a, b) for a, b in zip(rest.sample_many(t), general.sample_many(t)))
    assert "starting at" in tr.describe() and "0.8000" in tr.describe()


# --- steps ---------------------------------------------------------------------------------------
def test_steps_hold_values_and_times():
    tr = build_trajectory(
        TrajectoryParams(
            kind="steps", start_rad=(0.8, 2.3), start_hold_s=0.5, targets_rad=[(1.0, 2.5), (1.2, 2.4)], hold_s=2.0
        )
    )
    assert isinstance(tr, StepsTrajectory)
    assert tr.duration_s == pytest.approx(4.5)
    steps = tr.steps()
    assert [t for t, _ in steps] == pytest.approx([0.5, 2.5])
    assert steps[0][1] == pytest.approx([1.0, 2.5]) and steps[1][1] == pytest.approx([1.2, 2.4])
    expect = {0.0: (0.8, 2.3), 0.49: (0.8, 2.3), 0.5: (1.0, 2.5), 2.49: (1.0, 2.5), 2.5: (1.2, 2.4), 9.0: (1.2, 2.4)}
    for t, qe in expect.items():
        q, qd, qdd = tr.sample(t)
        assert q == pytest.approx(qe) and not qd.any() and not qdd.any()
    assert tr.start() == pytest.approx([0.8, 2.3])
    assert_sample_many_agrees(tr, list(expect))


def test_double_steps_with_per_set_point_holds():
    tr = build_trajectory(
        TrajectoryParams(kind="steps", targets_rad=[(1.0, 2.5), (1.3, 2.6), (0.9, 2.2)], hold_s=[0.15, 3.0, 2.0])
    )
    times = [t for t, _ in tr.steps()]
    assert times == pytest.approx([1.0, 1.15, 4.15])  # default start hold 1 s
    assert tr.sample(1.1)[0] == pytest.approx([1.0, 2.5])  # the first step has not settled...
    assert tr.sample(1.15)[0] == pytest.approx([1.3, 2.6])  # ...when the second comes
    assert tr.duration_s == pytest.approx(6.15)


def test_non_step_references_have_no_steps():
    assert build_trajectory(TrajectoryParams()).steps() == []
    assert build_trajectory(TrajectoryParams(kind="quintic")).steps() == []


# --- shifted -------------------------------------------------------------------------------------
def test_shifted_reference_starts_later():
    inner = quintic_between((0.2, 0.9), (1.0, 2.0), 1.0)
    tr = shifted(inner, 2.5)
    assert tr.duration_s == pytest.approx(3.5)
    for t in (0.0, 2.5):
        q, qd, qdd = tr.sample(t)
        assert q == pytest.approx([0.2, 0.9]) and not qd.any()
    for t in (2.8, 3.1):
        for a, b in zip(tr.sample(t), inner.sample(t - 2.5)):
            assert a == pytest.approx(b)
    steps = shifted(StepsTrajectory((0.8, 2.3), [(1.0, 2.5)], 1.0, start_hold_s=0.5), 2.0)
    assert [t for t, _ in steps.steps()] == pytest.approx([2.5])
    assert [t for t, _ in shifted(steps, 1.0).steps()] == pytest.approx([3.5])
    assert "started at" in tr.describe()


# --- tables --------------------------------------------------------------------------------------
def gen(t):
    """A smooth reference and its exact derivatives (for tables)."""
    q = np.column_stack([1.0 + 0.4 * np.sin(1.5 * t), 2.2 + 0.3 * np.cos(0.8 * t) + 0.05 * t])
    qd = np.column_stack([0.6 * np.cos(1.5 * t), -0.24 * np.sin(0.8 * t) + 0.05])
    qdd = np.column_stack([-0.9 * np.sin(1.5 * t), -0.192 * np.cos(0.8 * t)])
    return q, qd, qdd


def write_table(path, t, q, qd=None, qdd=None, header=None):
    cols = [t, q[:, 0], q[:, 1]]
    names = ["t_s", "q1_rad", "q2_rad"]
    if qd is not None:
        cols += [qd[:, 0], qd[:, 1]]
        names += ["qd1_rad_s", "qd2_rad_s"]
    if qdd is not None:
        cols += [qdd[:, 0], qdd[:, 1]]
        names += ["qdd1_rad_s2", "qdd2_rad_s2"]
    lines = ["# generated reference", header or ",".join(names)]
    lines += [",".join(repr(float(c[i])) for c in cols) for i in range(len(t))]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.parametrize("columns", ["q", "q+qd", "q+qd+qdd"])
def test_table_interpolant_derivatives_match_the_generating_function(tmp_path, columns):
    t = np.linspace(0.0, 6.0, 121)  # 50 ms spacing
    q, qd, qdd = gen(t)
    write_table(tmp_path / "ref.csv", t, q, qd if "qd" in columns else None, qdd if columns == "q+qd+qdd" else None)
    tr = build_trajectory(TrajectoryParams(kind="table", csv_path="ref.csv"), base_dir=tmp_path)
    assert isinstance(tr, TableTrajectory) and tr.duration_s == pytest.approx(6.0)
    tt = np.linspace(0.2, 5.8, 97) + 0.013  # between the knots
    qe, qde, qdde = gen(tt)
    Q, QD, QDD = tr.sample_many(tt)
    tol_v, tol_a = (2e-4, 5e-3) if columns == "q" else (1e-5, 1e-3)
    np.testing.assert_allclose(Q, qe, atol=1e-5)
    np.testing.assert_allclose(QD, qde, atol=tol_v)
    np.testing.assert_allclose(QDD, qdde, atol=tol_a)
    # at the knots: the table's own values
    np.testing.assert_allclose(tr.sample_many(t[:-1])[0], q[:-1], atol=1e-12)
    if columns != "q":
        np.testing.assert_allclose(tr.sample_many(t[:-1])[1], qd[:-1], atol=1e-12)
    # sample() is the same interpolant; its derivatives are those of its own position
    assert_sample_many_agrees(tr, list(tt[:15]) + [-1.0, 0.0, 6.0, 7.0])
    assert_derivatives_consistent(tr, list(tt[::10]), tol_v=1e-5, tol_a=1e-4)


def test_table_accepts_short_names_and_any_column_order(tmp_path):
    t = np.linspace(0, 1, 11)
    q, _, _ = gen(t)
    path = tmp_path / "short.csv"
    path.write_text("q2,t,q1\n" + "\n".join(f"{b},{a},{c}" for a, b, c in zip(t, q[:, 1], q[:, 0])) + "\n")
    tr = load_table(path)
    assert tr.sample(0.5)[0] == pytest.approx(q[5])
    assert tr.start() == pytest.approx(q[0])


def bad(tmp_path, text):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(TrajectoryError) as exc:
        load_table(path)
    msg = str(exc.value)
    assert str(path) in msg
    return msg


def test_bad_tables_name_file_line_and_column(tmp_path):
    msg = bad(tmp_path, "t_s,q1_rad,q2_rad\n0,1,2\n0.1,1.1,abc\n")
    assert "line 3, column 3 (q2_rad)" in msg and "'abc' is not a number" in msg
    msg = bad(tmp_path, "t_s,q1_rad,q2_rad\n0,1,2\n0.1,1.1,2.1\n0.1,1.2,2.2\n")
    assert "line 4, column 1 (t_s)" in msg and "not after the previous" in msg
    msg = bad(tmp_path, "t_s,q1_rad,q2_rad\n0,1,2\n0.1,1.1\n")
    assert "line 3: 2 columns, the header has 3" in msg
    msg = bad(tmp_path, "# comment\nt_s,q1_rad,speed\n0,1,2\n")
    assert "line 2, column 3: unknown column 'speed'" in msg
    msg = bad(tmp_path, "t_s,q1_rad,q2_rad,qdd1_rad_s2,qdd2_rad_s2\n0,1,2,0,0\n1,1,2,0,0\n")
    assert "not a valid set" in msg
    msg = bad(tmp_path, "t_s,q1_rad,q2_rad\n0.5,1,2\n1,1,2\n")
    assert "line 2, column 1 (t_s): the first time must be 0 s" in msg
    msg = bad(tmp_path, "t_s,q1_rad,q2_rad\n0,1,2\n1,nan,2\n")
    assert "line 3, column 2 (q1_rad)" in msg and "not a finite number" in msg
    msg = bad(tmp_path, "t_s,q1_rad,q2_rad\n0,1,2\n")
    assert "at least 2 samples" in msg
    with pytest.raises(TrajectoryError, match="cannot be read"):
        load_table(tmp_path / "missing.csv")


# --- parameters ----------------------------------------------------------------------------------
def test_params_refuse_fields_of_other_kinds_and_contradictions():
    with pytest.raises(ValidationError, match="trajectory.targets_rad does not apply"):
        TrajectoryParams(kind="sine", targets_rad=[(1, 2)])
    with pytest.raises(ValidationError, match="trajectory.omega_rad_s does not apply"):
        TrajectoryParams(kind="quintic", omega_rad_s=1.0)
    with pytest.raises(ValidationError, match="not both"):
        TrajectoryParams(speed="fast", omega_rad_s=1.0)
    with pytest.raises(ValidationError, match="at least one set point"):
        TrajectoryParams(kind="steps")
    with pytest.raises(ValidationError, match="hold_s has 1 values for 2 set points"):
        TrajectoryParams(kind="steps", targets_rad=[(1, 2), (1, 2.1)], hold_s=[1.0])
    with pytest.raises(ValidationError, match="csv_path is required"):
        TrajectoryParams(kind="table")
    with pytest.raises(ValidationError, match="extra"):
        TrajectoryParams(kind="sine", omega=1.0)
    with pytest.raises(ValidationError, match="must be > 0"):
        TrajectoryParams(kind="cubic", duration_s=0.0)


def test_params_override_defaults():
    tr = build_trajectory(TrajectoryParams(kind="cubic", q0_rad=(0.5, 1.5), qf_rad=(0.7, 1.9), duration_s=3.0))
    assert isinstance(tr, PointToPointTrajectory) and tr.profile == "cubic"
    assert tr.duration_s == 3.0 and tr.start() == pytest.approx([0.5, 1.5])
    tr = build_trajectory(TrajectoryParams(offset_rad=(1.0, 2.0), amplitude_rad=(0.1, 0.2), omega_rad_s=2.0))
    assert tr.start() == pytest.approx([0.9, 1.8])


# --- validation ----------------------------------------------------------------------------------
RIG = robots.rig()


def test_medium_sine_is_accepted_on_the_rig():
    validate_trajectory(build_trajectory(TrajectoryParams(speed="medium")), RIG, TrajectoryLimits(), 0.0, 0.001)
    validate_trajectory(build_trajectory(TrajectoryParams(kind="cubic")), RIG, TrajectoryLimits(), 0.0, 0.005)


def test_reference_through_the_singularity_is_refused_with_its_time():
    # θ2 − θ1 goes from 1.0 down to 0.02 rad: refused where it crosses the margin
    tr = quintic_between((1.0, 2.0), (1.5, 1.52), 2.0)
    with pytest.raises(TrajectoryRefused) as exc:
        validate_trajectory(tr, RIG, TrajectoryLimits(singularity_margin=0.1), 0.0, 0.001)
    e = exc.value
    assert isinstance(e, SepaError)
    # the first sampled time with |sin(θ2 − θ1)| < 0.1
    t = np.arange(0, 2.0005, 0.001)
    Q = tr.sample_many(t)[0]
    t_expect = t[np.flatnonzero(np.abs(np.sin(Q[:, 1] - Q[:, 0])) < 0.1)[0]]
    assert e.t_s == pytest.approx(t_expect)
    assert str(e).startswith(f"refused at t={t_expect:.3f} s: θ2 − θ1 = ")
    assert "inside the singularity margin 0.1" in str(e) and "|sin|" in str(e)


def test_steps_to_or_across_the_singularity_are_refused():
    with pytest.raises(TrajectoryRefused, match=r"refused at t=3.000 s: θ2 − θ1 = 0.0500 rad"):
        validate_trajectory(StepsTrajectory((0.8, 2.3), [(1.0, 2.0), (1.5, 1.55)], 2.0), RIG, TrajectoryLimits())
    # both set points clear (θ2 − θ1 = +1 and −1 rad), the straight path between them is not
    with pytest.raises(TrajectoryRefused, match=r"refused at t=1.000 s: the straight joint-space path"):
        validate_trajectory(StepsTrajectory((1.0, 2.0), [(2.5, 1.5)], 2.0), RIG, TrajectoryLimits())
    validate_trajectory(StepsTrajectory((1.0, 2.0), [(1.2, 2.5), (0.9, 2.1)], [0.2, 2.0]), RIG, TrajectoryLimits())


def test_beyond_the_joint_limits_is_refused():
    limits = TrajectoryLimits(q_min_rad=(0.5, 1.0), q_max_rad=(2.0, 3.0))
    tr = build_trajectory(TrajectoryParams(kind="quintic"))  # starts at θ1 = 0.1745
    with pytest.raises(
        TrajectoryRefused, match=r"refused at t=0.000 s: θ1 = 0.17\d rad is below its lower limit q_min_rad\[0\]"
    ):
        validate_trajectory(tr, RIG, limits)
    tr = quintic_between((1.0, 2.0), (1.5, 3.2), 2.0)
    with pytest.raises(TrajectoryRefused, match=r"θ2 = 3.00\d rad is above its upper limit q_max_rad\[1\] = 3.000"):
        validate_trajectory(tr, RIG, limits)
    with pytest.raises(TrajectoryRefused, match=r"θ2 = 3.200 rad is above"):
        validate_trajectory(StepsTrajectory((1.0, 2.0), [(1.5, 3.2)], 1.0), RIG, limits)


def test_speed_and_acceleration_limits():
    tr = build_trajectory(TrajectoryParams(kind="quintic"))  # peak speeds 2.62, 3.93 rad/s
    with pytest.raises(
        TrajectoryRefused, match=r"refused at t=0.500 s: θ2 peak speed 3.927 rad/s exceeds qd_max_rad_s\[1\] = 3.000"
    ):
        validate_trajectory(tr, robots.sepa("normal"), TrajectoryLimits(qd_max_rad_s=(5.0, 3.0), torque_limit_nm=6.5))
    with pytest.raises(
        TrajectoryRefused, match=r"refused at t=0.211 s: θ2 peak acceleration .* exceeds qdd_max_rad_s2\[1\]"
    ):
        validate_trajectory(
            tr, robots.sepa("normal"), TrajectoryLimits(qdd_max_rad_s2=(40.0, 5.0), torque_limit_nm=6.5)
        )
    validate_trajectory(tr, robots.sepa("normal"), TrajectoryLimits(torque_limit_nm=6.5))


def test_beyond_the_drives_is_refused_using_the_estimate_model():
    tr = build_trajectory(TrajectoryParams(speed="fast"))
    validate_trajectory(tr, RIG, TrajectoryLimits())  # within the rig's 1.29 N·m
    with pytest.raises(
        TrajectoryRefused,
        match=r"refused at t=\d+\.\d{3} s: motor [AB] needs \d\.\d{3} N·m \(estimate model\), "
        r"beyond its torque limit 0.050 N·m",
    ):
        validate_trajectory(tr, RIG, TrajectoryLimits(torque_limit_nm=0.05))
    # a heavier estimate is what is checked: the same limit passes a light model and fails a heavy one
    light = robots.rig(j_kgm2=1e-4, coulomb_nm=(0.0, 0.0), viscous_nms=(0.0, 0.0))  # peak ≈ 0.03 N·m
    heavy = robots.rig(j_kgm2=4e-4, coulomb_nm=(0.0, 0.0), viscous_nms=(0.0, 0.0))  # peak ≈ 0.13 N·m
    validate_trajectory(tr, light, TrajectoryLimits(torque_limit_nm=0.05))
    with pytest.raises(TrajectoryRefused, match="needs"):
        validate_trajectory(tr, heavy, TrajectoryLimits(torque_limit_nm=0.05))
    # per-motor limits must match the model's motors
    with pytest.raises(UsageError, match="3 motors A/B/C"):
        validate_trajectory(tr, robots.sepa("redundant"), TrajectoryLimits(torque_limit_nm=[1.0, 1.0]))
    # three motors: motor C of the redundant split carries (τ1 − τ2)/3
    p2p = quintic_between((0.5, 1.5), (1.5, 2.0), 0.5)
    with pytest.raises(TrajectoryRefused, match="motor C needs"):
        validate_trajectory(
            p2p,
            robots.sepa("redundant"),
            TrajectoryLimits(torque_limit_nm=[50.0, 50.0, 0.01], qdd_max_rad_s2=(100, 100)),
        )


def test_steps_check_the_holding_torque_on_a_vertical_robot():
    vertical = robots.multicell(cells=2, orientation="vertical")
    tr = StepsTrajectory((1.0, 2.0), [(0.3, 1.4)], 1.0)
    g_hold = np.abs(vertical.gravity([0.3, 1.4])).max()
    with pytest.raises(TrajectoryRefused, match="refused at t=1.000 s: holding the set point: motor A needs"):
        validate_trajectory(tr, vertical, TrajectoryLimits(torque_limit_nm=0.99 * g_hold))
    validate_trajectory(tr, vertical, TrajectoryLimits(torque_limit_nm=1.01 * g_hold))


def test_serial_mode_measures_theta3_minus_theta1():
    serial = robots.sepa("serial")
    normal = robots.sepa("normal")
    # in serial coordinates (θ1, θ3): θ3 − θ1 runs down to 0.05 rad
    tr = quintic_between((0.5, 1.5), (1.0, 1.05), 1.0)
    limits = TrajectoryLimits(torque_limit_nm=6.5)
    with pytest.raises(TrajectoryRefused, match=r"refused at t=0.8\d\d s: θ3 − θ1 = 0.1\d* rad is inside") as exc:
        validate_trajectory(tr, serial, limits)
    assert "θ2" not in str(exc.value)
    with pytest.raises(TrajectoryRefused, match=r"θ2 − θ1 = 0.1\d* rad is inside"):
        validate_trajectory(tr, normal, limits)


def test_unbounded_sine_is_validated_over_one_period():
    tr = build_trajectory(TrajectoryParams(speed="slow"))
    assert validation_horizon_s(tr) == pytest.approx(16.0)
    assert validation_horizon_s(tr, run_duration_s=5.0) == pytest.approx(5.0)
    assert validation_horizon_s(build_trajectory(TrajectoryParams(speed="fast", duration_s=2.5))) == pytest.approx(2.5)
    assert validation_horizon_s(shifted(tr, 3.0)) == pytest.approx(19.0)
    assert validation_horizon_s(build_trajectory(TrajectoryParams(kind="cubic")), 100.0) == pytest.approx(2.0)
    # a violation in the second half of the first period is found (the sine's top at t = 8 s)
    limits = TrajectoryLimits(q_max_rad=(2.3, 4.0))
    with pytest.raises(TrajectoryRefused) as exc:
        validate_trajectory(tr, RIG, limits, 0.0, 0.01)
    t_expect = math.acos((PI / 2 - 2.3) / (PI / 4)) / (PI / 8)
    assert exc.value.t_s == pytest.approx(t_expect, abs=0.011)


def test_table_reference_is_validated_and_bad_times_are_refused():
    tr = TableTrajectory(np.array([0.0, 1.0, 2.0]), np.array([[1.0, 2.0], [1.1, 2.1], [1.2, 2.2]]))
    validate_trajectory(tr, RIG, TrajectoryLimits())
    with pytest.raises(TrajectoryError, match="start at 0 s and increase strictly"):
        TableTrajectory(np.array([0.0, 1.0, 1.0]), np.ones((3, 2)))


def test_the_braking_factor_is_the_peak_acceleration_of_a_quintic_back_to_its_start():
    from sepa.trajectories import QUINTIC_BRAKING_FACTOR

    v0, tf = (0.7, -1.3), 0.4
    _, _, qdd = quintic_between((1.0, 2.0), (1.0, 2.0), tf, v0).sample_many(np.linspace(0, tf, 200001))
    assert np.abs(qdd).max(0) == pytest.approx(QUINTIC_BRAKING_FACTOR * np.abs(v0) / tf, rel=1e-4)
