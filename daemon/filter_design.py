"""Digital Butterworth low-pass design without scipy (numpy only): what ``sepa run`` needs at start-up.

:func:`butter` and :func:`sosfilt_zi` compute what ``scipy.signal.butter(N, Wn, btype="low",
output="sos", fs=fs)`` and ``scipy.signal.sosfilt_zi(sos)`` compute, by the same algorithm, so the
coefficients agree to rounding (tests/test_filter_design.py holds them to 1e-12 for orders 1–8).
Importing ``scipy.signal`` costs more than half a second; this module costs numpy, which the
loop imports anyway. scipy stays the reference, and the analysis commands still use it.

The design, as in scipy:

1. analog prototype: the N poles ``-exp(iπm/2N)``, m = −N+1, −N+3, …, N−1, on the left half of
   the unit circle, no zeros, gain 1 (``buttap``; the middle pole of an odd order is exactly −1);
2. the cut-off prewarped for the bilinear transform, ``ω = 2·fs'·tan(π·Wn/fs')`` with the
   frequency normalised to ``Wn = 2·cutoff/fs`` and ``fs' = 2`` (rad/s), and the prototype scaled
   to it (``lp2lp_zpk``: poles × ω, gain × ω^N);
3. bilinear transform ``z = (2fs' + s)/(2fs' − s)``: N zeros at z = −1, gain × Π(2fs')/Π(2fs' − p)
   (``bilinear_zpk``);
4. second-order sections by scipy's ``zpk2sos(pairing="nearest")``: an odd order gets an extra
   pole and zero at the origin; sections are built from the last one back, each taking the
   remaining pole nearest the unit circle with its conjugate (or the next real pole) and the
   zeros nearest it; each section's polynomials by ``numpy.poly``; the gain goes into the first
   section's numerator.

Units: ``cutoff`` and ``fs`` in Hz (``fs`` given) or ``Wn`` as a fraction of Nyquist (``fs`` None).
"""

from __future__ import annotations

import math
from typing import Any, Literal, overload

import numpy as np

#: an imaginary part at most this times the magnitude is a real root (scipy's ``_cplxreal`` tolerance)
_REAL_TOL = 100 * np.finfo(float).eps


@overload
def butter(N: int, Wn: float, btype: str = ..., output: Literal["sos"] = ..., fs: float | None = ...) -> np.ndarray: ...
@overload
def butter(
    N: int, Wn: float, btype: str = ..., *, output: Literal["zpk"], fs: float | None = ...
) -> tuple[np.ndarray, np.ndarray, float]: ...
@overload
def butter(
    N: int, Wn: float, btype: str = ..., *, output: Literal["ba"], fs: float | None = ...
) -> tuple[np.ndarray, np.ndarray]: ...
def butter(N: int, Wn: float, btype: str = "low", output: str = "sos", fs: float | None = None) -> Any:
    """A digital Butterworth low-pass of order ``N`` and −3 dB frequency ``Wn``.

    ``Wn`` in Hz when ``fs`` (the sample rate, Hz) is given, else as a fraction of the Nyquist
    frequency (0 < Wn < 1). ``output``: ``"sos"`` (shape (ceil(N/2), 6), rows b0 b1 b2 a0 a1 a2,
    a0 = 1), ``"zpk"`` (zeros, poles, gain) or ``"ba"`` (numerator, denominator). Only the
    low-pass exists here (``btype`` "low" or "lowpass"); raises ValueError naming the bad argument.
    """
    if btype not in ("low", "lowpass"):
        raise ValueError(f"btype {btype!r}: only the low-pass ('low') is designed here; use scipy.signal.butter")
    if output not in ("sos", "zpk", "ba"):
        raise ValueError(f"output {output!r}: expected 'sos', 'zpk' or 'ba'")
    if isinstance(N, bool) or int(N) != N or N < 1:
        raise ValueError(f"filter order N must be a positive integer, got {N!r}")
    N = int(N)
    wn = float(Wn)
    if fs is not None:
        fs = float(fs)
        if not (fs > 0 and math.isfinite(fs)):
            raise ValueError(f"sample rate fs must be a positive number of Hz, got {fs!r}")
        wn = 2.0 * wn / fs
    if not 0.0 < wn < 1.0:
        where = f" (fs={fs:g} -> fs/2={fs / 2:g})" if fs is not None else ""
        raise ValueError(f"the cut-off must be 0 < Wn < {'fs/2' if fs is not None else '1'}{where}, got {Wn!r}")

    # 1. analog prototype
    m = np.arange(-N + 1, N, 2, dtype=float)
    p = -np.exp(1j * np.pi * m / (2 * N))
    # 2. prewarped cut-off (rad/s at fs' = 2), prototype scaled to it
    fs2 = 4.0  # 2·fs' with fs' = 2
    warped = fs2 * math.tan(math.pi * wn / 2.0)
    p = warped * p
    k = warped**N
    # 3. bilinear transform
    z_z = -np.ones(N)
    p_z = (fs2 + p) / (fs2 - p)
    k_z = float(k * np.real(1.0 / np.prod(fs2 - p)))
    if output == "zpk":
        return z_z, p_z, k_z
    if output == "ba":
        return k_z * np.poly(z_z), np.real(np.poly(p_z))
    return _zpk2sos_nearest(z_z, p_z, k_z)


def sosfilt_zi(sos: np.ndarray) -> np.ndarray:
    """The initial state, shape (n_sections, 2), of a cascade of sections at the steady state of a
    unit step (``scipy.signal.sosfilt_zi``): each section's ``lfilter_zi`` scaled by the DC gain
    of the sections before it. ``sos`` rows: b0 b1 b2 a0 a1 a2."""
    sos = np.asarray(sos, dtype=float)
    if sos.ndim != 2 or sos.shape[1] != 6:
        raise ValueError(f"sos must have shape (n_sections, 6), got {sos.shape}")
    zi = np.empty((sos.shape[0], 2))
    scale = 1.0
    for i, row in enumerate(sos):
        b, a = row[:3], row[3:]
        zi[i] = scale * _lfilter_zi(b, a)
        scale *= b.sum() / a.sum()  # this section's gain at ω = 0
    return zi


def _lfilter_zi(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The transposed-direct-form-II state of one section at a unit step's steady state: solves
    ``zi = A·zi + B`` with A the companion matrix (as ``scipy.signal.lfilter_zi``)."""
    if a[0] == 0.0:
        raise ValueError("a section's a0 must not be 0")
    if a[0] != 1.0:
        b, a = b / a[0], a / a[0]
    a1, a2 = a[1], a[2]
    i_minus_a = np.array([[1.0 + a1, -1.0], [a2, 1.0]])  # I − companion(a)ᵀ
    rhs = b[1:] - a[1:] * b[0]
    return np.linalg.solve(i_minus_a, rhs)


def _zpk2sos_nearest(z: np.ndarray, p: np.ndarray, k: float) -> np.ndarray:
    """scipy's ``zpk2sos(z, p, k, pairing="nearest")`` for a digital filter with real coefficients."""
    if len(p) % 2 == 1:  # an odd order: one more pole and zero at the origin, so every section has two
        p = np.concatenate((p, [0.0]))
        z = np.concatenate((z, [0.0]))
    n_sections = len(p) // 2
    z = np.concatenate(_split_conjugates(z))
    p = np.concatenate(_split_conjugates(p))

    def idx_worst(roots: np.ndarray) -> int:  # the root nearest the unit circle
        return int(np.argmin(np.abs(1.0 - np.abs(roots))))

    sos = np.zeros((n_sections, 6))
    for si in range(n_sections - 1, -1, -1):  # the worst poles go last
        i = idx_worst(p)
        p1 = p[i]
        p = np.delete(p, i)
        if np.isreal(p1) and np.isreal(p).sum() == 0:  # the last real pole: a first-order section
            j = _nearest(z, p1, "real")
            z1 = z[j]
            z = np.delete(z, j)
            sos[si] = _section([z1, 0.0], [p1, 0.0])
            continue
        if len(p) + 1 == len(z) and not np.isreal(p1) and np.isreal(p).sum() == 1 and np.isreal(z).sum() == 1:
            # one real pole and one real zero left: this complex pole must take a complex zero
            j = _nearest(z, p1, "complex")
            z1 = z[j]
            z = np.delete(z, j)
            sos[si] = _section([z1, z1.conjugate()], [p1, p1.conjugate()])
            continue
        if np.isreal(p1):
            real_idx = np.flatnonzero(np.isreal(p))
            i2 = int(real_idx[idx_worst(p[real_idx])])
            p2 = p[i2]
            p = np.delete(p, i2)
        else:
            p2 = p1.conjugate()
        if len(z) == 0:
            sos[si] = _section([], [p1, p2])
            continue
        j = _nearest(z, p1, "any")
        z1 = z[j]
        z = np.delete(z, j)
        if not np.isreal(z1):
            sos[si] = _section([z1, z1.conjugate()], [p1, p2])
        elif len(z) > 0:
            j = _nearest(z, p1, "real")
            z2 = z[j]
            z = np.delete(z, j)
            sos[si] = _section([z1, z2], [p1, p2])
        else:
            sos[si] = _section([z1], [p1, p2])
    assert len(p) == len(z) == 0
    sos[0, :3] *= k
    return sos


def _split_conjugates(roots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(one of each conjugate pair, the real roots), each sorted by real part then |imag|, the pair's
    value averaged over its two members (scipy's ``_cplxreal``)."""
    roots = np.atleast_1d(np.asarray(roots, dtype=complex))
    if roots.size == 0:
        return roots, roots.real
    roots = roots[np.lexsort((abs(roots.imag), roots.real))]
    is_real = abs(roots.imag) <= _REAL_TOL * abs(roots)
    real = roots[is_real].real
    cplx = roots[~is_real]
    if cplx.size == 0:
        return np.array([]), real
    upper = cplx[cplx.imag > 0]
    lower = cplx[cplx.imag < 0]
    if len(upper) != len(lower):
        raise ValueError("a complex root has no conjugate: the filter's coefficients would not be real")
    # runs of equal real part sorted by |imag| (so the two halves line up)
    same = np.diff(upper.real) <= _REAL_TOL * abs(upper[:-1])
    edges = np.diff(np.concatenate(([0], same.astype(int), [0])))
    for start, stop in zip(np.flatnonzero(edges > 0), np.flatnonzero(edges < 0) + 1):
        for chunk in (upper[start:stop], lower[start:stop]):
            chunk[...] = chunk[np.lexsort([abs(chunk.imag)])]
    if np.any(abs(upper - lower.conjugate()) > _REAL_TOL * abs(lower)):
        raise ValueError("a complex root has no conjugate: the filter's coefficients would not be real")
    return (upper + lower.conjugate()) / 2, real


def _nearest(roots: np.ndarray, to: complex, which: str) -> int:
    """Index of the root nearest ``to`` among all (``"any"``), the real or the complex ones."""
    order = np.argsort(np.abs(roots - to))
    if which == "any":
        return int(order[0])
    real = np.isreal(roots[order])
    return int(order[np.flatnonzero(real if which == "real" else ~real)[0]])


def _section(zeros: list, poles: list) -> np.ndarray:
    """One row b0 b1 b2 a0 a1 a2 from up to two zeros and two poles (gain 1), right-aligned as in
    scipy's ``_single_zpksos``; conjugate pairs give real polynomials (``numpy.poly``)."""
    row = np.zeros(6)
    b = np.real(np.poly(zeros)) if len(zeros) else np.ones(1)
    a = np.real(np.poly(poles))
    row[3 - len(b) : 3] = b
    row[6 - len(a) : 6] = a
    return row
