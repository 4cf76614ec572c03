"""Tests of sepa.signals: calibration, Butterworth filtering, plausibility faults."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.signal import sosfilt, sosfilt_zi, sosfreqz

from sepa.errors import UsageError
from sepa.signals import (
    FAULT_BITS,
    ButterworthLowpass,
    SignalConditioner,
    SignalParams,
    TachCheckParams,
    fault_names,
)

LSB_V = 20.0 / 4096  # 12-bit card on ±10 V


def volts(p1=0.0, p2=0.0, t1=0.0, t2=0.0, n=8):
    v = np.zeros(n)
    v[:4] = (p1, p2, t1, t2)
    return v


def steady_gain(filt: ButterworthLowpass, f_hz: float, rate_hz: float, periods: int = 40) -> float:
    """Amplitude gain of the per-cycle recursion for a sine at f_hz (least-squares fit of the
    last half of the response)."""
    n = int(round(periods * rate_hz / f_hz))
    t = np.arange(n) / rate_hz
    x = np.sin(2 * math.pi * f_hz * t)
    filt.reset(0.0)
    y = np.array([filt.step(float(v)) for v in x])
    k = n // 2
    basis = np.column_stack([np.sin(2 * math.pi * f_hz * t[k:]), np.cos(2 * math.pi * f_hz * t[k:])])
    coef, *_ = np.linalg.lstsq(basis, y[k:], rcond=None)
    return float(np.hypot(*coef))


# --- parameters ----------------------------------------------------------------------------------
def test_defaults_are_the_spec_rig_values():
    p = SignalParams()
    assert p.pot_rad_per_v == (0.2967, 0.2967)
    assert p.pot_center_rad == (math.pi / 2, math.pi)
    assert p.tach_rad_s_per_v == (7.48, 7.48)
    assert p.pot_channels == (0, 1) and p.tach_channels == (2, 3)
    assert p.tach_filter_order == 1 and p.tach_cutoff_hz == 50.0
    assert p.position_cutoff_hz is None


def test_params_refuse_unknown_keys_and_bad_channel_maps():
    with pytest.raises(ValidationError, match="extra"):
        SignalParams(tach_cutof_hz=20)
    with pytest.raises(ValidationError, match="four different inputs"):
        SignalParams(pot_channels=(0, 1), tach_channels=(1, 3))
    with pytest.raises(ValidationError, match="pot_rad_per_v"):
        SignalParams(pot_rad_per_v=(0.0, 0.3))
    with pytest.raises(ValidationError, match="open_tach_max_rad_s"):
        TachCheckParams(min_pot_speed_rad_s=0.1, open_tach_max_rad_s=0.2)


# --- calibration ---------------------------------------------------------------------------------
def test_calibration_of_known_volts():
    p = SignalParams(
        pot_rad_per_v=(0.3, -0.25),
        pot_center_rad=(1.0, 2.0),
        tach_rad_s_per_v=(7.0, 8.0),
        tach_sign=(1, -1),
        pot_channels=(4, 5),
        tach_channels=(0, 7),
    )
    sc = SignalConditioner(p, 1000.0)
    v = np.zeros(8)
    v[4], v[5], v[0], v[7] = 2.0, -4.0, 0.5, 0.25
    s = sc.process(0.0, v, 1)
    assert s.q_raw == pytest.approx([1.0 + 0.3 * 2.0, 2.0 + 0.25 * 4.0], abs=1e-12)
    assert s.qd_raw == pytest.approx([7.0 * 0.5, -8.0 * 0.25], abs=1e-12)
    assert s.q == pytest.approx(s.q_raw, abs=1e-12)  # no position filter: q = q_raw
    assert s.qd == pytest.approx(s.qd_raw, abs=1e-12)  # started at steady state
    assert s.fault_mask == 0 and s.ok


def test_default_calibration_maps_zero_volts_to_the_centres():
    s = SignalConditioner(SignalParams(), 200.0).process(0.0, volts(0.0, 0.0, 1.0, -1.0), 1)
    assert s.q_raw == pytest.approx([math.pi / 2, math.pi])
    assert s.qd_raw == pytest.approx([7.48, -7.48])


def test_too_few_inputs_is_refused_naming_the_keys():
    sc = SignalConditioner(SignalParams(tach_channels=(2, 6)), 200.0)
    with pytest.raises(UsageError, match=r"signals.tach_channels.*input 6.*only 4"):
        sc.check_inputs(4)
    with pytest.raises(UsageError, match="input 6"):
        sc.process(0.0, np.zeros(4), 1)
    sc.check_inputs(8)


# --- the filter ----------------------------------------------------------------------------------
@pytest.mark.parametrize("order", [1, 2])
def test_frequency_response_is_butterworth(order):
    rate, fc = 1000.0, 50.0
    f = ButterworthLowpass(order, fc, rate)
    # −3 dB at the cut-off (bilinear design with pre-warping: exact at fc)
    assert steady_gain(f, fc, rate) == pytest.approx(1 / math.sqrt(2), rel=0.01)
    # well below the cut-off the digital filter follows the analog Butterworth magnitude
    for fr in (fc / 4, fc / 2):
        analog = 1 / math.sqrt(1 + (fr / fc) ** (2 * order))
        assert steady_gain(f, fr, rate) == pytest.approx(analog, rel=0.01)
    # above: the exact digital response of the design
    for fr in (2 * fc, 4 * fc):
        _, h = sosfreqz(f.sos, worN=[fr], fs=rate)
        assert steady_gain(f, fr, rate) == pytest.approx(abs(h[0]), rel=0.01)
    # the order shows in the roll-off: at 4 fc order 2 attenuates much more than order 1
    assert steady_gain(f, 4 * fc, rate) < (0.3 if order == 1 else 0.07)


def test_tach_channel_of_the_conditioner_is_minus_3_db_at_its_cutoff():
    rate, fc = 500.0, 20.0
    sc = SignalConditioner(SignalParams(tach_cutoff_hz=fc), rate)
    n = int(40 * rate / fc)
    t = np.arange(n) / rate
    x = np.sin(2 * math.pi * fc * t)
    qd = np.empty(n)
    for i in range(n):
        qd[i] = sc.process(t[i], volts(t1=x[i]), i + 1).qd[0]
    k = n // 2
    basis = np.column_stack([np.sin(2 * math.pi * fc * t[k:]), np.cos(2 * math.pi * fc * t[k:])])
    coef, *_ = np.linalg.lstsq(basis, qd[k:], rcond=None)
    assert np.hypot(*coef) == pytest.approx(7.48 / math.sqrt(2), rel=0.01)


def test_no_start_transient_for_a_constant_input():
    p = SignalParams(position_cutoff_hz=5.0, position_filter_order=2, tach_filter_order=2, tach_cutoff_hz=20.0)
    sc = SignalConditioner(p, 200.0)
    v = volts(1.234, -2.5, 0.4, -0.3)
    first = None
    for i in range(50):
        s = sc.process(i / 200.0, v + 0.0, i + 1)  # counter advances: not stale
        first = first or s
        assert s.q == pytest.approx(s.q_raw, abs=1e-12)
        assert s.qd == pytest.approx(s.qd_raw, abs=1e-12)
    assert first.qd == pytest.approx([0.4 * 7.48, -0.3 * 7.48], abs=1e-12)


def test_filter_state_carried_across_cycles_equals_sosfilt_over_the_whole_sequence():
    rate = 1000.0
    rng = np.random.default_rng(7)
    x = np.cumsum(rng.normal(0, 0.1, 3000)) + rng.normal(0, 0.5, 3000)
    for order in (1, 2, 3, 4):
        f = ButterworthLowpass(order, 40.0, rate)
        f.reset(x[0])
        y = np.array([f.step(float(v)) for v in x])
        ref = sosfilt(f.sos, x, zi=sosfilt_zi(f.sos) * x[0])[0]
        np.testing.assert_allclose(y, ref, rtol=0, atol=1e-11)
    # the same through the conditioner's tach and position channels
    p = SignalParams(tach_filter_order=2, tach_cutoff_hz=30.0, position_cutoff_hz=12.0)
    sc = SignalConditioner(p, rate)
    vt = np.clip(x / 10, -5, 5)
    vp = np.clip(x / 20, -5, 5)
    qd, q = [], []
    for i in range(x.size):
        s = sc.process(i / rate, volts(vp[i], 0.0, vt[i], 0.0), i + 1)
        qd.append(s.qd[0])
        q.append(s.q[0])
    tach_sos = ButterworthLowpass(2, 30.0, rate).sos
    w = 7.48 * vt
    np.testing.assert_allclose(qd, sosfilt(tach_sos, w, zi=sosfilt_zi(tach_sos) * w[0])[0], atol=1e-10)
    pos_sos = ButterworthLowpass(1, 12.0, rate).sos
    qr = math.pi / 2 + 0.2967 * vp
    np.testing.assert_allclose(q, sosfilt(pos_sos, qr, zi=sosfilt_zi(pos_sos) * qr[0])[0], atol=1e-10)


def test_cutoff_at_or_above_nyquist_is_refused_with_key_and_numbers():
    with pytest.raises(UsageError) as exc:
        SignalConditioner(SignalParams(tach_cutoff_hz=50.0), 100.0)
    msg = str(exc.value)
    assert "signals.tach_cutoff_hz" in msg and "50 Hz" in msg and "100 Hz" in msg
    with pytest.raises(UsageError, match="signals.tach_cutoff_hz = 60 Hz"):
        SignalConditioner(SignalParams(tach_cutoff_hz=60.0), 100.0)
    with pytest.raises(UsageError, match="signals.position_cutoff_hz"):
        SignalConditioner(SignalParams(tach_cutoff_hz=20.0, position_cutoff_hz=100.0), 200.0)
    with pytest.raises(UsageError, match="signals.pot_speed_cutoff_hz"):
        SignalConditioner(SignalParams(tach_cutoff_hz=5.0, pot_speed_cutoff_hz=10.0), 20.0)
    sc = SignalConditioner(SignalParams(tach_cutoff_hz=45.0), 100.0)  # just below: accepted
    assert sc._tach_f[0].cutoff_hz == 45.0


def test_reset_restarts_filters_from_a_sample():
    sc = SignalConditioner(SignalParams(tach_cutoff_hz=5.0), 1000.0)
    for i in range(100):
        sc.process(i / 1000, volts(t1=1.0), i + 1)
    s = sc.process(0.1, volts(t1=-1.0), 101)
    assert s.qd[0] > 5.0  # still near the old speed: a slow filter
    sc.reset(volts(t1=-1.0))
    s = sc.process(0.101, volts(t1=-1.0), 102)
    assert s.qd[0] == pytest.approx(-7.48, abs=1e-12)


# --- plausibility --------------------------------------------------------------------------------
def run(sc, samples, t0=0.0, counter0=1, rate=1000.0):
    out = []
    for i, v in enumerate(samples):
        out.append(sc.process(t0 + i / rate, v, counter0 + i))
    return out


def test_open_wiper_at_either_rail_names_the_joint_immediately():
    sc = SignalConditioner(SignalParams(), 1000.0)
    ok = sc.process(0.0, volts(1.0, 1.0), 1)
    assert ok.fault_mask == 0
    s = sc.process(0.001, volts(1.0, -9.99), 2)
    assert s.fault_names == ["open_wiper_2"]
    s = sc.process(0.002, volts(9.95, 1.0), 3)
    assert s.fault_names == ["open_wiper_1"]
    # the filtered angle holds its last good value; the raw one shows the reading
    assert s.q[0] == pytest.approx(ok.q[0]) and s.q_raw[0] == pytest.approx(math.pi / 2 + 0.2967 * 9.95)
    assert sc.process(0.003, volts(9.94, 1.0), 4).fault_mask == 0  # just inside the rail


def test_nan_and_out_of_range_inputs_and_recovery():
    sc = SignalConditioner(SignalParams(position_cutoff_hz=20.0), 1000.0)
    sc.process(0.0, volts(1.0, 1.0, 0.1, 0.1), 1)
    s = sc.process(0.001, volts(1.0, math.nan, 0.1, 0.1), 2)
    assert s.fault_names == ["nan_input"] and math.isnan(s.q_raw[1]) and math.isfinite(s.q[1])
    s = sc.process(0.002, volts(1.0, 1.0, math.inf, 0.1), 3)
    assert s.fault_names == ["nan_input"]
    s = sc.process(0.003, volts(1.0, 1.0, 0.1, 10.5), 4)
    assert s.fault_names == ["out_of_range"]
    s = sc.process(0.004, volts(1.0, 1.0, 9.96, 0.1), 5)  # a tach at the rail is a clipped reading
    assert s.fault_names == ["out_of_range"]
    s = sc.process(0.005, volts(1.0, 1.0, 0.1, 0.1), 6)
    assert s.fault_mask == 0 and np.all(np.isfinite(s.q)) and np.all(np.isfinite(s.qd))
    assert s.qd == pytest.approx([0.748, 0.748], abs=1e-9)  # the filters were never poisoned


def test_stale_by_sample_counter_after_k_repeats():
    sc = SignalConditioner(SignalParams(stale_cycles=3), 1000.0)
    rng = np.random.default_rng(3)
    for i in range(5):
        assert sc.process(i / 1000, volts(*rng.normal(0, 0.01, 4)), 10 + i).fault_mask == 0
    # the counter stops while the volts still change (a driver re-delivering its buffer)
    flags = [sc.process((5 + i) / 1000, volts(*rng.normal(0, 0.01, 4)), 14).fault_mask for i in range(4)]
    assert [bool(f & FAULT_BITS["stale"]) for f in flags] == [False, False, True, True]
    assert sc.process(0.01, volts(*rng.normal(0, 0.01, 4)), 15).fault_mask == 0


def test_stale_by_identical_volts_without_a_counter():
    sc = SignalConditioner(SignalParams(stale_cycles=4), 1000.0)
    v = volts(0.5, 0.6, 0.01, 0.02)
    flags = [sc.process(i / 1000, v, 0).fault_mask for i in range(6)]
    assert [bool(f & FAULT_BITS["stale"]) for f in flags] == [False, False, False, False, True, True]
    # once the counter is seen advancing it is the rule: identical volts are fine then
    sc = SignalConditioner(SignalParams(stale_cycles=2), 1000.0)
    assert all(sc.process(i / 1000, v, i + 1).fault_mask == 0 for i in range(10))


def moving_sensor_volts(n, rate, omega, rng, tach_scale=1.0, still_s=0.0, pot_noise_v=0.002, tach_noise_v=0.03):
    """Seeded noisy pot and tach volts of both joints following a sine (after still_s at rest),
    quantised to the 12-bit card."""
    t = np.arange(n) / rate
    ts = np.maximum(t - still_s, 0.0)
    q = (math.pi / 4) * (1 - np.cos(omega * ts))  # relative to the calibration centre
    qd = (math.pi / 4) * omega * np.sin(omega * ts)
    vp = q / 0.2967 + rng.normal(0, pot_noise_v, (2, n))
    vt = tach_scale * qd / 7.48 + rng.normal(0, tach_noise_v, (2, n))
    vp, vt = np.round(vp / LSB_V) * LSB_V, np.round(vt / LSB_V) * LSB_V
    return t, vp, vt, qd


@pytest.mark.parametrize("rate,omega", [(1000.0, math.pi / 2), (100.0, math.pi / 4), (200.0, 3.0)])
def test_clean_noisy_moving_data_raises_no_fault(rate, omega):
    n = 10_000
    rng = np.random.default_rng(int(rate) + 11)
    p = SignalParams(tach_cutoff_hz=min(50.0, 0.4 * rate))
    sc = SignalConditioner(p, rate)
    t, vp, vt, qd = moving_sensor_volts(n, rate, omega, rng, still_s=n / rate / 4)
    mask = 0
    moving_checked = 0
    for i in range(n):
        s = sc.process(t[i], volts(vp[0, i], vp[1, i], vt[0, i], vt[1, i]), i + 1)
        mask |= s.fault_mask
        moving_checked += abs(s.pot_speed[0]) > p.tach_check.min_pot_speed_rad_s
    assert mask == 0, fault_names(mask)
    assert moving_checked > n // 10  # the cross-check really was active for a good part of the run


def test_open_tach_is_a_fault_only_while_the_pot_moves():
    rate = 1000.0
    p = SignalParams()
    n_persist = p.tach_check.persist_cycles
    rng = np.random.default_rng(5)
    # standstill, tach 0 V (plus card noise): never a fault
    sc = SignalConditioner(p, rate)
    t, vp, vt, _ = moving_sensor_volts(5000, rate, 1.0, rng, still_s=100.0)  # never starts moving
    vt0 = np.round(rng.normal(0, 0.003, (2, 5000)) / LSB_V) * LSB_V
    assert all(
        sc.process(t[i], volts(vp[0, i], vp[1, i], vt0[0, i], vt0[1, i]), i + 1).fault_mask == 0 for i in range(5000)
    )
    # moving pot with the same dead tach: open_tach on both joints
    sc = SignalConditioner(p, rate)
    t, vp, _, qd = moving_sensor_volts(5000, rate, 2.0, rng)
    flags = [sc.process(t[i], volts(vp[0, i], vp[1, i], vt0[0, i], vt0[1, i]), i + 1).fault_mask for i in range(5000)]
    first = next(i for i, f in enumerate(flags) if f)
    assert fault_names(flags[first]) in (["open_tach_1"], ["open_tach_2"], ["open_tach_1", "open_tach_2"])
    assert all(not (f & (FAULT_BITS["tach_mismatch_1"] | FAULT_BITS["tach_mismatch_2"])) for f in flags)
    assert any(f & FAULT_BITS["open_tach_1"] and f & FAULT_BITS["open_tach_2"] for f in flags)
    # it took persist_cycles of a clearly moving pot: the speed had to pass the threshold first
    assert first >= n_persist
    assert np.max(np.abs(qd[: first - n_persist + 1])) > p.tach_check.min_pot_speed_rad_s


def test_open_tach_on_one_joint_only_names_that_joint():
    rate = 500.0
    sc = SignalConditioner(SignalParams(), rate)
    t, vp, vt, _ = moving_sensor_volts(3000, rate, 2.0, np.random.default_rng(8))
    mask = 0
    for i in range(3000):
        mask |= sc.process(t[i], volts(vp[0, i], vp[1, i], vt[0, i], 0.0), i + 1).fault_mask
    assert fault_names(mask) == ["open_tach_2"]


def test_tach_mismatch_persisting_is_a_fault_a_glitch_is_not():
    rate = 1000.0
    p = SignalParams()
    rng = np.random.default_rng(9)
    t, vp, vt, qd = moving_sensor_volts(4000, rate, 2.0, rng)
    # a tach reading 2.2× the true speed (wrong gain / wrong channel)
    sc = SignalConditioner(p, rate)
    mask = 0
    for i in range(4000):
        mask |= sc.process(t[i], volts(vp[0, i], vp[1, i], 2.2 * vt[0, i], vt[1, i]), i + 1).fault_mask
    assert fault_names(mask) == ["tach_mismatch_1"]
    # a reversed tach (polarity wrong)
    sc = SignalConditioner(p, rate)
    mask = 0
    for i in range(4000):
        mask |= sc.process(t[i], volts(vp[0, i], vp[1, i], vt[0, i], -vt[1, i]), i + 1).fault_mask
    assert fault_names(mask) == ["tach_mismatch_2"]
    # single-cycle glitches (tach reads 0 or 5 V, pot jumps 2 V, for one sample): no fault
    sc = SignalConditioner(p, rate)
    mask = 0
    max_ps = 0.0
    for i in range(4000):
        g, pg = vt[0, i], vp[1, i]
        if i % 500 == 250:
            g = 0.0 if (i // 500) % 2 else 5.0
        if i % 700 == 350:
            pg += 2.0
        s = sc.process(t[i], volts(vp[0, i], pg, g, vt[1, i]), i + 1)
        mask |= s.fault_mask
        max_ps = max(max_ps, abs(s.pot_speed[1]))
    assert mask == 0, fault_names(mask)
    assert max_ps < 1.2 * np.max(np.abs(qd)) + 0.3  # the pot glitch never reached pot_speed


def test_tach_mismatch_needs_persist_cycles_in_a_row():
    p = SignalParams(tach_check=TachCheckParams(persist_cycles=7))
    sc = SignalConditioner(p, 1000.0)
    # joint 1 ramps at 2 rad/s on the pot; the tach says 5 rad/s
    speed, flags = 2.0, []
    sc.reset(volts(0.0, 0.0, speed / 7.48, 0.0))
    for i in range(400):
        vp = speed * i / 1000 / 0.2967
        flags.append(sc.process(i / 1000, volts(vp, 0.0, 5.0 / 7.48, 0.0), i + 1).fault_mask)
    # reset started the pot speed at the (wrong) tach value 5: no disagreement at first
    first = next(i for i, f in enumerate(flags) if f)
    assert fault_names(flags[first]) == ["tach_mismatch_1"]
    assert all(f == FAULT_BITS["tach_mismatch_1"] for f in flags[first:])
    # the disagreement grows as the pot-speed filter settles; the fault came persist_cycles later
    sc2 = SignalConditioner(p, 1000.0)
    sc2.reset(volts(0.0, 0.0, speed / 7.48, 0.0))
    disagree = []
    for i in range(first + 1):
        vp = speed * i / 1000 / 0.2967
        sc2.process(i / 1000, volts(vp, 0.0, 5.0 / 7.48, 0.0), i + 1)
        ps, tw = sc2._out_ps[0], sc2._out_tc[0]
        disagree.append(abs(ps - tw) > 0.5 + 0.2 * abs(ps))
    assert all(disagree[first - 6 : first + 1]) and not disagree[first - 7]


def test_tach_check_can_be_disabled():
    p = SignalParams(tach_check=TachCheckParams(enabled=False))
    sc = SignalConditioner(p, 1000.0)
    t, vp, _, _ = moving_sensor_volts(3000, 1000.0, 2.0, np.random.default_rng(2))
    assert all(sc.process(t[i], volts(vp[0, i], vp[1, i], 0.0, 0.0), i + 1).fault_mask == 0 for i in range(3000))


def test_pot_speed_follows_the_true_speed():
    rate = 1000.0
    sc = SignalConditioner(SignalParams(), rate)
    t, vp, vt, qd = moving_sensor_volts(4000, rate, 2.0, np.random.default_rng(4))
    ps = np.array(
        [sc.process(t[i], volts(vp[0, i], vp[1, i], vt[0, i], vt[1, i]), i + 1).pot_speed[0] for i in range(4000)]
    )
    # a first-order 10 Hz filter lags by about 1/(2π·10) s; compare with the delayed truth
    lag = int(round(rate / (2 * math.pi * 10.0)))
    err = ps[500:] - qd[500 - lag : 4000 - lag]
    assert np.sqrt(np.mean(err**2)) < 0.1 * np.max(np.abs(qd))


def test_fault_names_round_trip():
    mask = FAULT_BITS["stale"] | FAULT_BITS["open_tach_2"]
    assert fault_names(mask) == ["stale", "open_tach_2"]
    assert fault_names(0) == []
    assert len(set(FAULT_BITS.values())) == len(FAULT_BITS)


def test_fault_objects_name_kind_joint_and_reading():
    sc = SignalConditioner(SignalParams(), 1000.0)
    s = sc.process(0.0, volts(0.5, 0.5, 0.0, 0.0), 1)
    assert s.faults == () and not s.faults
    s = sc.process(0.001, volts(0.5, -9.99, math.nan, 0.0), 2)
    assert [(f.kind, f.joint) for f in s.faults] == [("nan_input", None), ("open_wiper", 2)]
    wiper = s.faults[1]
    assert wiper.name == "open_wiper_2" and "-9.990 V" in wiper.describe() and "AI1" in wiper.describe()
    assert "tachometer 1 (AI2) = nan" in s.faults[0].describe()
    assert [f.name for f in s.faults] == s.fault_names
    s = sc.process(0.002, volts(0.5, 0.5, 0.0, 10.4), 3)
    assert [f.kind for f in s.faults] == ["out_of_range"] and "10.400 V" in s.faults[0].describe()
