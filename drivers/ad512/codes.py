"""Converter codes of the AD512-class card: volts ↔ 12-bit codes (docs/domain/rig.md#converter-codes).

D/A (both outputs, ±10 V): offset binary, ``code = round(4096·(V + 10)/20)`` clipped to 0…4095,
so 2048 is 0 V, 0 is −10 V and 4095 is +9.9951 V; ``V = code·20/4096 − 10``. Card units
(the driver interface's −1 … +1) are ``V/10``. Rounding is half up (``floor(x + 0.5)``).

A/D, per input channel, one of four ranges:

============== ==== ============================ ================================
range name     code span                          volts of a code
============== ==== ============================ ================================
bipolar_10v     0   −2048…2047, two's complement   ``code·20/4096`` (LSB 4.883 mV)
bipolar_5v      1   −2048…2047, two's complement   ``code·10/4096`` (LSB 2.441 mV)
unipolar_10v    2   0…4095, plain binary           ``code·10/4096`` (LSB 2.441 mV)
unipolar_5v     3   0…4095, plain binary           ``code·5/4096``  (LSB 1.221 mV)
============== ==== ============================ ================================

On the wire an A/D result is the 12-bit field in the low bits of a 16-bit word (upper four bits
zero): a bipolar −1 is ``0x0FFF``. Plain float math: these run every cycle.
"""

from __future__ import annotations

import math

DAC_CODE_MIN, DAC_CODE_MAX = 0, 4095
#: D/A code of 0 V (the safe output).
DAC_ZERO_CODE = 2048
DAC_LSB_V = 20.0 / 4096.0
ADC_BITS = 12
DAC_BITS = 12

#: Range name → (range code on the wire, bipolar, full scale V).
RANGES: dict[str, tuple[int, bool, float]] = {
    "bipolar_10v": (0, True, 10.0),
    "bipolar_5v": (1, True, 5.0),
    "unipolar_10v": (2, False, 10.0),
    "unipolar_5v": (3, False, 5.0),
}
#: Range code on the wire → range name.
RANGE_NAMES: dict[int, str] = {code: name for name, (code, _, _) in RANGES.items()}


def dac_code(volts: float) -> int:
    """Offset-binary D/A code for an output voltage (V), rounded half up and clipped 0…4095.

    NaN gives the 0 V code (never drive an amplifier with an undefined value).
    """
    if volts != volts:
        return DAC_ZERO_CODE
    if volts >= 10.0:
        return DAC_CODE_MAX
    if volts <= -10.0:
        return DAC_CODE_MIN
    code = math.floor(4096.0 * (volts + 10.0) / 20.0 + 0.5)
    return DAC_CODE_MAX if code > DAC_CODE_MAX else code


def dac_volts(code: int) -> float:
    """Output voltage of an offset-binary D/A code, V. Raises ValueError outside 0…4095."""
    if not DAC_CODE_MIN <= code <= DAC_CODE_MAX:
        raise ValueError(f"D/A code {code} is outside 0…4095")
    return code * DAC_LSB_V - 10.0


def units_to_dac_code(units: float) -> int:
    """D/A code for card units (−1 … +1 ↦ −10 … +10 V), clamped; NaN → 2048 (0 V)."""
    return dac_code(units * 10.0)


def dac_code_to_units(code: int) -> float:
    """Card units of a D/A code (2048 → 0.0)."""
    return dac_volts(code) / 10.0


def range_lsb_v(range_name: str) -> float:
    """One A/D LSB of a range, V."""
    _, bipolar, fs = RANGES[range_name]
    return (2.0 * fs if bipolar else fs) / 4096.0


def adc_field(volts: float, range_name: str) -> int:
    """The 12-bit A/D field the card reports for an input voltage (V) on a range.

    Bipolar: two's complement of ``round(V/LSB)`` clipped −2048…2047; unipolar: ``round(V/LSB)``
    clipped 0…4095. NaN reads as 0 V. The result is always 0…0xFFF.
    """
    _, bipolar, fs = RANGES[range_name]
    if volts != volts:
        volts = 0.0
    if bipolar:
        code = math.floor(volts * 2048.0 / fs + 0.5) if -2.0 * fs < volts < 2.0 * fs else (2047 if volts > 0 else -2048)
        if code > 2047:
            code = 2047
        elif code < -2048:
            code = -2048
        return code & 0xFFF
    code = math.floor(volts * 4096.0 / fs + 0.5) if volts < 2.0 * fs else 4095
    return 0 if code < 0 else (4095 if code > 4095 else code)


def adc_signed(field: int, bipolar: bool) -> int:
    """Signed code of a 12-bit A/D field: two's complement if bipolar, else plain binary."""
    if bipolar and field & 0x800:
        return field - 0x1000
    return field


def adc_volts(field: int, range_name: str) -> float:
    """Input voltage of a 12-bit A/D field on a range, V. Raises ValueError beyond 12 bits."""
    if not 0 <= field <= 0xFFF:
        raise ValueError(f"A/D field 0x{field:X} has bits above the 12-bit result")
    _, bipolar, fs = RANGES[range_name]
    if bipolar:
        return adc_signed(field, True) * fs / 2048.0
    return field * fs / 4096.0
