"""Gain unit conversions: the source's sensor-volt gains <-> the daemon's joint-torque gains.

Every controller in this package takes errors in rad (rad/s, rad·s) and returns joint torque in
N·m.  The experimental rig's controllers were partly written in *volts*: errors as sensor
voltages, output as amplifier command voltage.  This module converts such gains so that a
configuration can state "these are the source's volt gains" and reproduce them exactly.

Signal chain (docs/domain/rig.md#signal-chain-in-numbers), defaults below:

    command     u_V  = τ / (ka·kt)           ka = 1.2 A/V, kt = 0.23 N·m/A  ->  ka·kt = 0.276 N·m/V
    position    e_V  = e_rad / pot_gain      pot_gain  = 0.2967 rad/V   (potentiometer)
    speed       w_V  = w_rad_s / tach_gain   tach_gain = 7.48 (rad/s)/V (tachometer)
    pot speed   de_V/dt = ė_rad_s / pot_gain                             (differentiated pot, V/s)

The four basic kinds (:func:`volts_gain_to_torque`, inverse :func:`torque_gain_to_volts`):

    ========== ============================ ============================= ==========================
    kind        source gain (volts form)      daemon gain (torque form)     torque = volts ×
    ========== ============================ ============================= ==========================
    position    Kp  [V/V]   on e_V            Kp [N·m/rad]                  ka·kt / pot_gain
    tach_speed  Kv  [V/V]   on tach volts     Kv [N·m·s/rad]                ka·kt / tach_gain
    pot_speed   Kv  [V/(V/s)] on de_V/dt      Kv [N·m·s/rad]                ka·kt / pot_gain
    integral    Ki  [V/(V·s)] on ∫e_V dt      Ki [N·m/(rad·s)]              ka·kt / pot_gain
    ========== ============================ ============================= ==========================

Example: Kp = 5 V/V -> 5 · 0.276 / 0.2967 = 4.651 N·m/rad.

The nonlinear laws have gains that multiply an error *magnitude* as well; each converts by the
same rule, torque = volts × (ka·kt)^t / (pot_gain^a · speed_gain^b), with (t, a, b) per field
given in :data:`FIELD_DIMENSIONS` (e.g. modulated-PD ``k1`` multiplies |e_V|·e_V: t=1, a=2, b=0;
phase-plane ``lam`` compares λ|e_V| with |w_V|: t=0, a=1, b=−1, so λ_rad = λ_V·speed_gain/pot_gain).

Which of the source's gain sets are in which units (docs/domain/control-laws.md#gains-in-volts-and-how-they-are-converted):

- computed torque (kp 100, kv 20, ki 80): rad-domain acceleration gains (1/s², 1/s, 1/s³).
- robust computed torque (K, Λ, q, α): rad-domain.
- feed-forward (Kp 5, Kv 0.08/0.05, Ki 2.5): volts — errors in sensor volts (V, V/s, i.e. the
  differentiated potentiometer for Kv), output in command volts.  The source's model term was in
  command volts too (its model divided by ka·kt); here τ_model is already N·m, so only the
  feedback gains convert — never pass a volts result through the torque->volts stage twice.
- P/PI/PD/PID (3, 1, 0.3), nonlinear PID (K0 = K1 = K2 = 0.5; 3, 1, 0.3), modulated PD
  (3, 4, 20, 5), phase-plane PD rig set (Kp 5, 3; Kv 14, 14; λ 0.025; k 40): units UNSTATED by
  the source; most likely sensor volts in, command volts out.  Which speed signal their speed
  gains acted on (tachometer volts or differentiated potentiometer volts) is not stated either,
  so :func:`source_gains_to_params` makes the caller say it (``speed_signal="tach"`` or
  ``"pot"``).  The assumption changes the result by the ratio tach_gain/pot_gain ≈ 25.

:data:`SOURCE_GAIN_SETS` holds the source's numbers verbatim with their unit status, so a
configuration can reproduce them: ``source_gains_to_params("phase-plane-pd", speed_signal="tach")``
returns the keyword arguments of ``PhasePlanePdParams`` in torque units, and
:func:`params_to_source_gains` maps them back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Mapping, Sequence

#: Amplifier transconductance, A/V (docs/domain/rig.md#amplifiers).
KA_A_PER_V = 1.2
#: Motor torque constant, N·m/A (docs/domain/rig.md#motors).
KT_NM_PER_A = 0.23
#: Potentiometer calibration, rad per sensor volt (docs/domain/rig.md#potentiometers default).
POT_GAIN_RAD_PER_V = 0.2967
#: Tachometer calibration, (rad/s) per sensor volt (docs/domain/rig.md#tachometers: 0.014 V/rpm).
TACH_GAIN_RAD_S_PER_V = 7.48

GainKind = Literal["position", "tach_speed", "pot_speed", "integral"]
SpeedSignal = Literal["tach", "pot"]

#: (t, a, b, speed) per basic kind: torque = volts · (ka·kt)^t / (pot_gain^a · speed_gain^b).
_KIND_DIMENSIONS: dict[str, tuple[int, int, int, str | None]] = {
    "position": (1, 1, 0, None),
    "tach_speed": (1, 0, 1, "tach"),
    "pot_speed": (1, 0, 1, "pot"),
    "integral": (1, 1, 0, None),
}


def _check_positive(**values: float) -> None:
    for name, v in values.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive finite number, got {v!r}")


def conversion_factor(
    torque_out: int,
    pos_power: int,
    speed_power: int,
    *,
    speed_signal: SpeedSignal | None = None,
    ka: float = KA_A_PER_V,
    kt: float = KT_NM_PER_A,
    pot_gain: float = POT_GAIN_RAD_PER_V,
    tach_gain: float = TACH_GAIN_RAD_S_PER_V,
) -> float:
    """Factor f with torque-form gain = f × volts-form gain.

    f = (ka·kt)^torque_out / (pot_gain^pos_power · speed_gain^speed_power), speed_gain being
    tach_gain for ``speed_signal="tach"`` and pot_gain for ``"pot"`` (required when
    ``speed_power`` ≠ 0).  ka in A/V, kt in N·m/A, pot_gain in rad/V, tach_gain in (rad/s)/V.
    """
    _check_positive(ka=ka, kt=kt, pot_gain=pot_gain, tach_gain=tach_gain)
    if speed_power != 0:
        if speed_signal == "tach":
            speed_gain = tach_gain
        elif speed_signal == "pot":
            speed_gain = pot_gain
        else:
            raise ValueError(f"speed_signal must be 'tach' or 'pot' for a speed gain, got {speed_signal!r}")
    else:
        speed_gain = 1.0
    return (ka * kt) ** torque_out / (pot_gain**pos_power * speed_gain**speed_power)


def _kind_factor(kind: str, ka: float, kt: float, pot_gain: float, tach_gain: float) -> float:
    try:
        t, a, b, speed = _KIND_DIMENSIONS[kind]
    except KeyError:
        raise ValueError(f"unknown gain kind {kind!r}: expected one of {', '.join(_KIND_DIMENSIONS)}") from None
    return conversion_factor(t, a, b, speed_signal=speed, ka=ka, kt=kt, pot_gain=pot_gain, tach_gain=tach_gain)  # type: ignore[arg-type]


def _scale(value: float | Sequence[float], factor: float) -> float | list[float]:
    if isinstance(value, (int, float)):
        return float(value) * factor
    return [float(v) * factor for v in value]


def volts_gain_to_torque(
    value: float | Sequence[float],
    kind: GainKind,
    ka: float = KA_A_PER_V,
    kt: float = KT_NM_PER_A,
    pot_gain: float = POT_GAIN_RAD_PER_V,
    tach_gain: float = TACH_GAIN_RAD_S_PER_V,
) -> float | list[float]:
    """A source volts gain (scalar or per-joint list) in torque units; see the module table.

    position: V/V -> N·m/rad; tach_speed: V/V (tach volts) -> N·m·s/rad;
    pot_speed: V/(V/s) -> N·m·s/rad; integral: V/(V·s) -> N·m/(rad·s).
    """
    return _scale(value, _kind_factor(kind, ka, kt, pot_gain, tach_gain))


def torque_gain_to_volts(
    value: float | Sequence[float],
    kind: GainKind,
    ka: float = KA_A_PER_V,
    kt: float = KT_NM_PER_A,
    pot_gain: float = POT_GAIN_RAD_PER_V,
    tach_gain: float = TACH_GAIN_RAD_S_PER_V,
) -> float | list[float]:
    """Inverse of :func:`volts_gain_to_torque` (torque-form gain -> source volts form)."""
    return _scale(value, 1.0 / _kind_factor(kind, ka, kt, pot_gain, tach_gain))


# --- the laws' fields ---------------------------------------------------------------------------
#: Per law and params field: (t, a, b, speed) with torque = volts · (ka·kt)^t / (pot^a · speed^b).
#: speed = "given" uses the caller's ``speed_signal``; "pot"/"tach" is fixed by the source;
#: None = the field has no speed dimension.  Fields not listed pass through unchanged.
FIELD_DIMENSIONS: dict[str, dict[str, tuple[int, int, int, str | None]]] = {
    "pid": {"kp": (1, 1, 0, None), "kd": (1, 0, 1, "given"), "ki": (1, 1, 0, None)},
    # docs/domain/control-laws.md#feed-forward: errors in V and V/s -> the derivative gain acts on the differentiated pot.
    "feedforward": {"kp": (1, 1, 0, None), "kv": (1, 0, 1, "pot"), "ki": (1, 1, 0, None)},
    "computed-torque": {},
    "sliding-mode": {},
    "robust-computed-torque": {},
    # ẽ_V = K(e_V)·e_V: K0, K1 dimensionless, K2 multiplies e_V -> 1/rad = (1/V)/pot_gain.
    "nonlinear-pid": {
        "k2": (0, 1, 0, None),
        "kp": (1, 1, 0, None),
        "kv": (1, 0, 1, "given"),
        "ki": (1, 1, 0, None),
    },
    # u_V = (k0 + k1|e_V|) e_V − (b0 − b1|e_V|) w_V
    "modulated-pd": {
        "k0": (1, 1, 0, None),
        "k1": (1, 2, 0, None),
        "b0": (1, 0, 1, "given"),
        "b1": (1, 1, 1, "given"),
    },
    # u_V = Kp e_V − Ω Kv w_V, ψ_V = λ|e_V| − |w_V|, Ω = 1 + exp(−k ψ_V)
    "phase-plane-pd": {
        "kp": (1, 1, 0, None),
        "kv": (1, 0, 1, "given"),
        "lam": (0, 1, -1, "given"),
        "k": (0, 0, 1, "given"),
        "ki": (1, 1, 0, None),
    },
}

#: Fields that are per-joint pairs in the params models (scalars given here are broadcast).
_PAIR_FIELDS: dict[str, set[str]] = {
    "pid": {"kp", "kd", "ki"},
    "feedforward": {"kp", "kv", "ki"},
    "computed-torque": {"kp", "kv", "ki"},
    "sliding-mode": {"lam", "q", "disturbance_bound"},
    "robust-computed-torque": {"k", "lam", "q"},
    "nonlinear-pid": {"k0", "k1", "k2", "kp", "kv", "ki"},
    "modulated-pd": {"k0", "k1", "b0", "b1"},
    "phase-plane-pd": {"kp", "kv", "lam", "k", "ki"},
}


@dataclass(frozen=True)
class SourceGainSet:
    """One gain set as printed by the source (docs/domain/control-laws.md#summary-of-the-source-gain-sets), with the status of its units.

    units: "volts" (stated: sensor volts in, command volts out), "rad" (stated: rad-domain, the
    daemon's own units for that law), "unstated" (most likely volts; the speed signal unknown).
    """

    law: str
    gains: Mapping[str, float | str | tuple[float, float]]
    units: Literal["volts", "rad", "unstated"]
    rate_hz: float
    note: str = ""
    variant: str = "rig"


#: The source's gain sets, verbatim.  Keys: (law, variant).
SOURCE_GAIN_SETS: dict[tuple[str, str], SourceGainSet] = {
    ("pid", "rig"): SourceGainSet(
        "pid",
        {"kp": 3.0, "kd": 1.0, "ki": 0.3},
        "unstated",
        200.0,
        "nonlinear-PID study comparison of P, PI, PD, PID (also run at 0.75×)",
    ),
    ("feedforward", "rig"): SourceGainSet(
        "feedforward",
        {"kp": (5.0, 5.0), "kv": (0.08, 0.05), "ki": (2.5, 2.5)},
        "volts",
        100.0,
        "errors in sensor volts (V, V/s) to command volts; model term already torque here",
    ),
    ("computed-torque", "rig"): SourceGainSet(
        "computed-torque",
        {"kp": (100.0, 100.0), "kv": (20.0, 20.0), "ki": (80.0, 80.0)},
        "rad",
        100.0,
        "acceleration-domain gains, errors in rad",
    ),
    ("robust-computed-torque", "rig"): SourceGainSet(
        "robust-computed-torque",
        {"k": (9.0, 8.0), "lam": (10.0, 10.0), "q": (5.0, 8.0), "alpha": 0.7},
        "rad",
        100.0,
        "tachometers filtered at 50 Hz",
    ),
    ("robust-computed-torque", "simulation"): SourceGainSet(
        "robust-computed-torque",
        {"k": (5.0, 5.0), "lam": (5.0, 5.0), "q": (3.0, 3.0), "alpha": 0.7},
        "rad",
        100.0,
        "against the deliberately wrong model on all SEPA modes",
        variant="simulation",
    ),
    ("nonlinear-pid", "rig"): SourceGainSet(
        "nonlinear-pid",
        {"shape": "hyperbolic", "k0": 0.5, "k1": 0.5, "k2": 0.5, "kp": 3.0, "kv": 1.0, "ki": 0.3},
        "unstated",
        200.0,
        "K runs from 0.5 at zero error to 1 at large error",
    ),
    ("modulated-pd", "rig"): SourceGainSet(
        "modulated-pd", {"k0": 3.0, "k1": 4.0, "b0": 20.0, "b1": 5.0}, "unstated", 200.0, "double steps"
    ),
    ("phase-plane-pd", "rig"): SourceGainSet(
        "phase-plane-pd",
        {"kp": (5.0, 3.0), "kv": (14.0, 14.0), "lam": 0.025, "k": 40.0},
        "unstated",
        200.0,
        "no overshoot, no saturation on the rig",
    ),
    ("phase-plane-pd", "simulation"): SourceGainSet(
        "phase-plane-pd",
        {"kp": (9.0, 9.0), "kv": (4.5, 4.5), "lam": 2.0, "k": 2.0},
        "rad",
        1000.0,
        "all SEPA modes, one set; friction ignored",
        variant="simulation",
    ),
}


def _field_factor(
    law: str, name: str, speed_signal: SpeedSignal | None, ka: float, kt: float, pot_gain: float, tach_gain: float
) -> float:
    dims = FIELD_DIMENSIONS[law].get(name)
    if dims is None:
        return 1.0
    t, a, b, speed = dims
    if speed == "given":
        if speed_signal not in ("tach", "pot"):
            raise ValueError(
                f"{law}.{name} is a speed gain whose signal the source does not state: pass "
                f"speed_signal='tach' (tachometer volts) or 'pot' (differentiated potentiometer volts)"
            )
        speed = speed_signal
    return conversion_factor(t, a, b, speed_signal=speed, ka=ka, kt=kt, pot_gain=pot_gain, tach_gain=tach_gain)  # type: ignore[arg-type]


def _convert_set(
    law: str,
    gains: Mapping[str, object],
    speed_signal: SpeedSignal | None,
    ka: float,
    kt: float,
    pot_gain: float,
    tach_gain: float,
    inverse: bool,
    identity: bool = False,
) -> dict[str, object]:
    if law not in FIELD_DIMENSIONS:
        raise ValueError(f"unknown law {law!r}: expected one of {', '.join(FIELD_DIMENSIONS)}")
    out: dict[str, object] = {}
    for name, value in gains.items():
        if isinstance(value, str):
            out[name] = value
            continue
        f = 1.0 if identity else _field_factor(law, name, speed_signal, ka, kt, pot_gain, tach_gain)
        if inverse:
            f = 1.0 / f
        if name in _PAIR_FIELDS[law]:
            pair = [float(value)] * 2 if isinstance(value, (int, float)) else [float(v) for v in value]  # type: ignore[union-attr]
            if len(pair) != 2:
                raise ValueError(f"{law}.{name} needs 1 or 2 values (one per joint), got {len(pair)}")
            out[name] = [v * f for v in pair]
        else:
            out[name] = float(value) * f  # type: ignore[arg-type]
    return out


def source_gains_to_params(
    law: str,
    gains: Mapping[str, object] | None = None,
    *,
    variant: str = "rig",
    speed_signal: SpeedSignal | None = None,
    ka: float = KA_A_PER_V,
    kt: float = KT_NM_PER_A,
    pot_gain: float = POT_GAIN_RAD_PER_V,
    tach_gain: float = TACH_GAIN_RAD_S_PER_V,
) -> dict[str, object]:
    """Keyword arguments for the law's params model, in the daemon's units, from volts gains.

    ``gains`` defaults to the source's set ``SOURCE_GAIN_SETS[(law, variant)]``.  A volts or
    unstated set is converted field by field (:data:`FIELD_DIMENSIONS`); a rad-domain set is
    only broadcast to per-joint pairs.  Unstated sets with a speed gain need ``speed_signal``.
    Pass your own ``gains`` (same field names) to convert volts gains that are not the source's:
    they are treated as volts.
    """
    if gains is None:
        try:
            src = SOURCE_GAIN_SETS[(law, variant)]
        except KeyError:
            known = ", ".join(f"{k[0]}/{k[1]}" for k in SOURCE_GAIN_SETS)
            raise ValueError(f"no source gain set {law}/{variant}: known sets are {known}") from None
        if src.units == "rad":
            return _convert_set(law, src.gains, None, ka, kt, pot_gain, tach_gain, inverse=False, identity=True)
        gains = src.gains
    return _convert_set(law, gains, speed_signal, ka, kt, pot_gain, tach_gain, inverse=False)


def params_to_source_gains(
    law: str,
    params: Mapping[str, object],
    *,
    speed_signal: SpeedSignal | None = None,
    ka: float = KA_A_PER_V,
    kt: float = KT_NM_PER_A,
    pot_gain: float = POT_GAIN_RAD_PER_V,
    tach_gain: float = TACH_GAIN_RAD_S_PER_V,
) -> dict[str, object]:
    """Inverse of :func:`source_gains_to_params` for volts/unstated sets: torque form -> volts form.

    Only the fields present in ``params`` are converted (pass a subset, e.g. just the gains).
    """
    return _convert_set(law, params, speed_signal, ka, kt, pot_gain, tach_gain, inverse=True)
