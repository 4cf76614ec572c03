"""Hold a robot model against a recorded run (``sepa validate-model``).

Two tests, because a closed loop hides model error (the controller corrects what the model gets
wrong):

1. **Closed loop, as the rig's model was validated** (docs/domain/rig.md#model-validation): the
   logged reference is run through the logged controller — rebuilt from the resolved configuration
   in the log's metadata, with the same gains, estimate, signal conditioning (Butterworth) and
   output stage (clamps) — on the model under test instead of the robot, from the logged initial
   state, with the logged cycle times. The model's angle and (filtered) speed traces are compared
   with the logged ones: per-joint RMS and maximum disagreement.
2. **Open loop, driven by the logged commands**: from logged states, the model's forward dynamics
   with its own friction are integrated under the torques actually written (card units × 10 V ×
   ka·kt of each output channel, 0 with the drives disabled, mapped to generalised torques by the
   model's torque distribution), one period ahead and a short horizon (default 50 ms) ahead, and
   compared with the logged state there.

The model under test is the run's controller estimate by default (``[controller.model]`` of the
logged configuration), or the nominal model of a robot kind (``--robot``). Its dynamics are
integrated by the simulator's plant integrator (sepa.drivers.sim.plant.Plant: RK4 with stick–slip
friction events) with the model's Coulomb friction as both breakaway and kinetic friction and no
rotor inertia — exactly what the model says, nothing the model does not.

Logged state for the open-loop test: angle = the potentiometer angle (``q_raw_rad``); speed = the
tachometer speed (``qd_raw_rad_s``) smoothed by a zero-phase Savitzky–Golay filter (cubic,
:data:`SPEED_SMOOTHING_S` window) — offline there is no need to accept the lag of the loop's causal
Butterworth filter. Relative errors divide the prediction error by the motion the model had to
predict: for the speed the measured speed change over the horizon, for the angle the measured
change minus the constant-speed extrapolation (both RMS over the starts); 0 is perfect, 1 is no
better than predicting no acceleration at all.

On a noisy rig the short-horizon figures are bounded below by the sensors, not the model: each
horizon also reports ``noise_floor_speed_rad_s`` and ``noise_floor_angle_rad`` per joint, the RMS
error a perfect model would still show there (:func:`noise_floors`). Errors near the floor say the
model is as good as the log can tell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sepa.errors import SepaError, UsageError
from sepa.states import STATE_CODES

from .loading import log_config, rate_of
from .progress import Progress

TRACKING = STATE_CODES["tracking"]
#: default open-loop horizon, s
HORIZON_S = 0.05
#: Savitzky–Golay window of the logged speed used as initial state, s
SPEED_SMOOTHING_S = 0.021
#: open-loop starts at most (spread evenly over the tracking phase)
MAX_ONE_STEP_STARTS = 4000
MAX_HORIZON_STARTS = 400


# --- model and torques ---------------------------------------------------------------------------


def model_under_test(config, robot_kind: str | None = None):
    """(model, description): the controller estimate of ``config``, or the nominal model of a kind."""
    from sepa.robots import ROBOT_KINDS, RobotParams

    if robot_kind is None:
        form = config.controller.model.form
        return config.estimate(), f"the run's controller estimate ([controller.model] form = {form!r})"
    if robot_kind not in ROBOT_KINDS:
        raise UsageError(f"--robot {robot_kind!r}: expected one of {', '.join(ROBOT_KINDS)}")
    if robot_kind == config.robot.kind:
        return config.robot.build(), f"the nominal model of the logged robot ({robot_kind})"
    return RobotParams(kind=robot_kind).build(), f"the nominal model of robot kind {robot_kind!r} (default parameters)"


def motor_to_generalized(model) -> np.ndarray:
    """The (2, n_motors) matrix B with τ_generalised = B τ_motor (the model's distribution)."""
    n = model.n_motors
    return np.array([model.generalized_torques([1.0 if i == m else 0.0 for i in range(n)]) for m in range(n)]).T


def applied_torques(cycles: np.ndarray, config, model) -> np.ndarray:
    """Generalised torques the written outputs produced, N·m (n, 2): card units × 10 V × ka·kt
    per channel (nominal chain of the configuration; 0 with the drives disabled), mapped by B."""
    from sepa.output_stage import CARD_FULL_SCALE_V

    chans = config.output.channels
    n = len(chans)
    if n != model.n_motors:
        raise UsageError(f"the model ({model.kind}) has {model.n_motors} motors but the log has {n} output channels")
    gain = np.array([ch.sign * ch.nm_per_v * CARD_FULL_SCALE_V for ch in chans])
    motor = cycles["card_units"][:, :n] * gain
    motor[cycles["drive_enable"] == 0] = 0.0
    return motor @ motor_to_generalized(model).T


def _plant(model, q, v, max_step_s: float):
    from sepa.drivers.sim.plant import Plant

    f = tuple(float(x) for x in model.coulomb_nm)
    b = tuple(float(x) for x in model.viscous_nms)
    return Plant(
        model.without_friction(),
        (0.0, 0.0, 0.0),
        f,
        f,
        b,
        (float(q[0]), float(q[1])),
        (float(v[0]), float(v[1])),
        max_step_s,
    )


def _smoothing_window(n: int, rate_hz: float, window_s: float = SPEED_SMOOTHING_S) -> int | None:
    """The Savitzky–Golay window (odd, cycles) for n samples at rate_hz, or None: too short to smooth."""
    win = int(round(window_s * rate_hz)) | 1
    return None if n < max(win, 5) or win < 5 else win


def smoothed_speed(cycles: np.ndarray, rate_hz: float, window_s: float = SPEED_SMOOTHING_S) -> np.ndarray:
    """Tachometer speed smoothed by a zero-phase cubic Savitzky–Golay filter, rad/s (n, 2)."""
    from scipy.signal import savgol_filter

    v = np.asarray(cycles["qd_raw_rad_s"], float)
    win = _smoothing_window(len(v), rate_hz, window_s)
    if win is None:
        return v.copy()
    return savgol_filter(v, win, 3, axis=0, mode="interp")


def white_noise_rms(x: np.ndarray) -> np.ndarray:
    """Per column, the RMS of white noise on a smooth signal, from its second differences:
    Var(Δ²n) = 6σ² for white n, while the motion's own second difference over one cycle is far
    smaller (unit of x)."""
    x = np.asarray(x, float)
    if len(x) < 3:
        return np.zeros(x.shape[1:])
    return np.sqrt(np.mean(np.square(np.diff(x, 2, axis=0)), axis=0) / 6.0)


def _smoothing_coeffs(n: int, rate_hz: float, window_s: float = SPEED_SMOOTHING_S) -> np.ndarray:
    """The centre weights :func:`smoothed_speed` applies (a lone 1 when it does not smooth)."""
    from scipy.signal import savgol_coeffs

    win = _smoothing_window(n, rate_hz, window_s)
    return np.ones(1) if win is None else savgol_coeffs(win, 3)


def noise_floors(cycles: np.ndarray, rate_hz: float, horizon: int) -> dict:
    """What white sensor noise alone makes of a perfect model's ``horizon``-cycle prediction, per
    joint: ``speed`` (rad/s) — the smoothed speed's noise at the start and at the end, through the
    smoothing weights c: σ_v·√Σ(c_i − c_{i−H})²; ``angle`` (rad) — the potentiometer's noise at both
    ends and the start speed's noise over the horizon: √(2σ_q² + (σ_v·√Σc²·H·dt)²)."""
    c = _smoothing_coeffs(len(cycles), rate_hz)
    shifted = np.zeros(len(c) + horizon)
    shifted[: len(c)] += c
    shifted[horizon:] -= c
    sigma_v = white_noise_rms(cycles["qd_raw_rad_s"])
    sigma_q = white_noise_rms(cycles["q_raw_rad"])
    sigma_v0 = sigma_v * math.sqrt(float(np.sum(c * c)))
    span_s = horizon / rate_hz
    return {
        "speed": (sigma_v * math.sqrt(float(np.sum(shifted * shifted)))).tolist(),
        "angle": np.sqrt(2.0 * sigma_q**2 + (sigma_v0 * span_s) ** 2).tolist(),
    }


def tracking_range(cycles: np.ndarray) -> tuple[int, int, int]:
    """[start, end) of the first run of consecutive tracking cycles, and how many such runs there are."""
    trk = cycles["state"] == TRACKING
    if not trk.any():
        raise SepaError("the log has no tracking cycles: there is nothing to hold the model against")
    d = np.diff(np.r_[False, trk, False].astype(np.int8))
    starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]
    return int(starts[0]), int(ends[0]), len(starts)


# --- closed loop -----------------------------------------------------------------------------------


@dataclass
class Replay:
    """The closed-loop replay: per cycle of the tracking range (``cycles``, the logged records), the
    model's measured angle (rad), filtered speed (rad/s) and the controller torque (N·m), each (n, 2)."""

    cycles: np.ndarray
    t_s: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray


def replay_closed_loop(cycles: np.ndarray, config, model, rate_hz: float, progress: bool | None = None) -> Replay:
    """Run the logged reference through the logged controller on ``model`` (see module docstring).
    ``cycles``: the tracking range (consecutive tracking cycles of one reference)."""
    from sepa.controllers import create_controller
    from sepa.controllers.base import JointState, Reference
    from sepa.output_stage import OutputStage
    from sepa.signals import SignalConditioner

    n = len(cycles)
    estimate = config.estimate()
    controller = create_controller(config.controller.name, config.controller, estimate, rate_hz)
    output = OutputStage(config.output, estimate)
    if output.n != model.n_motors:
        raise UsageError(
            f"the model ({model.kind}) has {model.n_motors} motors but the logged output stage has {output.n} channels"
        )
    from sepa.output_stage import CARD_FULL_SCALE_V

    gains = [ch.sign * ch.nm_per_v * CARD_FULL_SCALE_V for ch in config.output.channels]
    bmap = motor_to_generalized(model)
    signals = SignalConditioner(config.signals, rate_hz)
    sp = config.signals
    pc, tc = sp.pot_channels, sp.tach_channels
    pot_gain, pot_center = sp.pot_rad_per_v, sp.pot_center_rad
    tach_gain = [s * g for s, g in zip(sp.tach_sign, sp.tach_rad_s_per_v)]

    t = np.asarray(cycles["t_s"], float)
    ref_t = np.asarray(cycles["ref_t_s"], float)
    q_ref = np.asarray(cycles["q_ref_rad"], float)
    qd_ref = np.asarray(cycles["qd_ref_rad_s"], float)
    qdd_ref = np.asarray(cycles["qdd_ref_rad_s2"], float)
    period = np.asarray(cycles["period_s"], float)
    q0 = cycles["q_raw_rad"][0]
    v0 = smoothed_speed(cycles[: min(n, 200)], rate_hz)[0] if n else np.zeros(2)
    plant = _plant(model, q0, v0, config.sim.integrator_step_s)
    volts = [float(x) for x in cycles["volts_in"][0]]

    def read() -> list[float]:
        q, v = (plant.q1, plant.q2), (plant.v1, plant.v2)
        for j in range(2):
            volts[pc[j]] = (q[j] - pot_center[j]) / pot_gain[j]
            volts[tc[j]] = v[j] / tach_gain[j]
        return volts

    def sample(tr: float):
        x = (tr - ref_t[0]) * rate_hz
        k = min(max(int(round(x)), 0), n - 1)
        if abs(ref_t[k] - tr) > 0.5 / rate_hz:
            k = int(np.clip(np.searchsorted(ref_t, tr), 0, n - 1))
        return q_ref[k].copy(), qd_ref[k].copy(), qdd_ref[k].copy()

    out_q = np.empty((n, 2))
    out_qd = np.empty((n, 2))
    out_tau = np.empty((n, 2))
    counter = 1
    v = read()
    signals.reset(v)
    sig = signals.process(float(t[0]), v, counter)
    controller.prepare(sample, float(ref_t[0]), float(ref_t[-1] - ref_t[0]), rate_hz)
    controller.reset(
        float(t[0]),
        JointState(sig.q, sig.qd),
        Reference(q_ref[0].copy(), qd_ref[0].copy(), qdd_ref[0].copy(), float(ref_t[0])),
        None,
    )
    joint_sat = np.zeros(2, dtype=bool)
    nominal_dt = 1.0 / rate_hz
    with Progress("replaying", total=n, active=progress) as bar:
        for k in range(n):
            counter += 1
            sig = signals.process(float(t[k]), read(), counter)
            dt = period[k] if period[k] > 0.0 else nominal_dt
            tau = controller.update(
                float(t[k]),
                dt,
                JointState(sig.q, sig.qd),
                Reference(q_ref[k].copy(), qd_ref[k].copy(), qdd_ref[k].copy(), float(ref_t[k])),
                joint_sat,
            )
            joint_sat = output.compute(tau)
            motor = [float(output.units[i]) * gains[i] for i in range(output.n)]
            g1 = sum(bmap[0, i] * motor[i] for i in range(output.n))
            g2 = sum(bmap[1, i] * motor[i] for i in range(output.n))
            out_q[k] = sig.q_raw
            out_qd[k] = sig.qd
            out_tau[k] = tau
            plant.set_torque(g1, g2)
            plant.advance(float(t[k + 1] - t[k]) if k + 1 < n else nominal_dt)
            if k % 2000 == 0:
                bar.set(k)
    return Replay(cycles, t, out_q, out_qd, out_tau)


# --- open loop -------------------------------------------------------------------------------------


def predict(model, q0, v0, torques: np.ndarray, dts: np.ndarray, max_step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Integrate ``model`` from (q0, v0) under the torques (H, 2) held for dts (H,): the final (q, v)."""
    plant = _plant(model, q0, v0, max_step_s)
    for (u1, u2), dt in zip(torques.tolist(), dts.tolist()):
        plant.set_torque(u1, u2)
        plant.advance(dt)
    return np.array([plant.q1, plant.q2]), np.array([plant.v1, plant.v2])


def prediction_errors(
    cycles: np.ndarray,
    model,
    tau: np.ndarray,
    speed: np.ndarray,
    horizon: int,
    max_starts: int,
    max_step_s: float,
    progress: bool | None = None,
    label: str = "predicting",
) -> dict:
    """Open-loop prediction over ``horizon`` cycles from evenly spread starts; errors per joint."""
    n = len(cycles)
    last = n - horizon
    if last <= 0:
        return {"starts": 0, "horizon_cycles": horizon, "joints": [], "t_s": [], "speed_error_rad_s": []}
    starts = np.unique(np.linspace(0, last - 1, min(max_starts, last)).astype(int))
    t = np.asarray(cycles["t_s"], float)
    q = np.asarray(cycles["q_raw_rad"], float)
    dt_all = np.diff(t)
    eq = np.empty((len(starts), 2))
    ev = np.empty((len(starts), 2))
    with Progress(label, total=len(starts), active=progress) as bar:
        for i, k in enumerate(starts):
            qp, vp = predict(model, q[k], speed[k], tau[k : k + horizon], dt_all[k : k + horizon], max_step_s)
            eq[i] = qp - q[k + horizon]
            ev[i] = vp - speed[k + horizon]
            if i % 200 == 0:
                bar.set(i)
    span = t[starts + horizon] - t[starts]
    dq_acc = q[starts + horizon] - q[starts] - speed[starts] * span[:, None]
    dv = speed[starts + horizon] - speed[starts]
    joints = []
    for j in range(2):
        rq, rv = _rms(eq[:, j]), _rms(ev[:, j])
        sq, sv = _rms(dq_acc[:, j]), _rms(dv[:, j])
        joints.append(
            {
                "rms_angle_rad": rq,
                "max_angle_rad": float(np.max(np.abs(eq[:, j]))),
                "rms_speed_rad_s": rv,
                "max_speed_rad_s": float(np.max(np.abs(ev[:, j]))),
                "relative_angle": rq / sq if sq > 0 else None,
                "relative_speed": rv / sv if sv > 0 else None,
            }
        )
    return {
        "starts": int(len(starts)),
        "horizon_cycles": int(horizon),
        "joints": joints,
        "t_s": t[starts].tolist(),
        "speed_error_rad_s": ev.tolist(),
    }


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else 0.0


# --- the whole validation --------------------------------------------------------------------------


def validate_model(
    log,
    robot_kind: str | None = None,
    horizon_s: float = HORIZON_S,
    progress: bool | None = None,
    t_from: float | None = None,
    t_to: float | None = None,
) -> tuple[dict, Replay]:
    """Validate a model against ``log`` (see the module docstring). Returns (result dict, replay).

    ``t_from``/``t_to`` (loop time, s) restrict it to the first tracking phase inside the window;
    a replay that starts inside a tracking phase starts the controller afresh there (integral 0)."""
    from .metrics import window

    config = log_config(log)
    rate = rate_of(log)
    model, described = model_under_test(config, robot_kind)
    if not (horizon_s > 0 and math.isfinite(horizon_s)):
        raise UsageError(f"--horizon {horizon_s}: must be a positive number of s")
    k0, k1, n_ranges = tracking_range(window(log.cycles, t_from, t_to))
    cyc = window(log.cycles, t_from, t_to)[k0:k1]
    if len(cyc) < 3:
        raise SepaError(f"the tracking phase has {len(cyc)} cycles: too short to validate a model against")
    warnings = list(log.warnings)
    if n_ranges > 1:
        warnings.append(f"the log has {n_ranges} tracking phases: the first ({len(cyc)} cycles) is replayed")
    replay = replay_closed_loop(cyc, config, model, rate, progress)
    closed = []
    for j in range(2):
        dq = replay.q[:, j] - cyc["q_raw_rad"][:, j]
        dv = replay.qd[:, j] - cyc["qd_rad_s"][:, j]
        dt = replay.tau[:, j] - cyc["tau_ctrl_nm"][:, j]
        closed.append(
            {
                "rms_angle_rad": _rms(dq),
                "max_angle_rad": float(np.max(np.abs(dq))),
                "rms_speed_rad_s": _rms(dv),
                "max_speed_rad_s": float(np.max(np.abs(dv))),
                "rms_torque_nm": _rms(dt),
                "max_torque_nm": float(np.max(np.abs(dt))),
            }
        )
    tau = applied_torques(cyc, config, model)
    speed = smoothed_speed(cyc, rate)
    step = config.sim.integrator_step_s
    one = prediction_errors(cyc, model, tau, speed, 1, MAX_ONE_STEP_STARTS, step, progress, "one-step")
    h = max(1, int(round(horizon_s * rate)))
    hor = prediction_errors(cyc, model, tau, speed, h, MAX_HORIZON_STARTS, step, progress, "horizon")
    for res, cycles_ahead in ((one, 1), (hor, h)):
        floors = noise_floors(cyc, rate, cycles_ahead)
        for j, m in enumerate(res["joints"]):
            m["noise_floor_speed_rad_s"] = floors["speed"][j]
            m["noise_floor_angle_rad"] = floors["angle"][j]
    result = {
        "log": str(log.paths[0]) if log.paths else None,
        "log_parts": [str(p) for p in log.paths],
        "model": {
            "described": described,
            "kind": model.kind,
            "a11": model.a11,
            "a22": model.a22,
            "a12": model.a12,
            "b": model.b,
            "gravity_nm": model.gravity_nm,
            "coulomb_nm": list(model.coulomb_nm),
            "viscous_nms": list(model.viscous_nms),
        },
        "controller": config.controller.name,
        "rate_hz": rate,
        "tracking": {"t_first_s": float(cyc["t_s"][0]), "t_last_s": float(cyc["t_s"][-1]), "cycles": int(len(cyc))},
        "closed_loop": {"joints": closed},
        "one_step": {k: v for k, v in one.items() if k not in ("t_s", "speed_error_rad_s")},
        "horizon": {"horizon_s": h / rate, **{k: v for k, v in hor.items() if k not in ("t_s", "speed_error_rad_s")}},
        "warnings": warnings,
    }
    result["_horizon_trace"] = {"t_s": hor["t_s"], "speed_error_rad_s": hor["speed_error_rad_s"]}
    return result, replay


def public(result: dict) -> dict:
    """The result without the private plotting traces (for JSON output)."""
    return {k: v for k, v in result.items() if not k.startswith("_")}


def format_text(result: dict) -> str:
    lines = [
        f"log:      {result['log']}",
        f"model:    {result['model']['described']}: a11 {result['model']['a11']:.5g}, a22 {result['model']['a22']:.5g}, "
        f"a12 {result['model']['a12']:.5g}, b {result['model']['b']:.5g} kg·m², f {result['model']['coulomb_nm']} N·m, "
        f"b_v {result['model']['viscous_nms']} N·m·s/rad",
        f"replayed: {result['controller']} at {result['rate_hz']:g} Hz over {result['tracking']['cycles']} tracking "
        f"cycles ({result['tracking']['t_first_s']:.3f} … {result['tracking']['t_last_s']:.3f} s)",
    ]
    for j, m in enumerate(result["closed_loop"]["joints"], 1):
        lines.append(
            f"closed loop, joint {j}: angle rms {m['rms_angle_rad']:.3e} max {m['max_angle_rad']:.3e} rad; "
            f"speed rms {m['rms_speed_rad_s']:.3e} max {m['max_speed_rad_s']:.3e} rad/s"
        )
    for key, name in (("one_step", "one step"), ("horizon", f"{result['horizon']['horizon_s'] * 1000:.0f} ms ahead")):
        for j, m in enumerate(result[key]["joints"], 1):
            rel = m["relative_speed"]
            lines.append(
                f"{name}, joint {j}: angle rms {m['rms_angle_rad']:.3e} max {m['max_angle_rad']:.3e} rad; speed rms "
                f"{m['rms_speed_rad_s']:.3e} max {m['max_speed_rad_s']:.3e} rad/s"
                + ("" if rel is None else f" ({100 * rel:.1f} % of the speed change)")
                + f"  [{result[key]['starts']} starts]"
            )
            lines.append(
                f"{' ' * len(name)}  sensor-noise floor: angle {m['noise_floor_angle_rad']:.1e} rad, "
                f"speed {m['noise_floor_speed_rad_s']:.1e} rad/s"
            )
    return "\n".join(lines)


def figure_validation(replay: Replay, result: dict):
    """Logged against model: angles, speeds, their difference, and the horizon prediction error."""
    from . import plots

    cycles = replay.cycles
    fig = plots.new_figure(11, 9)
    axes = fig.subplots(4, 2, sharex=True)
    t = replay.t_s
    for j in range(2):
        c = plots.JOINT_COLORS[j]
        plots._plot(axes[0, j], t, cycles["q_raw_rad"][:, j], color=c, lw=1.2, label="logged")
        plots._plot(axes[0, j], t, replay.q[:, j], color="k", lw=0.8, ls="--", label="model")
        plots._plot(axes[1, j], t, cycles["qd_rad_s"][:, j], color=c, lw=1.0, label="logged (filtered)")
        plots._plot(axes[1, j], t, replay.qd[:, j], color="k", lw=0.8, ls="--", label="model")
        plots._plot(
            axes[2, j], t, replay.q[:, j] - cycles["q_raw_rad"][:, j], color=c, lw=0.9, label="angle Δ, rad (left)"
        )
        axr = axes[2, j].twinx()
        plots._plot(
            axr, t, replay.qd[:, j] - cycles["qd_rad_s"][:, j], color="0.55", lw=0.6, label="speed Δ, rad/s (right)"
        )
        axr.set_ylabel("speed Δ, rad/s", fontsize=8)
        plots.twin_legend(axes[2, j], axr, fontsize=7, loc="upper left")
        tr = result["_horizon_trace"]
        if tr["t_s"]:
            axes[3, j].plot(tr["t_s"], np.asarray(tr["speed_error_rad_s"])[:, j], ".", ms=2, color=c)
        axes[0, j].set_title(f"joint {j + 1}")
        axes[0, j].set_ylabel("angle, rad")
        axes[1, j].set_ylabel("speed, rad/s")
        axes[2, j].set_ylabel("model − logged, rad")
        axes[3, j].set_ylabel(f"{result['horizon']['horizon_s'] * 1000:.0f} ms speed error, rad/s", fontsize=8)
        axes[3, j].set_xlabel("t, s")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
        plots._legend(axes[0, j], fontsize=7)
        plots._legend(axes[1, j], fontsize=7)
    fig.suptitle(f"Model validation: {result['model']['described']}")
    return fig
