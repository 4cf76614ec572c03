"""Least-squares identification of friction and an inertia scale from a logged run (``sepa identify``).

Per joint j, with the robot's nominal model (M̂, V̂, Ĝ of the logged configuration's ``[robot]``)::

    τ_j − (V̂_j + Ĝ_j)(q, q̇)  =  s·(M̂(q) q̈)_j  +  f_j sgn(q̇_j)  +  b_j q̇_j

five unknowns θ = (s, f1, f2, b1, b2), both joints' equations stacked.

Filtering — one zero-phase low-pass F applied to both sides of the equation. F is a Butterworth
low-pass of order :data:`FILTER_ORDER` at ``cutoff_hz`` (default :data:`CUTOFF_HZ`) run forwards
and backwards (``scipy.signal.sosfiltfilt``: no lag, twice the order). Because F is linear and
time-invariant it commutes with differentiation, so::

    F[τ − V̂ − Ĝ]  =  s·M̂(q) F[q̈]  +  f·F[sgn q̇]  +  b·F[q̇]

holds with F[q̈] = d²/dt² F[q] (central differences of the filtered angle) — the filter's own
attenuation cancels, whatever the cut-off; only M̂(q), which changes slowly, is taken outside
the filter. The Coulomb regressor is F[sgn q̇] itself: the sign of a lightly filtered speed
(:data:`SIGN_CUTOFF_FACTOR` × the cut-off, so reversal times are kept), then F. Near a reversal
the equation still holds but its friction term is only as good as the reversal's timing, so such
samples are excluded (below) and only F's far tails see reversals. Signals:

- τ: the logged motor torques (``tau_motor_nm``) mapped to generalised torques by the model's
  torque distribution. The torque of cycle k acts over [t_k, t_k+1) (zero-order hold): the
  regressors are taken at t_k+½ (mean of samples k and k+1).
- q̇, q̈ (``speed_source``): ``"pot"`` (default) — the potentiometer angle ``q_raw_rad``, filtered
  and differentiated once and twice; ``"tach"`` — the unfiltered tachometer speed ``qd_raw_rad_s``,
  filtered and differentiated once. Never the loop's Butterworth-filtered speed (``qd_rad_s``):
  its lag (1/(2π f_c) ≈ 8 ms at 20 Hz) puts part of the inertia torque into the viscous term. On
  the simulated rig the potentiometer route gives a q̈ about ten times less noisy than the
  tachometer route (its noise is white at the angle, the tachometer's at the speed), and its noise
  is independent of the tachometer noise that the controller feeds back into τ.
- Excluded: samples whose filter support (the span where F's impulse response holds 99.9 % of its
  energy: ±0.16 s at 5 Hz) contains a saturated output (``saturation_mask`` ≠ 0: the command is
  not what the motor delivered), disabled drives, a reversal of that joint's speed or a speed below
  ``min_speed_rad_s`` (there the friction is not f sgn q̇: it jumps, or stiction holds the joint),
  or the start or end of a uniformly sampled stretch (late cycles split stretches). A motion that
  reverses more often than every ~2 supports leaves nothing: raise the cut-off for it.

Errors-in-variables: noise in a regressor biases least squares towards zero. The noise variance
each filtered regressor carries is the white-noise level of its source signal (estimated from its
second differences, var(Δ²x)/6) times the energy of the linear operator that makes the regressor
(computed from its impulse response); it is subtracted from the normal equations (corrected least
squares). With the potentiometer route the correction is tiny; with the tachometer route it is not.

Confidence intervals: 95 % (±1.96 standard errors) from the residual covariance, estimated with
the Newey–West (Bartlett-weighted) autocovariance of the residuals up to two filter supports of
lag — filtering and the controller make neighbouring residuals correlated, and treating them as
independent would give intervals far too narrow.

Refusals (:class:`IdentificationRefused`, with every reason): too few moving samples per joint,
motion in one direction only, too narrow a speed range to separate Coulomb from viscous friction,
an ill-conditioned regression (condition number of the column-normalised regressor matrix), or an
inertia scale the data cannot pin down (its 95 % interval wider than ±25 %).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from sepa.errors import SepaError, UsageError

from .loading import log_config, rate_of

#: zero-phase low-pass: Butterworth order (doubled by the forward-backward pass) and cut-off, Hz
FILTER_ORDER = 2
CUTOFF_HZ = 5.0
#: the speed whose sign makes the Coulomb regressor F[sgn q̇] is filtered this many times higher
#: (the tails of F reach past the excluded reversals; a heavily filtered speed would put them late)
SIGN_CUTOFF_FACTOR = 4.0
#: speeds below this are excluded, rad/s
MIN_SPEED_RAD_S = 0.05

#: refusal thresholds
MIN_MOVING_SAMPLES = 500
MIN_DIRECTION_FRACTION = 0.1
MIN_SPEED_SPREAD = 0.05  # std(|q̇|)/mean(|q̇|) over the moving samples
MAX_CONDITION = 1000.0
MAX_RELATIVE_CI_S = 0.25
Z95 = 1.959963984540054
#: what q̇ and q̈ are derived from (module docstring)
SPEED_SOURCES = ("pot", "tach")
PARAM_NAMES = ("inertia_scale", "coulomb_nm_1", "coulomb_nm_2", "viscous_nms_1", "viscous_nms_2")


class IdentificationRefused(SepaError):
    """The log does not excite the robot enough to identify the parameters (reasons listed)."""

    def __init__(self, reasons: Sequence[str], result: dict):
        super().__init__("identification refused: " + "; ".join(reasons))
        self.reasons = list(reasons)
        self.result = result


def uniform_segments(t: np.ndarray, rate_hz: float, min_len: int) -> list[tuple[int, int]]:
    """[start, end) ranges where consecutive cycles are one nominal period apart (±10 %)."""
    if len(t) < 2:
        return []
    dt = np.diff(t)
    ok = np.abs(dt * rate_hz - 1.0) < 0.1
    d = np.diff(np.r_[False, ok, False].astype(np.int8))
    starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0] + 1  # end: one past the last cycle of the run
    return [(int(a), int(b)) for a, b in zip(starts, ends) if b - a >= min_len]


class ZeroPhaseFilter:
    """F: Butterworth low-pass run forwards and backwards (sosfiltfilt), and its support."""

    def __init__(self, cutoff_hz: float, rate_hz: float, order: int = FILTER_ORDER):
        from scipy.signal import butter

        if not (cutoff_hz > 0 and math.isfinite(cutoff_hz)) or cutoff_hz >= 0.5 * rate_hz:
            raise UsageError(
                f"--cutoff {cutoff_hz:g} Hz: must be positive and below half the log's rate ({0.5 * rate_hz:g} Hz)"
            )
        self.cutoff_hz, self.rate_hz, self.order = float(cutoff_hz), float(rate_hz), int(order)
        self.sos = butter(order, cutoff_hz, btype="low", output="sos", fs=rate_hz)
        n = int(8 * rate_hz / cutoff_hz) | 1
        h = self(np.r_[np.zeros(n // 2), 1.0, np.zeros(n // 2)])
        e = np.cumsum(h * h) / np.sum(h * h)
        lo, hi = int(np.searchsorted(e, 0.0005)), int(np.searchsorted(e, 0.9995))
        #: samples on either side of a sample that its filtered value depends on (99.9 % energy)
        self.half_support = max(n // 2 - lo, hi - n // 2, 1)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        from scipy.signal import sosfiltfilt

        return sosfiltfilt(self.sos, x, axis=0)


def _mid(x: np.ndarray) -> np.ndarray:
    """Values at k + 1/2: the mean of neighbours (n − 1 rows)."""
    return 0.5 * (x[:-1] + x[1:])


def _derivatives(x: np.ndarray, dt: float, n: int) -> list[np.ndarray]:
    """x and its first n derivatives by central differences (np.gradient), at the samples."""
    out = [x]
    for _ in range(n):
        out.append(np.gradient(out[-1], dt, axis=0))
    return out


def operator_noise_gain(filt: ZeroPhaseFilter, dt: float, derivs: int) -> float:
    """Energy Σ h² of the operator white noise → regressor (filter, ``derivs`` derivatives, k+½ mean):
    the regressor's noise variance is the source's white-noise variance times this."""
    n = 2 * filt.half_support + 64
    x = np.zeros(2 * n + 1)
    x[n] = 1.0
    h = _mid(_derivatives(filt(x), dt, derivs)[-1])
    return float(np.sum(h * h))


def white_noise_variance(x: np.ndarray) -> np.ndarray:
    """Per column: the white-noise variance of a smooth signal plus noise, var(Δ²x)/6."""
    if len(x) < 4:
        return np.zeros(x.shape[1])
    return np.var(np.diff(x, 2, axis=0), axis=0) / 6.0


def tach_noise(log, config=None) -> dict:
    """The tachometers' white-noise level at the A/D from a log (settable as ``sim.sensors.tach_noise_v``).

    From the logged unfiltered tachometer speeds (``qd_raw_rad_s``) converted back to volts with the
    log's ``signals.tach_rad_s_per_v``: σ² = var(Δ²x)/6 per channel (white noise plus a signal smooth
    at the sampling rate; the motion's own second difference is far below the noise at the rig's
    rates). What it measures is what reaches the A/D: the pickup after any analogue filter, plus the
    converter's quantisation (LSB²/12, (1.4 mV)² for 12 bits over ±10 V).
    """
    config = config if config is not None else log_config(log)
    cyc = log.cycles
    gains = np.abs(np.asarray(config.signals.tach_rad_s_per_v, dtype=float))
    speed = np.asarray(cyc["qd_raw_rad_s"], dtype=float) if len(cyc) else np.zeros((0, 2))
    sigma_rad_s = np.sqrt(white_noise_variance(speed)) if len(speed) >= 4 else np.zeros(2)
    sigma_v = sigma_rad_s / gains
    return {
        "rms_v": [float(x) for x in sigma_v],
        "rms_rad_s": [float(x) for x in sigma_rad_s],
        "samples": int(len(speed)),
        "method": "var(Δ²x)/6 of the unfiltered tachometer speed, in volts at the A/D",
    }


def _dilate(flag: np.ndarray, half: int) -> np.ndarray:
    """True wherever a True lies within ±half samples."""
    if not flag.any():
        return flag.copy()
    return np.convolve(flag.astype(float), np.ones(2 * half + 1), mode="same") > 0.5


def build_regression(
    log,
    config=None,
    cutoff_hz: float = CUTOFF_HZ,
    min_speed_rad_s: float = MIN_SPEED_RAD_S,
    model=None,
    speed_source: str = "pot",
) -> dict:
    """The regression data: rows of X (n, 5) and y (n,), each row's time index and joint and M̂ row,
    the noise variances of the q̈ and q̇ regressors, the exclusion counts and the moving speeds.
    ``model``: the base model (default: the nominal model of the logged robot)."""
    if speed_source not in SPEED_SOURCES:
        raise UsageError(f"--speed-source {speed_source!r}: expected one of {', '.join(SPEED_SOURCES)}")
    config = config if config is not None else log_config(log)
    model = model if model is not None else config.robot.build()
    rate = rate_of(log)
    dt = 1.0 / rate
    filt = ZeroPhaseFilter(cutoff_hz, rate)
    sign_filt = ZeroPhaseFilter(min(SIGN_CUTOFF_FACTOR * cutoff_hz, 0.4 * rate), rate)
    half = filt.half_support
    c = log.cycles
    nm = model.n_motors
    bmap = np.array([model.generalized_torques([1.0 if i == m else 0.0 for i in range(nm)]) for m in range(nm)]).T
    d0 = 0 if speed_source == "pot" else 1  # derivatives already in the source signal
    gain_v = operator_noise_gain(filt, dt, 1 - d0)
    gain_a = operator_noise_gain(filt, dt, 2 - d0)
    rows = {k: [] for k in ("x", "y", "t", "j", "m")}
    excl = {"disabled_or_saturated": 0, "slow_or_reversing": 0, "segment_ends": 0}
    noise_acc = np.zeros(2)
    noise_w = 0
    moving: list[list[np.ndarray]] = [[], []]
    time_index = 0
    for a, b in uniform_segments(c["t_s"], rate, 4 * half + 8):
        seg = c[a:b]
        n = len(seg)
        src = np.asarray(seg["q_raw_rad"] if speed_source == "pot" else seg["qd_raw_rad_s"], float)
        noise_acc += white_noise_variance(src) * n
        noise_w += n
        q_f = filt(np.asarray(seg["q_raw_rad"], float))
        if speed_source == "pot":
            _, v_f, a_f = _derivatives(q_f, dt, 2)
        else:
            v_f, a_f = _derivatives(filt(src), dt, 1)
        qm, vm, am = _mid(q_f), _mid(v_f), _mid(a_f)
        d = qm[:, 1] - qm[:, 0]
        cs = np.cos(d)
        # the known terms and the torque, both through F (the equation is filtered as a whole)
        q_l = np.asarray(seg["q_raw_rad"], float)
        vg_raw = np.stack(
            [
                -model.b * np.sin(q_l[:, 1] - q_l[:, 0]) * v_f[:, 1] ** 2 + model.gravity_nm * np.cos(q_l[:, 0]),
                model.b * np.sin(q_l[:, 1] - q_l[:, 0]) * v_f[:, 0] ** 2 + model.gravity_nm * np.cos(q_l[:, 1]),
            ],
            axis=1,
        )
        tau = np.asarray(seg["tau_motor_nm"][:, :nm], float) @ bmap.T
        y_all = filt(tau)[:-1] - _mid(filt(vg_raw))
        # Coulomb regressor F[sgn q̇]: the sign of a lightly filtered speed (crossing times kept), then F
        sgn_f = _mid(filt(np.sign(_derivatives(sign_filt(np.asarray(seg["q_raw_rad"], float)), dt, 1)[1])))
        m_a = np.stack(
            [model.a11 * am[:, 0] + model.a12 * cs * am[:, 1], model.a12 * cs * am[:, 0] + model.a22 * am[:, 1]], axis=1
        )
        bad = (seg["drive_enable"] == 0) | (seg["saturation_mask"] != 0)
        unusable = _dilate(bad, half + 1)[:-1]
        ends = np.zeros(n - 1, dtype=bool)
        ends[: half + 2] = True
        ends[-(half + 2) :] = True
        for j in range(2):
            # slow or reversing anywhere in the filter support: the friction there is not f sgn(q̇)
            slow_here = np.abs(v_f[:, j]) < min_speed_rad_s
            flip = np.r_[np.sign(v_f[1:, j]) != np.sign(v_f[:-1, j]), False]
            slow = _dilate(slow_here | flip, half + 1)[:-1]
            keep = ~unusable & ~slow & ~ends
            excl["segment_ends"] += int(np.count_nonzero(ends))
            excl["disabled_or_saturated"] += int(np.count_nonzero(unusable & ~ends))
            excl["slow_or_reversing"] += int(np.count_nonzero(slow & ~unusable & ~ends))
            idx = np.nonzero(keep)[0]
            x = np.zeros((len(idx), 5))
            x[:, 0] = m_a[idx, j]
            x[:, 1 + j] = sgn_f[idx, j]
            x[:, 3 + j] = vm[idx, j]
            m_row = np.zeros((len(idx), 2))  # row j of M̂ at each sample (for the noise correction)
            m_row[:, j] = model.a11 if j == 0 else model.a22
            m_row[:, 1 - j] = model.a12 * cs[idx]
            rows["x"].append(x)
            rows["y"].append(y_all[idx, j])
            rows["t"].append(idx + time_index)
            rows["j"].append(np.full(len(idx), j))
            rows["m"].append(m_row)
            moving[j].append(vm[idx, j])
        time_index += n
    cat = {k: (np.concatenate(v) if v else None) for k, v in rows.items()}
    X = cat["x"] if cat["x"] is not None else np.zeros((0, 5))
    Y = cat["y"] if cat["y"] is not None else np.zeros(0)
    T = cat["t"] if cat["t"] is not None else np.zeros(0, int)
    J = cat["j"] if cat["j"] is not None else np.zeros(0, int)
    Mr = cat["m"] if cat["m"] is not None else np.zeros((0, 2))
    order = np.lexsort((J, T))
    sigma2 = noise_acc / noise_w if noise_w else np.zeros(2)
    return {
        "X": X[order],
        "y": Y[order],
        "t_index": T[order],
        "joint": J[order],
        "m_row": Mr[order],
        "half_support": half,
        "filter": filt,
        "rate_hz": rate,
        "accel_noise_var": sigma2 * gain_a,
        "speed_noise_var": sigma2 * gain_v,
        "signal_noise": np.sqrt(sigma2).tolist(),
        "speed_source": speed_source,
        "excluded": excl,
        "moving": [np.concatenate(m) if m else np.zeros(0) for m in moving],
        "time_samples": time_index,
        "model": model,
    }


def _hac_covariance(X: np.ndarray, e: np.ndarray, t_index: np.ndarray, lag: int, A_inv: np.ndarray) -> np.ndarray:
    """Newey–West covariance of the estimate: A⁻¹ S A⁻¹ with S = Σ_{|l| ≤ lag} (1 − |l|/(lag+1)) Γ_l, the
    Bartlett-weighted autocovariances (in time; both joints' rows of one instant summed) of
    g_t = Σ x e. The autocovariances come from one FFT per column (any log length, any lag)."""
    n_t = int(t_index.max()) + 1 if len(t_index) else 0
    p = X.shape[1]
    g = np.zeros((n_t, p))
    np.add.at(g, t_index, X * e[:, None])
    lag = min(lag, max(n_t - 1, 0))
    nfft = 1 << int(np.ceil(np.log2(max(2 * n_t, 2))))
    G = np.fft.rfft(g, n=nfft, axis=0)
    w = 1.0 - np.arange(1, lag + 1) / (lag + 1.0)
    S = np.zeros((p, p))
    for i in range(p):
        for k in range(i, p):
            c = np.fft.irfft(G[:, i] * np.conj(G[:, k]), n=nfft)  # c[l] = Σ_t g_i[t + l] g_k[t]
            pos, neg = c[1 : lag + 1], c[::-1][:lag]  # lags +1…+lag and −1…−lag
            S[i, k] = S[k, i] = c[0] + float(np.sum(w * (pos + neg)))
    return A_inv @ S @ A_inv


def identify(
    log,
    config=None,
    cutoff_hz: float = CUTOFF_HZ,
    min_speed_rad_s: float = MIN_SPEED_RAD_S,
    eiv_correction: bool = True,
    speed_source: str = "pot",
) -> dict:
    """Identify (s, f1, f2, b1, b2) from ``log`` (see the module docstring). Raises
    :class:`IdentificationRefused` (with the result so far) when the excitation is insufficient."""
    config = config if config is not None else log_config(log)
    data = build_regression(log, config, cutoff_hz, min_speed_rad_s, speed_source=speed_source)
    X, y, model = data["X"], data["y"], data["model"]
    reasons: list[str] = []
    excitation = []
    for j in range(2):
        v = data["moving"][j]
        n = len(v)
        pos, neg = int(np.count_nonzero(v > 0)), int(np.count_nonzero(v < 0))
        av = np.abs(v)
        spread = float(np.std(av) / np.mean(av)) if n else 0.0
        excitation.append(
            {
                "moving_samples": n,
                "positive": pos,
                "negative": neg,
                "speed_p5_rad_s": float(np.percentile(av, 5)) if n else 0.0,
                "speed_p95_rad_s": float(np.percentile(av, 95)) if n else 0.0,
                "speed_spread": spread,
            }
        )
        if n < MIN_MOVING_SAMPLES:
            reasons.append(
                f"joint {j + 1}: {n} usable moving samples, at least {MIN_MOVING_SAMPLES} needed "
                f"(|q̇| ≥ {min_speed_rad_s:g} rad/s, not saturated, drives enabled)"
            )
            continue
        if min(pos, neg) < MIN_DIRECTION_FRACTION * n:
            reasons.append(
                f"joint {j + 1} moved in one direction only ({pos} samples forward, {neg} backward): "
                "Coulomb friction cannot be told from an offset"
            )
        if spread < MIN_SPEED_SPREAD:
            reasons.append(
                f"joint {j + 1}: speed range too narrow (std/mean of |q̇| = {spread:.3f} < "
                f"{MIN_SPEED_SPREAD}): Coulomb and viscous friction cannot be separated"
            )
    result: dict = {
        "log": str(log.paths[0]) if log.paths else None,
        "model": {
            "kind": model.kind,
            "a11": model.a11,
            "a22": model.a22,
            "a12": model.a12,
            "b": model.b,
            "gravity_nm": model.gravity_nm,
        },
        "filtering": {
            "method": "Butterworth low-pass, forward-backward (zero phase), both sides of the equation",
            "order": FILTER_ORDER,
            "cutoff_hz": cutoff_hz,
            "support_s": 2 * data["half_support"] / data["rate_hz"],
            "speed_source": {
                "pot": "q_raw_rad (potentiometer), differentiated",
                "tach": "qd_raw_rad_s (tachometer, unfiltered)",
            }[speed_source],
            "signal_noise_rms": data["signal_noise"],
            "errors_in_variables_correction": eiv_correction,
        },
        "samples": {"time_samples": data["time_samples"], "rows": int(len(y)), "excluded": data["excluded"]},
        "excitation": {"joints": excitation},
        "tach_noise": tach_noise(log, config),
        "refused": False,
        "reasons": [],
    }
    if len(y) < 5:
        reasons.append(f"only {len(y)} usable equations")
        result.update(refused=True, reasons=reasons)
        raise IdentificationRefused(reasons, result)
    scale = np.sqrt(np.sum(X * X, axis=0))
    scale[scale == 0.0] = 1.0
    Xn = X / scale
    cond = float(np.linalg.cond(Xn))
    result["fit"] = {"condition_number": cond}
    if not math.isfinite(cond) or cond > MAX_CONDITION:
        reasons.append(
            f"the regression is ill-conditioned (condition number {cond:.3g} > {MAX_CONDITION:g}): "
            "the motion does not separate inertia, Coulomb and viscous friction"
        )
    if reasons:
        result.update(refused=True, reasons=reasons)
        raise IdentificationRefused(reasons, result)
    A = X.T @ X
    if eiv_correction:
        A = A - noise_correction(data)
    A_inv = np.linalg.inv(A)
    theta = A_inv @ (X.T @ y)
    e = y - X @ theta
    lag = 4 * data["half_support"]
    cov = _hac_covariance(X, e, data["t_index"], lag, A_inv)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    result["fit"].update(
        {
            "rms_residual_nm": float(np.sqrt(np.mean(e * e))),
            "r2": 1.0 - float(np.sum(e * e)) / ss_tot if ss_tot > 0 else None,
            "hac_lag_cycles": lag,
        }
    )

    def est(i: int) -> dict:
        return {
            "value": float(theta[i]),
            "se": float(se[i]),
            "ci95": [float(theta[i] - Z95 * se[i]), float(theta[i] + Z95 * se[i])],
        }

    result["parameters"] = {"inertia_scale": est(0), "coulomb_nm": [est(1), est(2)], "viscous_nms": [est(3), est(4)]}
    s = theta[0]
    if not s > 0 or Z95 * se[0] > MAX_RELATIVE_CI_S * abs(s):
        reasons.append(
            f"the inertia scale is not determined by the data (s = {s:.3g} ± {Z95 * se[0]:.2g}): "
            "not enough acceleration in the motion"
        )
        result.update(refused=True, reasons=reasons)
        raise IdentificationRefused(reasons, result)
    return result


def noise_correction(data: dict) -> np.ndarray:
    """The noise part of XᵀX (5×5, diagonal): Σ over rows of the variance the sensor noise adds to
    the s-column (M̂ n_q̈)_j = M̂_j1 n1 + M̂_j2 n2 and to the viscous columns (n_q̇)."""
    out = np.zeros((5, 5))
    m, joint = data["m_row"], data["joint"]
    va, vv = data["accel_noise_var"], data["speed_noise_var"]
    out[0, 0] = float(np.sum(m[:, 0] ** 2 * va[0] + m[:, 1] ** 2 * va[1]))
    for j in range(2):
        out[3 + j, 3 + j] = float(np.count_nonzero(joint == j) * vv[j])
    return out


def config_fragment(result: dict, source: str) -> str:
    """A TOML ``[controller.model]`` table with the identified values (coefficient form): the
    nominal inertia coefficients scaled by s (and b with them, keeping a12 = b), the identified
    Coulomb and viscous friction (negative estimates clamped to 0). Replace the configuration's
    ``[controller.model]`` table with it."""
    p = result["parameters"]
    m = result["model"]
    s = p["inertia_scale"]["value"]
    f = [max(0.0, x["value"]) for x in p["coulomb_nm"]]
    b = [max(0.0, x["value"]) for x in p["viscous_nms"]]

    def ci(x: dict) -> str:
        return f"{x['value']:.6g} (95 % CI {x['ci95'][0]:.6g} … {x['ci95'][1]:.6g})"

    tn = result.get("tach_noise", {}).get("rms_v", [0.0, 0.0])

    lines = [
        f"# Identified by `sepa identify` from {source}",
        f"# inertia scale s = {ci(p['inertia_scale'])} applied to the nominal {m['kind']} model",
        f"# Coulomb friction, N·m: {ci(p['coulomb_nm'][0])}; {ci(p['coulomb_nm'][1])}",
        f"# viscous friction, N·m·s/rad: {ci(p['viscous_nms'][0])}; {ci(p['viscous_nms'][1])}",
        f"# fit: {result['samples']['rows']} equations, RMS residual {result['fit']['rms_residual_nm']:.4g} N·m, "
        f"condition number {result['fit']['condition_number']:.3g}",
        f"# tachometer noise at the A/D, V RMS: {tn[0]:.4g}, {tn[1]:.4g} — for the simulator "
        f"`--set sim.sensors.tach_noise_v={max(tn):.4g}`",
        "# Replaces the configuration's [controller.model] table.",
        "[controller.model]",
        'form = "coefficients"',
        "",
        "[controller.model.coefficients]",
        f"a11 = {s * m['a11']!r}",
        f"a22 = {s * m['a22']!r}",
        f"a12 = {s * m['a12']!r}",
        f"b = {s * m['b']!r}",
        f"gravity_nm = {m['gravity_nm']!r}",
        f"coulomb_nm = [{f[0]!r}, {f[1]!r}]",
        f"viscous_nms = [{b[0]!r}, {b[1]!r}]",
    ]
    return "\n".join(lines) + "\n"


def write_config(result: dict, log, out: Path | str, config: Path | str | None = None) -> str:
    """Write ``out``, a configuration `sepa run` and `sepa check-config` accept, with the identified
    ``[controller.model]`` (:func:`config_fragment`), and return what it was built from.

    ``config`` given: that file with its ``[controller.model]`` table replaced and every other
    line, comment included, as it was. Else a complete file: the run's own resolved configuration
    (from the log) with the identified model; the embedded default when the log carries none. The
    result is read back with :func:`sepa.config.load_config` before it replaces ``out``; a result
    that does not load, or whose estimate is not the identified one, is not written (SepaError)."""
    import json
    import os
    import tomllib

    from sepa.analysis import config_write
    from sepa.analysis.loading import log_config_json
    from sepa.config import embedded_default_text, load_config, read_config_text

    out = Path(out)
    fragment = config_fragment(result, ", ".join(str(p) for p in log.paths))
    model = tomllib.loads(fragment)["controller"]["model"]
    resolved = None if config is not None else log_config_json(log)
    if config is not None:
        base = f"{config} with the identified [controller.model]"
        text = config_write.replace_table(read_config_text(config), ("controller", "model"), fragment)
    elif resolved is not None:
        data = json.loads(resolved)
        data["controller"]["model"] = model
        base = "the run's configuration (from the log) with the identified [controller.model]"
        comments = [ln for ln in fragment.splitlines() if ln.startswith("#") and "Replaces" not in ln]
        header = "# A complete sepa configuration: the run's own, as the log recorded it resolved.\n" + "\n".join(
            comments
        )
        text = config_write.dumps(data, header + "\n")
    else:
        base = "the embedded default with the identified [controller.model] (the log carries no configuration)"
        text = config_write.replace_table(embedded_default_text(), ("controller", "model"), fragment)
    tmp = out.with_name(f".{out.name}.identify-{os.getpid()}")
    try:
        try:
            tmp.write_text(text)
        except OSError as exc:
            raise SepaError(f"--write-config {out}: cannot write: {exc.strerror}") from None
        try:
            loaded = load_config(tmp)
        except SepaError as exc:
            raise SepaError(f"--write-config {out}: the written configuration does not load: {exc}") from None
        if loaded.config.controller.model.model_dump(mode="json") != _model_as_loaded(model):
            raise SepaError(f"--write-config {out}: the written configuration does not hold the identified model")
        if resolved is not None:
            want = json.loads(resolved)
            want["controller"]["model"] = loaded.config.controller.model.model_dump(mode="json")
            if loaded.config.model_dump(mode="json") != want:
                raise SepaError(f"--write-config {out}: the written configuration differs from the run's")
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return base


def _model_as_loaded(model: dict) -> dict:
    """The ``[controller.model]`` table as the configuration validates it (defaults filled in)."""
    from sepa.config import EstimateParams

    return EstimateParams.model_validate(model).model_dump(mode="json")


def format_text(result: dict) -> str:
    p = result["parameters"]

    def line(name: str, x: dict, unit: str) -> str:
        return f"{name:<26} {x['value']:.5g} {unit}  ± {x['ci95'][1] - x['value']:.2g}  (95 % CI {x['ci95'][0]:.5g} … {x['ci95'][1]:.5g})"

    out = [
        f"log:      {result['log']}",
        f"model:    nominal {result['model']['kind']}; {result['samples']['rows']} equations from "
        f"{result['samples']['time_samples']} cycles; RMS residual {result['fit']['rms_residual_nm']:.4g} N·m; "
        f"condition number {result['fit']['condition_number']:.3g}",
        line("inertia scale s", p["inertia_scale"], ""),
        line("Coulomb friction joint 1", p["coulomb_nm"][0], "N·m"),
        line("Coulomb friction joint 2", p["coulomb_nm"][1], "N·m"),
        line("viscous friction joint 1", p["viscous_nms"][0], "N·m·s/rad"),
        line("viscous friction joint 2", p["viscous_nms"][1], "N·m·s/rad"),
    ]
    tn = result.get("tach_noise")
    if tn:
        out.append(
            f"{'tachometer noise at A/D':<26} {tn['rms_v'][0] * 1e3:.3g} / {tn['rms_v'][1] * 1e3:.3g} mV RMS "
            f"(sim.sensors.tach_noise_v)"
        )
    return "\n".join(out)
