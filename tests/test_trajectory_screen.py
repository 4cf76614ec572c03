"""The validation's vectorised screen (sepa.trajectories._model_check_candidates and the robot
model's ``*_many`` forms) decides exactly what the per-point loop over every sample decides.

Each case validates one reference twice: as the product does (the per-point singularity and torque
checks only at the screened candidates) and with the screen turned off (the checks at every
point, as before the screen existed); the outcome — passes, or the same refusal with the same
time, kind and text — must be identical. The references are random sines and point-to-point moves
on every robot, with limits drawn around each reference's own peak torque and smallest singularity
measure, so many cases fail close to a limit, where the screen's tolerance matters.
"""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from sepa import robots, trajectories
from sepa.trajectories import (
    PointToPointTrajectory,
    SineTrajectory,
    TrajectoryLimits,
    TrajectoryRefused,
    validate_trajectory,
)

MODELS = {
    "rig": robots.rig(),
    "sepa-normal": robots.sepa("normal"),
    "sepa-redundant": robots.sepa("redundant"),
    "sepa-serial": robots.sepa("serial"),
    "multicell": robots.multicell(3),
}


def _outcome(traj, model, limits, dt_s):
    try:
        validate_trajectory(traj, model, limits, 0.0, dt_s)
    except TrajectoryRefused as exc:
        return (exc.kind, exc.t_s, str(exc))
    return None


def _unscreened(model, Q, QD, QDD, n, margin, tlim):
    return range(max(n, 0))


def _random_reference(rng: random.Random):
    if rng.random() < 0.5:
        omega = rng.uniform(0.5, 6.0)
        offset = (rng.uniform(0.6, 1.4), rng.uniform(1.8, 2.6))
        amp = (rng.uniform(0.05, 0.5), rng.uniform(0.05, 0.5))
        return SineTrajectory(omega, offset, amp, duration_s=rng.uniform(0.5, 3.0))
    q0 = (rng.uniform(0.6, 1.4), rng.uniform(1.8, 2.6))
    qf = (q0[0] + rng.uniform(-0.6, 0.6), q0[1] + rng.uniform(-0.6, 0.6))
    return PointToPointTrajectory(q0, qf, rng.uniform(0.3, 2.0), rng.choice(["quintic", "cubic"]))


def _limits_near(traj, model, rng: random.Random) -> TrajectoryLimits:
    """Limits set at the reference's own peak torque and smallest singularity measure, scaled by a
    factor near 1 (some just above, some just below), so refusals happen close to the limit."""
    t = np.linspace(0.0, min(traj.duration_s, 3.0), 400)
    Q, QD, QDD = traj.sample_many(t)
    peak = max(
        float(np.max(np.abs(model.motor_torques(model.inverse_dynamics(Q[i], QD[i], QDD[i]))))) for i in range(len(t))
    )
    low = min(model.singularity_measure(Q[i]) for i in range(len(t)))
    which = rng.random()
    torque = peak * rng.uniform(0.97, 1.03) if which < 0.6 else peak * 2.0 + 1.0
    margin = low * rng.uniform(0.97, 1.03) if which >= 0.4 else 0.05
    return TrajectoryLimits(
        torque_limit_nm=max(torque, 1e-6),
        singularity_margin=min(max(margin, 0.0), 0.99),
        qd_max_rad_s=(100.0, 100.0),
        qdd_max_rad_s2=(1000.0, 1000.0),
    )


@pytest.mark.parametrize("name", sorted(MODELS))
def test_screened_validation_decides_as_the_full_loop(name, monkeypatch):
    model = MODELS[name]
    rng = random.Random(f"screen-{name}")
    refused = 0
    for _ in range(25):
        traj = _random_reference(rng)
        limits = _limits_near(traj, model, rng)
        dt_s = rng.choice([0.001, 0.002, 0.005])
        screened = _outcome(traj, model, limits, dt_s)
        with monkeypatch.context() as m:
            m.setattr(trajectories, "_model_check_candidates", _unscreened)
            full = _outcome(traj, model, limits, dt_s)
        assert screened == full, (traj.describe(), limits)
        refused += screened is not None
    assert 0 < refused < 25  # the cases straddle the limits: both outcomes are exercised


@pytest.mark.parametrize("name", sorted(MODELS))
def test_many_forms_match_the_per_point_model(name):
    model = MODELS[name]
    rng = np.random.default_rng(7)
    Q = rng.uniform(-math.pi, math.pi, (200, 2))
    QD = rng.normal(0.0, 3.0, (200, 2))
    QD[:10] = 0.0  # sgn 0 = 0 in both forms
    QDD = rng.normal(0.0, 30.0, (200, 2))
    tau = model.motor_torques_many(Q, QD, QDD)
    sing = model.singularity_measure_many(Q)
    for i in range(200):
        expected = model.motor_torques(model.inverse_dynamics(Q[i], QD[i], QDD[i]))
        np.testing.assert_allclose(tau[i], expected, rtol=1e-12, atol=1e-12)
        assert sing[i] == pytest.approx(model.singularity_measure(Q[i]), rel=1e-12, abs=1e-15)


def test_a_nan_torque_is_a_candidate():
    """A point whose torque is not a number is never screened out (the per-point check refuses it)."""
    model = MODELS["rig"]
    Q = np.array([[1.0, 2.0], [1.0, 2.0]])
    QD = np.zeros((2, 2))
    QDD = np.array([[0.0, 0.0], [math.nan, 0.0]])
    got = trajectories._model_check_candidates(model, Q, QD, QDD, 2, 0.1, (1.0, 1.0))
    assert list(got) == [1]
