"""The simulated AD512-class card and what hangs on it: D/A, amplifiers/motors, sensors, A/D.

Output chain, per motor (docs/domain/rig.md#signal-chain-in-numbers):
    card units u (clamped to ±1) → volts 10·u → D/A offset-binary 12-bit code
    ``round(4096·(V + 10)/20)`` clipped 0…4095 → V_out = code·20/4096 − 10 →
    amplifier current ka·V_out limited to ±limit (peak, or the i²t foldback limit) → torque kt·I.
    Drive enable low: amplifiers inhibited, zero current. An ideal torque source instead gives
    torque = (V_out/10)·full_scale_nm.
Input chain, per channel: sensor volts [→ first-order analogue low-pass, ``sim.analog_filters``,
advanced with the plant's substeps: sepa.drivers.sim.analog] (+ seeded white Gaussian noise, the
level the A/D sees) → A/D clipping at ±10 V → 12-bit two's-complement code ``round(V/LSB)`` clipped
−2048…2047, V = code·LSB, LSB = 20/4096 V.

Units: volts, amperes, N·m, rad, rad/s, s. Plain float math (called every cycle).
"""

from __future__ import annotations

import math
import random

# the D/A code maths of a ±10 V 12-bit card is written once, in the card's codes (NaN → the 0 V code)
from sepa.drivers.ad512.codes import dac_code, dac_volts  # noqa: F401 - re-exported for the simulator
from sepa.drivers.sim.analog import AnalogLowPass
from sepa.drivers.sim.faults import _NO_EFFECTS, N_ANALOG_INPUTS, SensorEffects
from sepa.drivers.sim.params import AmplifierParams, AnalogFilterParams, ChannelMap, IdealTorqueParams, SensorParams

#: Card range, V (±10 V ↦ ±1 card unit).
FULL_SCALE_V = 10.0
#: One LSB of the 12-bit converters over the 20 V span, V.
LSB_V = 20.0 / 4096.0
DAC_CODE_MAX = 4095
ADC_CODE_MIN, ADC_CODE_MAX = -2048, 2047
_TWO_PI = 2.0 * math.pi
_PI = math.pi


def adc_code(volts: float) -> int:
    """12-bit two's-complement A/D code of an input voltage (±10 V range, clipped)."""
    code = math.floor(volts / LSB_V + 0.5)
    return ADC_CODE_MIN if code < ADC_CODE_MIN else (ADC_CODE_MAX if code > ADC_CODE_MAX else code)


def adc_volts(code: int) -> float:
    """Voltage reported for an A/D code, V."""
    return code * LSB_V


class Amplifier:
    """Current-mode PWM amplifier + DC motor with a peak limit and an i²t continuous-current foldback."""

    ideal = False

    def __init__(self, p: AmplifierParams):
        self.ka = p.ka_a_per_v
        self.kt = p.kt_nm_per_a
        self.peak_a = p.peak_current_a
        self.continuous_a = p.continuous_current_a
        self.foldback = p.continuous_limit == "foldback"
        self.tau_s = p.thermal_time_constant_s
        self.release_a2 = p.foldback_release_fraction * self.continuous_a**2
        self.trip_a2 = self.continuous_a**2
        self.thermal_a2 = 0.0  # low-passed I², A²
        self.folded = False
        self._decay_dt = -1.0  # heat(): the dt_s of the cached decay factor, s
        self._decay = 0.0

    @property
    def limit_a(self) -> float:
        """Current limit now in force, A."""
        return self.continuous_a if self.folded else self.peak_a

    def output(self, volts: float, enable: bool) -> tuple[float, float, bool]:
        """(current A, torque N·m, saturated) for a command voltage."""
        if not enable:
            return 0.0, 0.0, False
        want = self.ka * volts
        lim = self.continuous_a if self.folded else self.peak_a
        if want > lim:
            return lim, self.kt * lim, True
        if want < -lim:
            return -lim, -self.kt * lim, True
        return want, self.kt * want, False

    def heat(self, current_a: float, dt_s: float) -> bool:
        """Advance the i²t state over dt_s at a constant current; True if the limit changed."""
        if not self.foldback:
            return False
        if dt_s != self._decay_dt:  # the decay over dt_s, kept while dt_s repeats (every lockstep period)
            self._decay_dt = dt_s
            self._decay = math.exp(-dt_s / self.tau_s)
        i2 = current_a * current_a
        x = self.thermal_a2 = i2 + (self.thermal_a2 - i2) * self._decay
        if self.folded:
            if x < self.release_a2:
                self.folded = False
                return True
        elif x >= self.trip_a2:
            self.folded = True
            return True
        return False


class IdealTorqueSource:
    """Ideal torque actuator: torque = card units × full_scale_nm (zero when drive enable is low)."""

    ideal = True
    folded = False
    thermal_a2 = 0.0

    def __init__(self, p: IdealTorqueParams):
        self.full_scale_nm = p.full_scale_nm

    @property
    def limit_a(self) -> float:
        return math.inf

    def output(self, volts: float, enable: bool) -> tuple[float, float, bool]:
        if not enable:
            return 0.0, 0.0, False
        return 0.0, volts / FULL_SCALE_V * self.full_scale_nm, False

    def heat(self, current_a: float, dt_s: float) -> bool:
        return False


def make_actuator(p):
    return IdealTorqueSource(p) if isinstance(p, IdealTorqueParams) else Amplifier(p)


class SensorChain:
    """Potentiometers, tachometers and the A/D of the card: true state → 8 channel voltages."""

    def __init__(
        self, sensors: SensorParams, channels: ChannelMap, seed: int, analog: AnalogFilterParams | None = None
    ):
        self.pot_ch = channels.pot_ai
        self.tach_ch = channels.tach_ai
        self.pot_gain = sensors.pot_rad_per_v
        self.pot_center = sensors.pot_center_rad
        self.tach_gain = sensors.tach_rad_s_per_v
        self.quantise = sensors.quantise
        sigma = [sensors.adc_noise_v] * N_ANALOG_INPUTS
        for ch in self.pot_ch:
            sigma[ch] = sensors.pot_noise_v
        for ch in self.tach_ch:
            sigma[ch] = sensors.tach_noise_v
        self.sigma = sigma
        self.adc_noise_v = sensors.adc_noise_v
        self.noisy = any(s > 0.0 for s in sigma)
        self._rng = random.Random(seed)  # the sensors' own noise
        self._burst_rng = random.Random(f"sim-noise-burst-{seed}")  # fault noise, a separate stream
        # analogue low-pass per sensor (None: unfiltered): [pot1, pot2], [tach1, tach2]
        analog = analog or AnalogFilterParams()
        self.pot_filters = [AnalogLowPass(f) for f in analog.pot_cutoff_hz] if analog.pot_cutoff_hz else None
        self.tach_filters = [AnalogLowPass(f) for f in analog.tach_cutoff_hz] if analog.tach_cutoff_hz else None

    def attach(self, plant) -> None:
        """Settle the analogue filters on the plant's state and advance them with its substeps."""
        if self.pot_filters is None and self.tach_filters is None:
            return
        r1, r2 = plant.tach_rates()
        self._settle(plant.q1, plant.q2, r1, r2)
        plant.observers.append(self._advance_filters)

    def _settle(self, q1: float, q2: float, r1: float, r2: float) -> None:
        if self.pot_filters:
            self.pot_filters[0].reset(self.pot_volts(0, q1))
            self.pot_filters[1].reset(self.pot_volts(1, q2))
        if self.tach_filters:
            self.tach_filters[0].reset(r1 / self.tach_gain[0])
            self.tach_filters[1].reset(r2 / self.tach_gain[1])

    def _advance_filters(self, h_s: float, q1: float, q2: float, r1: float, r2: float) -> None:
        if self.pot_filters:
            self.pot_filters[0].advance(h_s, self.pot_volts(0, q1))
            self.pot_filters[1].advance(h_s, self.pot_volts(1, q2))
        if self.tach_filters:
            self.tach_filters[0].advance(h_s, r1 / self.tach_gain[0])
            self.tach_filters[1].advance(h_s, r2 / self.tach_gain[1])

    def pot_volts(self, j: int, q_rad: float) -> float:
        """Noise-free potentiometer voltage of joint j at angle q (pinned at ±10 V), V."""
        delta = (q_rad - self.pot_center[j] + math.pi) % _TWO_PI - math.pi
        v = delta / self.pot_gain[j]
        return 10.0 if v > 10.0 else (-10.0 if v < -10.0 else v)

    def tach_volts(self, j: int, qd_rad_s: float) -> float:
        """Noise-free tachometer voltage of joint j at rate q̇, V."""
        return qd_rad_s / self.tach_gain[j]

    def sample(self, q1: float, q2: float, v1: float, v2: float, eff: SensorEffects) -> list[float]:
        """Voltages of all inputs as the A/D reports them, V."""
        volts = [0.0] * N_ANALOG_INPUTS
        pc0, pc1 = self.pot_ch
        tc0, tc1 = self.tach_ch
        tg = self.tach_gain
        volts[pc0] = self.pot_volts(0, q1)
        volts[pc1] = self.pot_volts(1, q2)
        volts[tc0] = v1 / tg[0]
        volts[tc1] = v2 / tg[1]
        if self.pot_filters:  # the analogue filter's output is what reaches the A/D
            volts[pc0] = self.pot_filters[0].y
            volts[pc1] = self.pot_filters[1].y
        if self.tach_filters:
            volts[tc0] = self.tach_filters[0].y
            volts[tc1] = self.tach_filters[1].y
        if self.noisy:
            _add_gauss(self._rng, volts, self.sigma)  # always one draw per channel: streams stay aligned
        if eff.any_channel:
            burst = self._burst_rng.gauss
            for ch in range(N_ANALOG_INPUTS):
                forced = eff.forced_v[ch]
                if forced is not None:
                    # open input: the rail exactly (open wiper), or 0 V + the A/D floor (open tach)
                    volts[ch] = forced + (0.0 if forced else burst(0.0, 1.0) * self.adc_noise_v)
                rms = eff.extra_rms_v[ch]
                if rms > 0.0:
                    volts[ch] += burst(0.0, 1.0) * rms
        if self.quantise:
            floor = math.floor
            for ch in range(N_ANALOG_INPUTS):
                code = floor(volts[ch] / LSB_V + 0.5)
                if code > ADC_CODE_MAX:
                    code = ADC_CODE_MAX
                elif code < ADC_CODE_MIN:
                    code = ADC_CODE_MIN
                volts[ch] = code * LSB_V
        else:
            for ch in range(N_ANALOG_INPUTS):
                v = volts[ch]
                if v > 10.0:
                    volts[ch] = 10.0
                elif v < -10.0:
                    volts[ch] = -10.0
        return volts

    def sample_clean(self, q1: float, q2: float, v1: float, v2: float) -> list[float]:
        """``sample(q1, q2, v1, v2, e)`` for a sample no fault acts on (``e`` without effects), V.

        The common case — noise on, 12-bit A/D, the noise stream at the start of a Box–Muller
        pair (``gauss_next`` None: 8 draws a sample keep it there) — in one pass: each pair of
        draws, then the two channels' noise and quantisation, the same operations in the same
        order as :meth:`sample` with :func:`_add_gauss` (per channel the steps are independent
        of the other channels, so fusing the passes changes no value). Anything else goes
        through :meth:`sample`. tests/test_simcycle_card.py holds the two equal value for value.
        """
        rng = self._rng
        if not (self.noisy and self.quantise) or rng.gauss_next is not None:  # type: ignore[attr-defined]
            return self.sample(q1, q2, v1, v2, _NO_EFFECTS)
        volts = [0.0] * N_ANALOG_INPUTS
        pc0, pc1 = self.pot_ch
        tc0, tc1 = self.tach_ch
        if self.pot_filters:  # the analogue filter's output is what reaches the A/D
            volts[pc0] = self.pot_filters[0].y
            volts[pc1] = self.pot_filters[1].y
        else:  # pot_volts, written out
            centre, gain = self.pot_center, self.pot_gain
            v = ((q1 - centre[0] + _PI) % _TWO_PI - _PI) / gain[0]
            volts[pc0] = 10.0 if v > 10.0 else (-10.0 if v < -10.0 else v)
            v = ((q2 - centre[1] + _PI) % _TWO_PI - _PI) / gain[1]
            volts[pc1] = 10.0 if v > 10.0 else (-10.0 if v < -10.0 else v)
        if self.tach_filters:
            volts[tc0] = self.tach_filters[0].y
            volts[tc1] = self.tach_filters[1].y
        else:
            tg = self.tach_gain
            volts[tc0] = v1 / tg[0]
            volts[tc1] = v2 / tg[1]
        rnd = rng.random
        sigma = self.sigma
        floor, cos, sin, sqrt, log = math.floor, math.cos, math.sin, math.sqrt, math.log
        lsb, lo, hi = LSB_V, ADC_CODE_MIN, ADC_CODE_MAX
        for ch in range(0, N_ANALOG_INPUTS, 2):
            # random.Random.gauss twice: a fresh pair, then its cached second value
            x2pi = rnd() * _GAUSS_TWOPI
            g2rad = sqrt(-2.0 * log(1.0 - rnd()))
            # ``+= (mu + z·sigma)·σ_ch`` with mu = 0, sigma = 1 (z·1.0 is z exactly), then the A/D
            code = floor((volts[ch] + (0.0 + cos(x2pi) * g2rad) * sigma[ch]) / lsb + 0.5)
            volts[ch] = (hi if code > hi else (lo if code < lo else code)) * lsb
            code = floor((volts[ch + 1] + (0.0 + sin(x2pi) * g2rad) * sigma[ch + 1]) / lsb + 0.5)
            volts[ch + 1] = (hi if code > hi else (lo if code < lo else code)) * lsb
        return volts


def _add_gauss(rng: random.Random, volts: list[float], sigma: list[float]) -> None:
    """``volts[ch] += rng.gauss(0.0, 1.0) * sigma[ch]`` for every channel, in channel order.

    ``random.Random.gauss`` written out (CPython's Box–Muller pair with its cached second value,
    ``gauss_next``), so the stream and every value are the method's own without its per-call
    overhead; tests/test_lean_units.py holds it against ``rng.gauss`` draw for draw.
    """
    rnd = rng.random
    nxt = rng.gauss_next  # type: ignore[attr-defined]
    cos, sin, sqrt, log = math.cos, math.sin, math.sqrt, math.log
    for ch in range(len(volts)):
        if nxt is None:
            x2pi = rnd() * _GAUSS_TWOPI
            g2rad = sqrt(-2.0 * log(1.0 - rnd()))
            z = cos(x2pi) * g2rad
            nxt = sin(x2pi) * g2rad
        else:
            z, nxt = nxt, None
        volts[ch] += (0.0 + z * 1.0) * sigma[ch]
    rng.gauss_next = nxt  # type: ignore[attr-defined]


_GAUSS_TWOPI = random.TWOPI  # type: ignore[attr-defined]
