"""sepa.filter_design against scipy.signal: the same Butterworth low-pass, coefficient for coefficient.

The loop's filters are designed without scipy (its import costs more than half a second of
`sepa run`'s start-up); scipy.signal.butter / sosfilt_zi stay the reference they are held to.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from sepa.filter_design import butter, sosfilt_zi
from sepa.signals import ButterworthLowpass

#: (sample rate, cut-off) pairs, Hz: those the configurations and tests use, and the extremes
#: (far below the rate; just under Nyquist, where the prewarping matters most)
RATES_AND_CUTOFFS = [(1000.0, fc) for fc in (0.5, 5.0, 10.0, 20.0, 40.0, 49.0, 50.0, 60.0, 99.0, 200.0, 499.0)] + [
    (100.0, 20.0),
    (100.0, 40.0),
    (100.0, 49.0),
    (500.0, 200.0),
    (5000.0, 50.0),
    (5000.0, 900.0),
    (20000.0, 1.0),
]
ORDERS = range(1, 9)
TOL = 1e-12


@pytest.mark.parametrize("order", ORDERS)
@pytest.mark.parametrize("fs,fc", RATES_AND_CUTOFFS)
def test_sos_and_initial_state_equal_scipys(order, fs, fc):
    ours = butter(order, fc, btype="low", output="sos", fs=fs)
    ref = signal.butter(order, fc, btype="low", output="sos", fs=fs)
    assert ours.shape == ref.shape == ((order + 1) // 2, 6)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=TOL)
    np.testing.assert_allclose(sosfilt_zi(ours), signal.sosfilt_zi(ref), rtol=0, atol=TOL)


@pytest.mark.parametrize("order", ORDERS)
def test_zpk_and_ba_equal_scipys(order):
    z, p, k = butter(order, 0.08, output="zpk")
    rz, rp, rk = signal.butter(order, 0.08, output="zpk")
    np.testing.assert_allclose(np.sort_complex(z), np.sort_complex(rz), atol=TOL)
    np.testing.assert_allclose(np.sort_complex(p), np.sort_complex(rp), atol=TOL)
    assert k == pytest.approx(rk, rel=1e-12)
    b, a = butter(order, 40.0, output="ba", fs=1000.0)
    rb, ra = signal.butter(order, 40.0, output="ba", fs=1000.0)
    np.testing.assert_allclose(b, rb, rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(a, ra, rtol=0, atol=1e-10)


def test_the_filter_is_a_butterworth_low_pass():
    """Independently of scipy's design: −3 dB at the cut-off, unit DC gain, maximally flat below."""
    fs, fc = 1000.0, 20.0
    for order in ORDERS:
        sos = butter(order, fc, fs=fs)
        w, h = signal.sosfreqz(sos, worN=[0.0, fc, 5 * fc], fs=fs)
        assert abs(h[0]) == pytest.approx(1.0, abs=1e-12)
        assert abs(h[1]) == pytest.approx(2**-0.5, abs=1e-9)
        assert abs(h[2]) < 2**-0.5 / 5 ** (order - 1)  # the roll-off steepens with the order


def test_the_steady_state_passes_a_constant_unchanged():
    sos = butter(5, 30.0, fs=1000.0)
    y, _ = signal.sosfilt(sos, np.full(50, 2.5), zi=sosfilt_zi(sos) * 2.5)
    np.testing.assert_allclose(y, 2.5, atol=1e-12)


def test_the_loop_filter_runs_like_scipys_sosfilt():
    """ButterworthLowpass (designed here) steps the same samples scipy.signal.sosfilt gives."""
    rng = np.random.default_rng(7)
    x = rng.normal(size=400)
    f = ButterworthLowpass(4, 45.0, 1000.0)
    f.reset(x[0])
    ours = np.array([f.step(v) for v in x])
    ref = signal.butter(4, 45.0, output="sos", fs=1000.0)
    expected, _ = signal.sosfilt(ref, x, zi=signal.sosfilt_zi(ref) * x[0])
    np.testing.assert_allclose(ours, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "args,kwargs,match",
    [
        ((2, 500.0), {"fs": 1000.0}, r"0 < Wn < fs/2 \(fs=1000 -> fs/2=500\)"),
        ((2, 0.0), {"fs": 1000.0}, "0 < Wn < fs/2"),
        ((2, 1.2), {}, "0 < Wn < 1"),
        ((0, 0.2), {}, "order N must be a positive integer"),
        ((2.5, 0.2), {}, "order N must be a positive integer"),
        ((2, 0.2), {"btype": "high"}, "only the low-pass"),
        ((2, 0.2), {"output": "ss"}, "output 'ss'"),
        ((2, 20.0), {"fs": -1.0}, "sample rate fs"),
    ],
)
def test_bad_arguments_are_named(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        butter(*args, **kwargs)


def test_sosfilt_zi_refuses_a_wrong_shape():
    with pytest.raises(ValueError, match=r"shape \(n_sections, 6\)"):
        sosfilt_zi(np.zeros((2, 5)))
