"""Validated controller parameters (pydantic v2): one sub-model per control law of docs/domain/control-laws.md.

``ControllerParams`` holds every law's sub-model, each always present with defaults, so switching
``name`` alone switches the law.  Units are in every field description:

- independent-joint laws (pid, feedforward feedback part, nonlinear-pid, modulated-pd,
  phase-plane-pd) work in torque units: N·m/rad, N·m·s/rad, N·m/(rad·s);
- model-based laws (computed-torque, sliding-mode, robust-computed-torque) use the source's
  acceleration-domain gains: 1/s², 1/s, 1/s³ (the model estimate M̂ turns them into torque).

Diagonal gains are 2-element lists ``[joint 1, joint 2]`` (joint 2 is θ3 in SEPA serial mode).
The model estimate is *not* here: the configuration layer builds it (sepa.robots) and passes it
to :func:`sepa.controllers.create_controller`.

Defaults.  Where the source gives a gain set in rad units it is the default as printed.  Where the
source's set is in volts or in unstated units it is converted by
:func:`sepa.controllers.units.source_gains_to_params` with the assumption named in the
sub-model's docstring, so the original volts numbers stay reproducible.  The default values are
reasonable starting points for the two-cell rig, not tuned results.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from .units import source_gains_to_params

CONTROLLER_NAMES = (
    "pid",
    "feedforward",
    "computed-torque",
    "sliding-mode",
    "robust-computed-torque",
    "nonlinear-pid",
    "modulated-pd",
    "phase-plane-pd",
)
ControllerName = Literal[
    "pid",
    "feedforward",
    "computed-torque",
    "sliding-mode",
    "robust-computed-torque",
    "nonlinear-pid",
    "modulated-pd",
    "phase-plane-pd",
]

#: Ceilings per unit: no sane rig needs more (the two-cell rig's amplifiers give 1.29 N·m; a gain at
#: the ceiling saturates them at a fraction of a milliradian), yet each is far above every shipped,
#: spec or source gain set. They exist so a typo (1e12 for 1e2) is refused, not run.
MAX_NM_PER_RAD = 1e4  # N·m/rad: stiffness (pid, feedforward, nonlinear-pid, pd laws)
MAX_NM_PER_RAD2 = 1e5  # N·m/rad²: modulated-pd stiffness growth
MAX_NMS_PER_RAD = 1e3  # N·m·s/rad: damping
MAX_NMS_PER_RAD2 = 1e4  # N·m·s/rad²: modulated-pd damping decrease
MAX_NM_PER_RAD_S = 1e5  # N·m/(rad·s): integral gain in torque units
MAX_PER_S2 = 1e6  # 1/s²: acceleration-domain kp (ω_n = 1000 rad/s)
MAX_PER_S = 1e4  # 1/s: acceleration-domain kv, surface slopes Λ, reaching gain K
MAX_PER_S3 = 1e8  # 1/s³: acceleration-domain ki
MAX_RAD_S2 = 1e5  # rad/s² (or (rad/s²)/(rad/s)^α): reaching gains, disturbance bounds
MAX_BAND_RAD_S = 100.0  # rad/s: speed bands and boundary layers (beyond any joint speed limit)
MAX_INTEGRAL_NM = 1e3  # N·m: integral clamps in torque units
MAX_INTEGRAL_RAD_S2 = 1e6  # rad/s²: integral clamp of computed torque
MAX_DIMENSIONLESS = 1e3  # nonlinear-pid K0, |K1|
MAX_PER_RAD = 1e3  # 1/rad: nonlinear-pid K2
MAX_S_PER_RAD = 1e3  # s/rad: phase-plane sharpness k
MAX_EXPONENT = 20.0  # phase-plane exponent clip: Ω ≤ 1 + e^20 ≈ 4.9e8


def _range(lo: float | None, hi: float, strict_lo: bool = False):
    """A finite float in [lo, hi] (or (lo, hi] with strict_lo)."""
    bound = {"gt": lo} if strict_lo else ({"ge": lo} if lo is not None else {})
    return Annotated[float, Field(le=hi, allow_inf_nan=False, **bound)]


def _pair(item):
    """A per-joint pair [joint 1, joint 2] of ``item``."""
    return Annotated[list[item], Field(min_length=2, max_length=2)]


def _nonneg_pair(hi: float):
    return _pair(_range(0.0, hi))


def _pos_pair(hi: float):
    return _pair(_range(0.0, hi, strict_lo=True))


_Finite = Annotated[float, Field(allow_inf_nan=False)]
_NonNeg = Annotated[float, Field(ge=0, allow_inf_nan=False)]
_Pos = Annotated[float, Field(gt=0, allow_inf_nan=False)]
#: A per-joint pair [joint 1, joint 2] (no ceiling; the laws' fields use the bounded forms below).
FinitePair = Annotated[list[_Finite], Field(min_length=2, max_length=2)]
NonNegPair = Annotated[list[_NonNeg], Field(min_length=2, max_length=2)]
PosPair = Annotated[list[_Pos], Field(min_length=2, max_length=2)]


_IntegralLimitNm = Annotated[float, Field(gt=0, le=MAX_INTEGRAL_NM, allow_inf_nan=False)] | None
_INTEGRAL_LIMIT_NM_DOC = f"clamp |Ki ∫e| per joint, N·m, > 0 and ≤ {MAX_INTEGRAL_NM:g} (None = no clamp)"


def _rng(hi: float, unit: str, lo: str = "0") -> str:
    """The range as the field descriptions state it."""
    return f"{lo}…{hi:g} {unit}".rstrip()


# Converted source gain sets (see units.py for the unit assumptions).
_PID_RIG = source_gains_to_params("pid", speed_signal="pot")
_FF_RIG = source_gains_to_params("feedforward")
_CT_RIG = source_gains_to_params("computed-torque")
_RCT_RIG = source_gains_to_params("robust-computed-torque")
_NPID_RIG = source_gains_to_params("nonlinear-pid", speed_signal="pot")
_MPD_RIG = source_gains_to_params("modulated-pd", speed_signal="tach")
_PPD_RIG = source_gains_to_params("phase-plane-pd", speed_signal="tach")


def _default(values: dict, key: str):
    return lambda: list(values[key]) if isinstance(values[key], list) else values[key]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class _IntegralOptions(_Strict):
    anti_windup: bool = Field(
        True,
        description="conditional integration: while a joint's previous output was clamped, do not "
        "integrate that joint's error if it would push the output further into the clamp "
        "(integration resumes at once when the error reverses, so the integral unwinds)",
    )


class _FrictionEstimate(_Strict):
    include_friction: bool = Field(
        True, description="add the estimate's friction F̂ = f sgn(w) + b w (N·m); false drops it"
    )
    friction_sign_band_rad_s: _range(0.0, MAX_BAND_RAD_S) = Field(
        0.05,
        description="smooth sign for F̂: sgn(w) is replaced by clip(w / band, −1, 1) within this "
        f"speed band, rad/s, 0…{MAX_BAND_RAD_S:g} (0 = exact sign; a noisy speed then chatters the Coulomb term by ±f)",
    )


class _MeasuredFrictionEstimate(_FrictionEstimate):
    friction_speed: Literal["measured", "reference"] = Field(
        "measured",
        description="speed w fed to F̂: 'measured' (θ̇, the source's F̂(θ̇); smoothed by the band) "
        "or 'reference' (θ̇d: noise-free, no feedback through the friction term)",
    )


class PidParams(_IntegralOptions):
    """docs/domain/control-laws.md#independent-joint-pid P, PI, PD, PID: u = Kp e + Kd ė + Ki ∫e dt (+ Ĝ(θ)); the
    variant is set by zero gains.

    Defaults: the source's (kp 3, kv 1, ki 0.3) read as sensor volts -> command volts, the
    derivative on the differentiated potentiometer signal (units.py), i.e. 2.79 N·m/rad,
    0.930 N·m·s/rad, 0.279 N·m/(rad·s); about critically damped on the rig model.
    """

    kp: _pos_pair(MAX_NM_PER_RAD) = Field(
        default_factory=_default(_PID_RIG, "kp"),
        description=f"proportional gain per joint, N·m/rad, > 0 and ≤ {MAX_NM_PER_RAD:g} (every variant has the P term)",
    )
    kd: _nonneg_pair(MAX_NMS_PER_RAD) = Field(
        default_factory=_default(_PID_RIG, "kd"),
        description=f"derivative gain per joint, N·m·s/rad, {_rng(MAX_NMS_PER_RAD, '')}",
    )
    ki: _nonneg_pair(MAX_NM_PER_RAD_S) = Field(
        default_factory=_default(_PID_RIG, "ki"),
        description=f"integral gain per joint, N·m/(rad·s), {_rng(MAX_NM_PER_RAD_S, '')} (0 = no integral)",
    )
    derivative_on: Literal["error", "measurement"] = Field(
        "measurement",
        description="'measurement': damp −θ̇ (set-point variant, the source's default for "
        "regulation); 'error': damp ė = θ̇d − θ̇ (tracking variant)",
    )
    gravity_compensation: bool = Field(False, description="add the estimate's gravity Ĝ(θ), N·m (vertical robots)")
    integral_limit_nm: _IntegralLimitNm = Field(None, description=_INTEGRAL_LIMIT_NM_DOC)


class FeedforwardParams(_IntegralOptions, _FrictionEstimate):
    """docs/domain/control-laws.md#feed-forward τ = τ_model(θd, θ̇d, θ̈d) + Kp e + Kv ė + Ki ∫e, τ_model = M̂(θd)θ̈d + V̂ + Ĝ(θd) + F̂(θ̇d).

    Defaults: the source's rig set (Kp 5, Kv 0.08/0.05, Ki 2.5 in V/V, V/(V/s), V/(V·s)) converted
    to torque units; τ_model is computed in N·m here, so only these feedback gains convert.
    """

    kp: _pos_pair(MAX_NM_PER_RAD) = Field(
        default_factory=_default(_FF_RIG, "kp"),
        description=f"proportional gain per joint, N·m/rad, > 0 and ≤ {MAX_NM_PER_RAD:g} (the feedback that corrects the model)",
    )
    kv: _nonneg_pair(MAX_NMS_PER_RAD) = Field(
        default_factory=_default(_FF_RIG, "kv"),
        description=f"derivative gain on ė per joint, N·m·s/rad, {_rng(MAX_NMS_PER_RAD, '')}",
    )
    ki: _nonneg_pair(MAX_NM_PER_RAD_S) = Field(
        default_factory=_default(_FF_RIG, "ki"),
        description=f"integral gain per joint, N·m/(rad·s), {_rng(MAX_NM_PER_RAD_S, '')}",
    )
    integral_limit_nm: _IntegralLimitNm = Field(None, description=_INTEGRAL_LIMIT_NM_DOC)
    max_table_cycles: int = Field(
        2_000_000,
        ge=0,
        le=50_000_000,
        description="largest τ_model table prepare() builds, cycles "
        "(16 bytes each); beyond it τ_model is computed online",
    )


class ComputedTorqueParams(_IntegralOptions, _MeasuredFrictionEstimate):
    """docs/domain/control-laws.md#computed-torque τ = M̂(θ)(θ̈d + Kv ė + Kp e + Ki ∫e) + V̂ + Ĝ + F̂; acceleration-domain gains.

    Refused unless Routh–Hurwitz stable per joint: without integral (ki = 0) kp > 0, kv > 0; with
    integral kv > 0, ki > 0, kv·kp > ki.  Defaults: the rig set (100, 20, 80), errors in rad.
    """

    kp: _nonneg_pair(MAX_PER_S2) = Field(
        default_factory=_default(_CT_RIG, "kp"),
        description=f"position gain per joint, 1/s², {_rng(MAX_PER_S2, '')} (Routh–Hurwitz below)",
    )
    kv: _nonneg_pair(MAX_PER_S) = Field(
        default_factory=_default(_CT_RIG, "kv"), description=f"velocity gain per joint, 1/s, {_rng(MAX_PER_S, '')}"
    )
    ki: _nonneg_pair(MAX_PER_S3) = Field(
        default_factory=_default(_CT_RIG, "ki"),
        description=f"integral gain per joint, 1/s³, {_rng(MAX_PER_S3, '')} (0 = no integral)",
    )
    integral_limit_rad_s2: _range(0.0, MAX_INTEGRAL_RAD_S2, strict_lo=True) | None = Field(
        None, description=f"clamp |Ki ∫e| per joint, rad/s², > 0 and ≤ {MAX_INTEGRAL_RAD_S2:g} (None = no clamp)"
    )

    @model_validator(mode="after")
    def _routh_hurwitz(self) -> "ComputedTorqueParams":
        for j in range(2):
            kp, kv, ki = self.kp[j], self.kv[j], self.ki[j]
            where = f"computed_torque joint {j + 1}"
            if ki == 0.0:
                if not (kp > 0.0 and kv > 0.0):
                    raise ValueError(
                        f"{where} is not stable by Routh–Hurwitz (ë + kv ė + kp e = 0 needs kp > 0 and kv > 0): "
                        f"got kp = {kp:g} 1/s², kv = {kv:g} 1/s"
                    )
            else:
                if not kv > 0.0:
                    raise ValueError(
                        f"{where} with integral is not stable by Routh–Hurwitz: needs kv > 0, got kv = {kv:g} 1/s"
                    )
                if not kv * kp > ki:
                    raise ValueError(
                        f"{where} with integral is not stable by Routh–Hurwitz: needs kv·kp > ki, "
                        f"got kv·kp = {kv:g}·{kp:g} = {kv * kp:g} ≤ ki = {ki:g} 1/s³"
                    )
        return self


class SlidingModeParams(_MeasuredFrictionEstimate):
    """docs/domain/control-laws.md#sliding-mode σ = Λe + ė, τ = M̂(θ̈d + Λė + Q̃ sw(σ)) + V̂ + Ĝ + F̂, Q̃ = Q + f.

    sw = sgn(σ) ('sign') or sat(σ/φ) ('boundary-layer'); inside the layer the law equals computed
    torque with Kv = Λ + Q̃/φ, Kp = Q̃Λ/φ.  The source gives no gains; the defaults (Λ 5, Q 5, f 5,
    φ 0.5 rad/s) give Kv = 25 1/s, Kp = 100 1/s² inside the layer, like the rig's computed torque.
    """

    lam: _pos_pair(MAX_PER_S) = Field(
        default_factory=lambda: [5.0, 5.0], description=f"surface slope Λ per joint, 1/s, > 0 and ≤ {MAX_PER_S:g}"
    )
    q: _nonneg_pair(MAX_RAD_S2) = Field(
        default_factory=lambda: [5.0, 5.0], description=f"reaching gain Q per joint, rad/s², {_rng(MAX_RAD_S2, '')}"
    )
    disturbance_bound: _nonneg_pair(MAX_RAD_S2) = Field(
        default_factory=lambda: [5.0, 5.0],
        description=f"bound f on |M⁻¹ T_d| per joint (an acceleration), rad/s², {_rng(MAX_RAD_S2, '')}",
    )
    switching: Literal["sign", "boundary-layer"] = Field(
        "boundary-layer", description="'sign': sgn(σ) (chatters when sampled); 'boundary-layer': sat(σ/φ)"
    )
    boundary_layer: _pos_pair(MAX_BAND_RAD_S) = Field(
        default_factory=lambda: [0.5, 0.5],
        description=f"boundary-layer width φ per joint, rad/s (units of σ), > 0 and ≤ {MAX_BAND_RAD_S:g}",
    )

    @model_validator(mode="after")
    def _reaching_gain(self) -> "SlidingModeParams":
        for j in range(2):
            if not self.q[j] + self.disturbance_bound[j] > 0.0:
                raise ValueError(
                    f"sliding_mode joint {j + 1}: the effective reaching gain Q̃ = q + disturbance_bound must be > 0"
                )
        return self

    def effective_gain(self) -> list[float]:
        """Q̃ = Q + f per joint, rad/s²."""
        return [self.q[j] + self.disturbance_bound[j] for j in range(2)]


class RobustComputedTorqueParams(_MeasuredFrictionEstimate):
    """docs/domain/control-laws.md#robust-computed-torque τ = M̂{θ̈d + (K+Λ)ė + KΛe + Ψ(σ)} + V̂ + Ĝ + F̂, Ψi = qi |σi|^α sgn σi, σ = Λe + ė.

    Reaching law σ̇i = −ki σi − qi |σi|^α sgn σi (finite time).  Defaults: the rig set
    K (9, 8), Λ (10, 10), q (5, 8), α 0.7.
    """

    k: _pos_pair(MAX_PER_S) = Field(
        default_factory=_default(_RCT_RIG, "k"),
        description=f"linear reaching gain K per joint, 1/s, > 0 and ≤ {MAX_PER_S:g}",
    )
    lam: _pos_pair(MAX_PER_S) = Field(
        default_factory=_default(_RCT_RIG, "lam"),
        description=f"surface slope Λ per joint, 1/s, > 0 and ≤ {MAX_PER_S:g}",
    )
    q: _pos_pair(MAX_RAD_S2) = Field(
        default_factory=_default(_RCT_RIG, "q"),
        description=f"power-rate gain q per joint, (rad/s²)/(rad/s)^α, > 0 and ≤ {MAX_RAD_S2:g}",
    )
    alpha: float = Field(
        _RCT_RIG["alpha"], gt=0.0, lt=1.0, description="power-rate exponent α, 0 < α < 1 (dimensionless)"
    )
    include_coriolis: bool = Field(
        True, description="include V̂(θ, θ̇); false = the variant that drops the Coriolis estimate"
    )


class NonlinearPidParams(_IntegralOptions):
    """docs/domain/control-laws.md#nonlinear-pid ẽ = K(e)·e, u = kp ẽ + kv dẽ/dt + ki ∫ẽ dt (+ Ĝ(θ)).

    hyperbolic K(e) = K0 + K1 (1 − 2/(exp(K2 e) + exp(−K2 e)));
    sigmoidal  K(e) = K0 + K1 (2/(1 + exp(−K2 |e|)) − 1)  (the even, sector-bounded form).
    dẽ/dt by the chain rule, (K(e) + e K'(e))·ė with the measured/filtered ė.  Defaults: the
    source's hyperbolic set K0 = K1 = 0.5, K2 = 0.5 1/V (-> 1.685 1/rad), kp/kv/ki as pid's.
    """

    shape: Literal["hyperbolic", "sigmoidal"] = Field("hyperbolic", description="gain shape K(e)")
    k0: _nonneg_pair(MAX_DIMENSIONLESS) = Field(
        default_factory=_default(_NPID_RIG, "k0"),
        description=f"K0 = K(0) per joint, dimensionless, {_rng(MAX_DIMENSIONLESS, '')}",
    )
    k1: _pair(_range(-MAX_DIMENSIONLESS, MAX_DIMENSIONLESS)) = Field(
        default_factory=_default(_NPID_RIG, "k1"),
        description=f"K1 = K(∞) − K(0) per joint, dimensionless, −{MAX_DIMENSIONLESS:g}…{MAX_DIMENSIONLESS:g} (k0 + k1 > 0)",
    )
    k2: _nonneg_pair(MAX_PER_RAD) = Field(
        default_factory=_default(_NPID_RIG, "k2"),
        description=f"K2 error scale per joint, 1/rad, {_rng(MAX_PER_RAD, '')}",
    )
    kp: _pos_pair(MAX_NM_PER_RAD) = Field(
        default_factory=_default(_NPID_RIG, "kp"),
        description=f"proportional gain on ẽ per joint, N·m/rad, > 0 and ≤ {MAX_NM_PER_RAD:g}",
    )
    kv: _nonneg_pair(MAX_NMS_PER_RAD) = Field(
        default_factory=_default(_NPID_RIG, "kv"),
        description=f"derivative gain on dẽ/dt per joint, N·m·s/rad, {_rng(MAX_NMS_PER_RAD, '')}",
    )
    ki: _nonneg_pair(MAX_NM_PER_RAD_S) = Field(
        default_factory=_default(_NPID_RIG, "ki"),
        description=f"integral gain on ẽ per joint, N·m/(rad·s), {_rng(MAX_NM_PER_RAD_S, '')}",
    )
    gravity_compensation: bool = Field(False, description="add the estimate's gravity Ĝ(θ), N·m (vertical robots)")
    integral_limit_nm: _IntegralLimitNm = Field(None, description=_INTEGRAL_LIMIT_NM_DOC.replace("Ki ∫e", "ki ∫ẽ"))

    @model_validator(mode="after")
    def _sector(self) -> "NonlinearPidParams":
        for j in range(2):
            if not self.k0[j] + self.k1[j] > 0.0:
                raise ValueError(
                    f"nonlinear_pid joint {j + 1}: K(e) must stay positive (sector-bounded): needs k0 + k1 > 0, "
                    f"got {self.k0[j]:g} + {self.k1[j]:g}"
                )
        return self


class ModulatedPdParams(_Strict):
    """docs/domain/control-laws.md#modulated-pd u = (k0 + k1|e|) e − max(min_damping, b0 − b1|e|) θ̇ (+ Ĝ(θ)).

    The damping b0 − b1|e| of the source turns negative for |e| > b0/b1; it is clamped at
    ``min_damping`` (≥ 0), so the damping is never negative.  Defaults: the source's
    (3, 4, 20, 5) read as sensor volts -> command volts with the speed in tachometer volts.
    """

    k0: _pos_pair(MAX_NM_PER_RAD) = Field(
        default_factory=_default(_MPD_RIG, "k0"),
        description=f"P gain at zero error per joint, N·m/rad, > 0 and ≤ {MAX_NM_PER_RAD:g}",
    )
    k1: _nonneg_pair(MAX_NM_PER_RAD2) = Field(
        default_factory=_default(_MPD_RIG, "k1"),
        description=f"P gain growth with |e| per joint, N·m/rad², {_rng(MAX_NM_PER_RAD2, '')}",
    )
    b0: _nonneg_pair(MAX_NMS_PER_RAD) = Field(
        default_factory=_default(_MPD_RIG, "b0"),
        description=f"damping at zero error per joint, N·m·s/rad, {_rng(MAX_NMS_PER_RAD, '')}",
    )
    b1: _nonneg_pair(MAX_NMS_PER_RAD2) = Field(
        default_factory=_default(_MPD_RIG, "b1"),
        description=f"damping decrease with |e| per joint, N·m·s/rad², {_rng(MAX_NMS_PER_RAD2, '')}",
    )
    min_damping: _nonneg_pair(MAX_NMS_PER_RAD) = Field(
        default_factory=lambda: [0.0, 0.0],
        description=f"floor of the damping b0 − b1|e| per joint, N·m·s/rad, {_rng(MAX_NMS_PER_RAD, '')}",
    )
    gravity_compensation: bool = Field(False, description="add the estimate's gravity Ĝ(θ), N·m (vertical robots)")


class PhasePlanePdParams(_IntegralOptions):
    """docs/domain/control-laws.md#phase-plane-pd τ = Kp e − Ω Kv θ̇ + Ĝ(θ) (+ Ki ∫e), Ωi = 1 + exp(−ki ψi), ψi = λi|ei| − |θ̇i|.

    The exponent −kψ is clipped at ``max_exponent``, so 1 ≤ Ω ≤ 1 + e^max_exponent.  In a sampled
    loop the braking damping Ω·Kv must stay below about 2·M/dt (M the joint's inertia, dt the
    period) or the braking itself oscillates: keep (1 + e^max_exponent)·Kv·dt/M < 2.
    Defaults: the source's rig set (Kp 5, 3; Kv 14; λ 0.025; k 40) read as sensor volts ->
    command volts with the speed in tachometer volts: Kp 4.65/2.79 N·m/rad, Kv 0.517 N·m·s/rad,
    λ 0.630 1/s, k 5.35 s/rad.  The source's simulation set is Kp 9, Kv 4.5, λ 2, k 2 (rad units).
    """

    kp: _pos_pair(MAX_NM_PER_RAD) = Field(
        default_factory=_default(_PPD_RIG, "kp"),
        description=f"proportional gain per joint, N·m/rad, > 0 and ≤ {MAX_NM_PER_RAD:g}",
    )
    kv: _nonneg_pair(MAX_NMS_PER_RAD) = Field(
        default_factory=_default(_PPD_RIG, "kv"),
        description=f"least damping gain per joint, N·m·s/rad, {_rng(MAX_NMS_PER_RAD, '')}",
    )
    lam: _nonneg_pair(MAX_PER_S) = Field(
        default_factory=_default(_PPD_RIG, "lam"),
        description=f"phase-plane line slope λ per joint, 1/s, {_rng(MAX_PER_S, '')}",
    )
    k: _nonneg_pair(MAX_S_PER_RAD) = Field(
        default_factory=_default(_PPD_RIG, "k"),
        description=f"modulation sharpness k per joint, s/rad, {_rng(MAX_S_PER_RAD, '')}",
    )
    max_exponent: float = Field(
        4.0,
        ge=0.0,
        le=MAX_EXPONENT,
        description=f"upper clip of the exponent −kψ (dimensionless), 0…{MAX_EXPONENT:g}: Ω ≤ 1 + e^max_exponent",
    )
    ki: _nonneg_pair(MAX_NM_PER_RAD_S) = Field(
        default_factory=lambda: [0.0, 0.0],
        description=f"optional integral gain per joint, N·m/(rad·s), {_rng(MAX_NM_PER_RAD_S, '')} (0 = off)",
    )
    integral_limit_nm: _IntegralLimitNm = Field(None, description=_INTEGRAL_LIMIT_NM_DOC)
    gravity_compensation: bool = Field(
        True, description="add the estimate's gravity Ĝ(θ), N·m (part of the law; needs a model)"
    )


class ControllerParams(_Strict):
    """The controller section: which law runs (``name``) and every law's parameters."""

    name: ControllerName = Field("pid", description="control law: one of " + ", ".join(CONTROLLER_NAMES))
    pid: PidParams = Field(default_factory=PidParams)
    feedforward: FeedforwardParams = Field(default_factory=FeedforwardParams)
    computed_torque: ComputedTorqueParams = Field(default_factory=ComputedTorqueParams)
    sliding_mode: SlidingModeParams = Field(default_factory=SlidingModeParams)
    robust_computed_torque: RobustComputedTorqueParams = Field(default_factory=RobustComputedTorqueParams)
    nonlinear_pid: NonlinearPidParams = Field(default_factory=NonlinearPidParams)
    modulated_pd: ModulatedPdParams = Field(default_factory=ModulatedPdParams)
    phase_plane_pd: PhasePlanePdParams = Field(default_factory=PhasePlanePdParams)

    def law(self, name: str | None = None) -> BaseModel:
        """The sub-model of law ``name`` (default: the selected ``self.name``)."""
        name = self.name if name is None else name
        if name not in CONTROLLER_NAMES:
            raise ValueError(f"unknown controller {name!r}: expected one of {', '.join(CONTROLLER_NAMES)}")
        return getattr(self, PARAMS_KEYS[name])


#: Law name -> key of its sub-model in ControllerParams.
PARAMS_KEYS = {name: name.replace("-", "_") for name in CONTROLLER_NAMES}
