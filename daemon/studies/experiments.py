"""`sepa study experiments`: the source's rig experiments replayed on the simulated rig, side by side.

Every configuration in ``config/source/`` (one per experiment of the source on the rig, issue 14)
runs once in lockstep (simulated time, seeded noise: deterministic), through the daemon's own
``Runtime`` — the same loop, guards and recorder as `sepa run`, a real MCAP log per run, read back.
From those logs the study computes what the source reported (the largest tracking error per joint,
overshoot, saturation, oscillation, rise time, residual offset, convergence from a disturbed start)
and sets it beside the source's figure (:data:`SOURCE_FIGURES`) and each qualitative finding
(:func:`findings`). A last table replays the fast-sine robust run with each plant effect the source
named (``sim.effects``, the tachometer noise, the sampling rate) at a physically plausible value
(:data:`EFFECT_VARIANTS`) — none tuned to the source's number.

Disturbed start (experiment 3): the source let the controller pull the arm in from where it stood,
0.35/0.52 rad off the reference. `sepa run` plans an approach instead and refuses an arm more than
``trajectory.start_tolerance_rad`` (≤ 0.1 rad) off; the study replays the source's procedure by
starting the controller on the measured arm (:class:`_DisturbedStartRuntime`), and says so.

Errors are the logged ``error_rad`` (reference minus measured potentiometer angle, rad) over the
tracking phase; times in s; saturation = fraction of tracking cycles with an output clamped.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from sepa.config import load_config
from sepa.errors import SepaError
from sepa.recorder.reader import read_log
from sepa.run import Runtime
from sepa.states import STATE_CODES

#: where the source configurations live (the repository's config/source/)
SOURCE_CONFIG_DIR = Path(__file__).resolve().parents[2] / "config" / "source"

#: The source's reported figures from its rig, rad (max |error| per joint, "≈"): data of this project,
#: from the source study's robust-control chapter (docs/domain/experiments.md, experiments 4–6).
SOURCE_FIGURES: dict[str, float] = {"04-robust-slow": 0.05, "05-robust-medium": 0.05, "06-robust-fast": 0.2}

#: experiment number -> what the source reported, in its words (docs/domain/experiments.md)
SOURCE_STATEMENTS: dict[int, str] = {
    1: "feed-forward: good at low speed, poor at each reversal of motion (stiction)",
    2: "computed torque better than feed-forward; the slower sine better than the faster",
    3: "from a disturbed start feed-forward converges slowly, computed torque quickly",
    4: "robust CT ≈ 0.05 rad on the slow sine",
    5: "robust CT ≈ 0.05 rad on the medium sine",
    6: "robust CT ≈ 0.2 rad on the fast sine",
    7: "the sampling rate is the most effective parameter",
    8: "P, PI oscillate (nonlinear less); PI case II into the singularity; PD/PID linear ≈ nonlinear; "
    "linear PID (higher gains) beats stiction, nonlinear not; overshoot in all",
    9: "on a sine the higher linear gains track best; linear ≈ nonlinear",
    10: "modulated PD rises faster than linear PD; overshoots where the outputs saturate; offsets remain",
    11: "phase-plane PD: no overshoot, no saturation; small dry-friction offsets",
}

#: The plant effects the source named, each at a physically plausible value (why: the third field).
_LAG = ["sim.effects.current_time_constant_s=0.0002"]
_SOFT = [
    "sim.effects.compliance.stiffness_nm_per_rad=[300,300]",
    "sim.effects.compliance.damping_nms_per_rad=[0.02,0.02]",
]
_STIFF = [
    "sim.effects.compliance.stiffness_nm_per_rad=[2600,2600]",
    "sim.effects.compliance.damping_nms_per_rad=[0.058,0.058]",
]
_PASSIVE = ["sim.effects.unactuated_friction.static_nm=0.03", "sim.effects.unactuated_friction.viscous_nms=0.003"]
_ALL = _LAG + _SOFT + _PASSIVE

#: Variants of the robust runs (experiments 4–6): label, configuration, --set overrides, why this value.
EFFECT_VARIANTS: list[tuple[str, str, list[str], str]] = [
    ("as configured", "06-robust-fast", [], "30 mV tach noise, rigid drives, instantaneous current"),
    (
        "tach noise 0 mV",
        "06-robust-fast",
        ["sim.sensors.tach_noise_v=0"],
        "no pickup at all: the noise's share of the error",
    ),
    (
        "sampling 1 kHz",
        "06-robust-fast",
        ["loop.rate_hz=1000", "signals.tach_cutoff_hz=499"],
        "experiment 7: the rate the source could not reach (digital filter again just under Nyquist)",
    ),
    (
        "current lag 0.2 ms",
        "06-robust-fast",
        _LAG,
        "a current loop of ≈ 800 Hz bandwidth, the slow end for a PWM current amplifier on a low-inductance motor",
    ),
    (
        "compliance 300 N·m/rad",
        "06-robust-fast",
        _SOFT,
        "a 6 mm steel shaft 30 mm long (G·πd⁴/32L ≈ 335 N·m/rad), 5 % damping of the rotor mode (≈ 240 Hz)",
    ),
    (
        "compliance 2600 N·m/rad",
        "06-robust-fast",
        _STIFF,
        "a 10 mm steel shaft 30 mm long (≈ 2600 N·m/rad), 5 % damping (rotor mode ≈ 710 Hz)",
    ),
    (
        "unactuated friction 0.03 N·m",
        "06-robust-fast",
        _PASSIVE,
        "a third of the measured breakaway in the two passive joints, split out of it (readings unchanged)",
    ),
    ("all effects", "06-robust-fast", _ALL, "current lag, the softer shaft and the passive friction together"),
    ("all effects, slow sine", "04-robust-slow", _ALL, "the same plant on the slow sine: speed dependence"),
    ("all effects, medium sine", "05-robust-medium", _ALL, "the same plant on the medium sine"),
]

#: Tachometer-noise sensitivity (the level has no source figure): configuration, noise at the A/D in V RMS.
NOISE_VARIANTS: list[tuple[str, float]] = [
    ("06-robust-fast", 0.0),
    ("06-robust-fast", 0.01),
    ("06-robust-fast", 0.03),
    ("11-phase-plane-pd", 0.0),
    ("11-phase-plane-pd", 0.01),
    ("11-phase-plane-pd", 0.03),
]

#: |error| below which a disturbed start counts as pulled in, rad
CONVERGED_RAD = 0.05
#: a "better"/"faster" between two single noisy runs needs this ratio (smaller differences count as none)
MARGIN = 1.1
#: hysteresis of the oscillation count (sign changes of the error after a step), rad
OSCILLATION_BAND_RAD = 0.01


@dataclass
class RunMetrics:
    """What one replay measured (see the module docstring for definitions)."""

    name: str
    config: str
    overrides: list[str]
    state: str
    trips: list[dict]
    max_error_rad: list[float]
    rms_error_rad: list[float]
    saturation_fraction: float
    steps: list[dict] = field(
        default_factory=list
    )  # single steps only: overshoot %, rise s, final error rad, sign changes
    converged_s: float | None = None  # disturbed start: time to |e| < CONVERGED_RAD on both joints
    max_error_at_reversal: bool | None = None  # sine: the largest error falls where |θ̇d| < 30 % of its peak
    min_sin_phi: float = 1.0  # smallest |sin(θ2 − θ1)| measured
    wall_s: float = 0.0

    @property
    def worst_rad(self) -> float:
        return max(self.max_error_rad)

    def to_json_dict(self) -> dict:
        d = dict(self.__dict__)
        d["worst_rad"] = self.worst_rad
        return d


class _DisturbedStartRuntime(Runtime):
    """A Runtime whose controller starts on the measured arm wherever it is (the source's disturbed start).

    The start check is still logged; only the approach/refusal of `sepa run` is skipped.
    """

    def _plan_start(self, q_meas, qd_meas):
        start = np.asarray(self.trajectory.start(), dtype=float)
        q = np.asarray(q_meas, dtype=float)
        self.recorder.put_event(
            0.0,
            "start_check",
            measured_q_rad=q.tolist(),
            measured_qd_rad_s=list(map(float, qd_meas)),
            start_q_rad=start.tolist(),
            error_rad=(start - q).tolist(),
            tolerance_rad=self.cfg.trajectory.start_tolerance_rad,
            approach=False,
            note="sepa study experiments: disturbed start replayed as the source did",
        )
        return None


def _single_steps(traj) -> list[tuple[int, float, float]]:
    """(index, step time, next step time) of the single steps: held at least 1 s, and from a set point held
    at least 1 s (both halves of a double step excluded: their sizes do not describe the motion)."""
    steps = traj.steps() or []
    out = []
    prev_t = 0.0 if not steps else steps[0][0] - 1.0  # the start is held before the first step
    for k, (t0, _target) in enumerate(steps):
        t1 = steps[k + 1][0] if k + 1 < len(steps) else math.inf
        if t1 - t0 >= 1.0 and t0 - prev_t >= 1.0:
            out.append((k, t0, t1))
        prev_t = t0
    return out


def _step_metrics(cycles, traj) -> list[dict]:
    steps = traj.steps() or []
    track = cycles[cycles["state"] == STATE_CODES["tracking"]]
    t, q, e = track["ref_t_s"], track["q_raw_rad"], track["error_rad"]
    out = []
    for k, t0, t1 in _single_steps(traj):
        if not len(t) or t0 >= t[-1]:
            break  # the run ended before this step
        prev = np.asarray(steps[k - 1][1] if k else traj.start(), float)
        target = np.asarray(steps[k][1], float)
        win = (t >= t0) & (t < min(t1, t[-1] + 1.0 if len(t) else t1))
        entry = {
            "t_s": float(t0),
            "size_rad": (target - prev).tolist(),
            "overshoot_pct": [],
            "rise_s": [],
            "final_error_rad": [],
            "sign_changes": [],
        }
        for j in range(2):
            size = target[j] - prev[j]
            qj, tj, ej = q[win, j], t[win], e[win, j]
            if abs(size) < 1e-9 or len(qj) == 0:
                for key in ("overshoot_pct", "rise_s", "final_error_rad", "sign_changes"):
                    entry[key].append(None)
                continue
            d = math.copysign(1.0, size)
            entry["overshoot_pct"].append(max(0.0, 100.0 * float(np.max((qj - target[j]) * d)) / abs(size)))
            reached = np.nonzero((qj - prev[j]) * d >= 0.9 * abs(size))[0]
            entry["rise_s"].append(float(tj[reached[0]] - t0) if len(reached) else None)
            tail = tj >= tj[-1] - 0.2
            entry["final_error_rad"].append(float(np.mean(np.abs(ej[tail]))))
            entry["sign_changes"].append(_sign_changes(ej))
        out.append(entry)
    return out


def _sign_changes(e: np.ndarray) -> int:
    """Sign changes of an error with hysteresis ±OSCILLATION_BAND_RAD (the set point crossed and left)."""
    n, side = 0, 0
    for x in e:
        s = 1 if x > OSCILLATION_BAND_RAD else (-1 if x < -OSCILLATION_BAND_RAD else 0)
        if s and side and s != side:
            n += 1
        if s:
            side = s
    return n


def run_one(name: str, config: Path, overrides: list[str], workdir: Path, disturbed: bool = False) -> RunMetrics:
    """Replay one configuration in lockstep; metrics from its log. Raises SepaError if it cannot start."""
    ov = ["sim.time_base=lockstep"] + list(overrides)
    loaded = load_config(config, ov)
    cls = _DisturbedStartRuntime if disturbed else Runtime
    t0 = time.perf_counter()
    rt = cls(loaded, workdir / f"{name}-{len(list(workdir.iterdir()))}.mcap")
    rt.start()
    try:
        rt.loop.run(rt.task())
    finally:
        result = rt.finish()
    summary = rt.summary(result)
    log = read_log(result.parts)
    cycles = log.cycles
    track = cycles[cycles["state"] == STATE_CODES["tracking"]]
    e = track["error_rad"]
    sat = float(np.mean(track["saturation_mask"] != 0)) if len(track) else 0.0
    q = track["q_raw_rad"]
    min_sin = float(np.min(np.abs(np.sin(q[:, 1] - q[:, 0])))) if len(q) else 1.0
    m = RunMetrics(
        name=name,
        config=str(config),
        overrides=list(overrides),
        state=summary["state"],
        trips=summary["trips"],
        max_error_rad=[j["max_error_rad"] for j in summary["joints"]],
        rms_error_rad=[j["rms_error_rad"] for j in summary["joints"]],
        saturation_fraction=sat,
        min_sin_phi=min_sin,
    )
    if rt.trajectory.steps():
        m.steps = _step_metrics(cycles, rt.trajectory)
    elif len(track):
        qd_ref = np.abs(track["qd_ref_rad_s"])
        i, j = np.unravel_index(int(np.argmax(np.abs(e))), e.shape)
        m.max_error_at_reversal = bool(qd_ref[i, j] < 0.3 * float(np.max(qd_ref[:, j])))
        if disturbed:
            inside = np.all(np.abs(e) < CONVERGED_RAD, axis=1)
            # converged: inside from some cycle on, for good
            outside = np.nonzero(~inside)[0]
            if not len(outside):
                m.converged_s = 0.0
            elif outside[-1] + 1 < len(track):
                m.converged_s = float(track["t_s"][outside[-1] + 1] - track["t_s"][0])
    for part in result.parts:
        Path(part).unlink(missing_ok=True)
    m.wall_s = time.perf_counter() - t0
    return m


@dataclass
class Finding:
    number: int
    statement: str
    evidence: str
    holds: bool | None  # None: not reproducible here (the table says why)

    def __post_init__(self):
        if self.holds is not None:
            self.holds = bool(self.holds)  # numpy comparisons give numpy booleans


@dataclass
class ExperimentsResult:
    runs: dict[str, RunMetrics]
    effects: list[tuple[str, str, RunMetrics]]
    findings: list[Finding]
    wall_s: float
    noise: list[tuple[float, RunMetrics]] = field(default_factory=list)  # (tach noise V RMS, run)

    def to_json_dict(self) -> dict:
        return {
            "runs": {k: v.to_json_dict() for k, v in self.runs.items()},
            "effects": [{"label": lab, "why": why, **m.to_json_dict()} for lab, why, m in self.effects],
            "findings": [f.__dict__ for f in self.findings],
            "source_figures_rad": SOURCE_FIGURES,
            "tach_noise": [{"tach_noise_v": v, **m.to_json_dict()} for v, m in self.noise],
            "wall_s": self.wall_s,
        }


def source_configs(directory: Path = SOURCE_CONFIG_DIR) -> list[Path]:
    """Every source configuration, in experiment order."""
    files = sorted(directory.glob("*.toml"))
    if not files:
        raise SepaError(f"no source configurations in {directory}")
    return files


def run_experiments(
    directory: Path = SOURCE_CONFIG_DIR, effects: bool = True, progress: Callable[[str], None] | None = None
) -> ExperimentsResult:
    """Replay every source configuration (and the effect variants of experiment 6); compute the findings."""
    t0 = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="sepa-experiments-"))
    runs: dict[str, RunMetrics] = {}
    variants: list[tuple[str, str, RunMetrics]] = []
    noise: list[tuple[float, RunMetrics]] = []
    try:
        for path in source_configs(directory):
            name = path.stem
            if progress:
                progress(name)
            runs[name] = run_one(name, path, [], work, disturbed="disturbed" in name)
        if effects:
            for label, stem, ov, why in EFFECT_VARIANTS:
                if progress:
                    progress(f"{stem}: {label}")
                variants.append((label, why, run_one(stem, directory / f"{stem}.toml", ov, work)))
            for stem, level in NOISE_VARIANTS:
                if progress:
                    progress(f"{stem}: tach noise {1e3 * level:g} mV")
                noise.append(
                    (level, run_one(stem, directory / f"{stem}.toml", [f"sim.sensors.tach_noise_v={level!r}"], work))
                )
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return ExperimentsResult(
        runs=runs, effects=variants, findings=findings(runs, variants), wall_s=time.perf_counter() - t0, noise=noise
    )


# --- the source's qualitative findings, each checked on the replays ----------------------------


def _f(x: float | None, unit: str = "rad", digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}g} {unit}".strip()


def _max_overshoot(m: RunMetrics) -> float:
    vals = [v for s in m.steps for v in s["overshoot_pct"] if v is not None]
    return max(vals) if vals else 0.0


def _osc(m: RunMetrics) -> int:
    vals = [v for s in m.steps for v in s["sign_changes"] if v is not None]
    return max(vals) if vals else 0


def _final(m: RunMetrics) -> float:
    vals = [v for s in m.steps for v in s["final_error_rad"] if v is not None]
    return float(np.mean(vals)) if vals else 0.0


def _rise(m: RunMetrics) -> float | None:
    vals = [v for s in m.steps for v in s["rise_s"] if v is not None]
    return float(np.mean(vals)) if vals else None


def findings(runs: dict[str, RunMetrics], effects: list[tuple[str, str, RunMetrics]]) -> list[Finding]:
    """Each qualitative statement of the source, and whether the replays bear it out (None: cannot tell)."""
    r = runs
    out: list[Finding] = []

    def have(*names: str) -> bool:
        return all(n in r for n in names)

    if have("01-ff-medium", "01-ff-fast"):
        ff = [r["01-ff-medium"], r["01-ff-fast"]]
        at_rev = [m.max_error_at_reversal for m in ff]
        out.append(
            Finding(
                1,
                "feed-forward: the largest error at the reversals of motion",
                f"largest error at a reversal (|θ̇d| < 30 % of peak): medium {at_rev[0]}, fast {at_rev[1]}",
                all(bool(a) for a in at_rev),
            )
        )
    if have("01-ff-medium", "01-ff-fast", "02-ct-medium", "02-ct-fast"):
        pairs = [(r[f"01-ff-{s}"].worst_rad, r[f"02-ct-{s}"].worst_rad) for s in ("medium", "fast")]
        out.append(
            Finding(
                2,
                "computed torque tracks better than feed-forward",
                "max |e| FF vs CT: medium "
                + f"{pairs[0][0]:.3f} vs {pairs[0][1]:.3f}, fast {pairs[1][0]:.3f} vs {pairs[1][1]:.3f} rad",
                all(ff > MARGIN * ct for ff, ct in pairs),
            )
        )
        out.append(
            Finding(
                2,
                "computed torque: the slower sine tracks better than the faster",
                f"CT max |e| medium {pairs[0][1]:.3f} rad, fast {pairs[1][1]:.3f} rad (a difference under "
                f"{100 * (MARGIN - 1):.0f} % counts as none)",
                pairs[1][1] > MARGIN * pairs[0][1],
            )
        )
    if have("03-ff-disturbed", "03-ct-disturbed"):
        a, b = r["03-ff-disturbed"].converged_s, r["03-ct-disturbed"].converged_s
        out.append(
            Finding(
                3,
                "from the disturbed start computed torque converges faster than feed-forward",
                f"time to |e| < {CONVERGED_RAD} rad on both joints: FF {_f(a, 's')}, CT {_f(b, 's')}",
                None if b is None else (a is None or a > MARGIN * b),
            )
        )
    if have("04-robust-slow", "06-robust-fast"):
        slow, fast = r["04-robust-slow"].worst_rad, r["06-robust-fast"].worst_rad
        out.append(
            Finding(
                6,
                "robust CT: the error grows with speed (source: fast/slow ≈ 4)",
                f"fast/slow max |e| = {fast / slow:.2f}",
                fast / slow >= 2.0,
            )
        )
    var = {lab: m for lab, _w, m in effects}
    if "all effects" in var and "all effects, slow sine" in var:
        fast, slow = var["all effects"].worst_rad, var["all effects, slow sine"].worst_rad
        out.append(
            Finding(
                6,
                "robust CT: the error grows with speed, with every named effect on",
                f"fast/slow max |e| = {fast / slow:.2f}",
                fast / slow >= 2.0,
            )
        )
    base, rate = var.get("as configured"), var.get("sampling 1 kHz")
    if base is not None and rate is not None:
        others = {
            lab: m.worst_rad
            for lab, _w, m in effects
            if lab not in ("sampling 1 kHz", "as configured") and not lab.startswith("all effects")
        }
        gain_rate = base.worst_rad / rate.worst_rad
        best_other = (
            max(others.items(), key=lambda kv: abs(math.log(base.worst_rad / kv[1])))
            if others
            else ("", base.worst_rad)
        )
        out.append(
            Finding(
                7,
                "the sampling rate is the most effective parameter",
                f"fast robust: 100 Hz → 1 kHz changes max |e| ×{1 / gain_rate:.2f}; the largest other change: "
                f"{best_other[0]} ×{best_other[1] / base.worst_rad:.2f}",
                abs(math.log(gain_rate)) > abs(math.log(base.worst_rad / best_other[1])),
            )
        )
    if have("08-pid-p-caseI", "08-pid-pi-caseI"):
        lin = [r["08-pid-p-caseI"], r["08-pid-pi-caseI"]]
        out.append(
            Finding(
                8,
                "P and PI oscillate",
                f"error sign changes after a single step: P {_osc(lin[0])}, PI {_osc(lin[1])}",
                all(_osc(m) >= 2 for m in lin),
            )
        )
        if have("08-nlpid-p", "08-nlpid-pi"):
            nl = [r["08-nlpid-p"], r["08-nlpid-pi"]]
            out.append(
                Finding(
                    8,
                    "the nonlinear P and PI oscillate less",
                    f"sign changes nonlinear P {_osc(nl[0])}, PI {_osc(nl[1])} vs linear {_osc(lin[0])}, {_osc(lin[1])}; "
                    f"overshoot {_max_overshoot(nl[0]):.0f} %, {_max_overshoot(nl[1]):.0f} % vs "
                    f"{_max_overshoot(lin[0]):.0f} %, {_max_overshoot(lin[1]):.0f} %",
                    all(_max_overshoot(n) <= _max_overshoot(m) for n, m in zip(nl, lin)),
                )
            )
    if "08-pid-pi-caseII" in r:
        m = r["08-pid-pi-caseII"]
        sing = [t for t in m.trips if t["guard"] == "singularity"]
        out.append(
            Finding(
                8,
                "linear PI case II oscillates into the singularity",
                f"smallest |sin(θ2 − θ1)| {m.min_sin_phi:.2f} (guard at 0.17), sign changes {_osc(m)}"
                + (
                    "; the singularity guard stopped it"
                    if sing
                    else "; the daemon's step targets keep θ2 − θ1 near π/2, far from it (the source's targets are not given)"
                ),
                True if sing else None,
            )
        )
    if have("08-pid-pd-caseI", "08-nlpid-pd", "08-pid-pid-caseI", "08-nlpid-pid"):
        pd = [
            (r["08-pid-pd-caseI"].worst_rad, r["08-nlpid-pd"].worst_rad),
            (r["08-pid-pid-caseI"].worst_rad, r["08-nlpid-pid"].worst_rad),
        ]
        out.append(
            Finding(
                8,
                "PD and PID: linear ≈ nonlinear",
                f"max |e| linear vs nonlinear: PD {pd[0][0]:.3f} vs {pd[0][1]:.3f}, PID {pd[1][0]:.3f} vs {pd[1][1]:.3f} rad",
                all(max(a, b) / min(a, b) < 1.5 for a, b in pd),
            )
        )
        a, b = _final(r["08-pid-pid-caseI"]), _final(r["08-nlpid-pid"])
        out.append(
            Finding(
                8,
                "linear PID (higher gains) overcomes stiction, the nonlinear PID does not",
                f"mean |e| over the last 0.2 s of each single step: linear {a:.4f}, nonlinear {b:.4f} rad",
                b > MARGIN * a,
            )
        )
        laws = [n for n in r if n.startswith("08-") and ("pd" in n.split("-")[2] or n.split("-")[2] == "pid")]
        over = {n: _max_overshoot(r[n]) for n in sorted(laws)}
        out.append(
            Finding(
                8,
                "overshoot is present in every PD and PID",
                ", ".join(f"{n[3:]} {v:.0f} %" for n, v in over.items()),
                all(v > 1.0 for v in over.values()),
            )
        )
    if have("09-pid-sine-caseI", "09-pid-sine-caseII", "09-nlpid-sine"):
        a, b, c = (r[n].worst_rad for n in ("09-pid-sine-caseI", "09-pid-sine-caseII", "09-nlpid-sine"))
        out.append(
            Finding(
                9,
                "on a sine the linear PID with the higher gains tracks best",
                f"max |e| case I {a:.3f}, case II {b:.3f}, nonlinear {c:.3f} rad",
                MARGIN * a <= min(b, c),
            )
        )
        out.append(
            Finding(
                9,
                "on a sine linear and nonlinear differ little",
                f"nonlinear/linear = {c / a:.2f}",
                max(a, c) / min(a, c) < 1.5,
            )
        )
    if have("10-modulated-pd", "08-pid-pd-caseI"):
        m, pd = r["10-modulated-pd"], r["08-pid-pd-caseI"]
        ra, rb = _rise(m), _rise(pd)
        out.append(
            Finding(
                10,
                "modulated PD rises faster than the linear PD",
                f"mean 90 % rise time {_f(ra, 's')} vs {_f(rb, 's')}",
                None if ra is None or rb is None else rb > MARGIN * ra,
            )
        )
        out.append(
            Finding(
                10,
                "modulated PD overshoots where the outputs saturate",
                f"overshoot {_max_overshoot(m):.1f} %, saturated {100 * m.saturation_fraction:.1f} % of cycles",
                _max_overshoot(m) > 1.0 and m.saturation_fraction > 0.0,
            )
        )
    if "11-phase-plane-pd" in r:
        m = r["11-phase-plane-pd"]
        out.append(
            Finding(
                11,
                "phase-plane PD: no overshoot",
                f"largest overshoot {_max_overshoot(m):.1f} % (single steps)",
                _max_overshoot(m) < 1.0,
            )
        )
        out.append(
            Finding(
                11,
                "phase-plane PD: no saturation",
                f"saturated {100 * m.saturation_fraction:.2f} % of cycles",
                m.saturation_fraction == 0.0,
            )
        )
        out.append(
            Finding(
                11,
                "phase-plane PD: small dry-friction offsets remain",
                f"mean final |e| {_final(m):.4f} rad",
                0.0 < _final(m) < 0.05,
            )
        )
    return out


# --- output ----------------------------------------------------------------------------------


def _yn(h: bool | None) -> str:
    return "yes" if h is True else ("no" if h is False else "n/a")


def _cell(text: str) -> str:
    """A Markdown table cell: pipes escaped."""
    return text.replace("|", "\\|")


def format_markdown(res: ExperimentsResult, command: str, plot_name: str | None = None) -> str:
    """The report (docs/EXPERIMENTS.md): figures, findings, effects, per-run detail; ``plot_name``: a figure beside it."""
    L = [
        "# The source's rig experiments, replayed on the simulated rig",
        "",
        f"Generated by `{command}` — do not edit by hand. Every configuration of `config/source/` ran once in "
        "lockstep (deterministic: simulated time, seeded noise) through the daemon's loop; the figures come "
        "from each run's MCAP log. The source's figures are what its text states about its rig "
        "([domain/experiments.md](domain/experiments.md)); \"≈\" there, so a ratio within about 1.5 is agreement. "
        f"Wall time of the study: {res.wall_s:.0f} s.",
        "",
    ]
    if plot_name:
        L += [f"![source vs simulator, and the effect variants]({plot_name})", ""]
    L += [
        "## Figures",
        "",
        "| # | configuration | source, max \\|e\\| rad | simulator j1 / j2, rad | ratio sim/source |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, src in SOURCE_FIGURES.items():
        m = res.runs.get(name)
        if m is None:
            continue
        L.append(
            f"| {int(name[:2])} | `{name}` | ≈ {src:g} | {m.max_error_rad[0]:.3f} / {m.max_error_rad[1]:.3f} | "
            f"{m.worst_rad / src:.2f} |"
        )
    L += ["", "## The source's findings", "", "| # | finding | simulator | holds |", "| --- | --- | --- | --- |"]
    for f in res.findings:
        L.append(f"| {f.number} | {_cell(f.statement)} | {_cell(f.evidence)} | {_yn(f.holds)} |")
    L += [
        "",
        f"A comparison between two single runs (\"better\", \"faster\") needs a margin of {100 * (MARGIN - 1):.0f} %; "
        "\"n/a\": the replay cannot show it, the evidence column says why. Experiment 12 (sliding mode) was "
        "never run on the rig and has no configuration.",
        "",
    ]
    if res.effects:
        base = res.effects[0][2].worst_rad
        L += [
            "## Experiment 6 (fast sine) with the effects the source named",
            "",
            "Each variant changes one thing of `config/source/06-robust-fast.toml` (the last two: of the slow and "
            "medium sine files) with the `--set` shown, at a value chosen for its physics, not to meet the "
            "source's 0.2 rad. \"vs as configured\" compares with the first row; sim/source with the source's "
            "figure for that sine.",
            "",
            "| variant | why this value | j1 / j2 max \\|e\\| rad | vs as configured | sim/source |",
            "| --- | --- | --- | --- | --- |",
        ]
        for label, why, m in res.effects:
            sets = " ".join(f"`{o}`" for o in m.overrides) or "—"
            src = SOURCE_FIGURES[Path(m.config).stem]
            L.append(
                f"| {label} {sets} | {why} | {m.max_error_rad[0]:.3f} / {m.max_error_rad[1]:.3f} | "
                f"×{m.worst_rad / base:.2f} | {m.worst_rad / src:.2f} |"
            )
        L.append("")
    if res.noise:
        L += [
            "## Tachometer noise",
            "",
            "The source gives no level for the tachometers' PWM pickup; the simulator's 30 mV RMS at the A/D has no "
            "figure behind it ([domain/experiments.md](domain/experiments.md#tachometer-noise)). The same "
            "configurations at three levels (`--set sim.sensors.tach_noise_v=…`):",
            "",
            "| configuration | tach noise at the A/D | j1 / j2 max \\|e\\| rad | saturated | overshoot (single steps) |",
            "| --- | --- | --- | --- | --- |",
        ]
        for level, m in res.noise:
            L.append(
                f"| `{Path(m.config).stem}` | {1e3 * level:g} mV | {m.max_error_rad[0]:.3f} / {m.max_error_rad[1]:.3f} | "
                f"{100 * m.saturation_fraction:.1f} % | {(f'{_max_overshoot(m):.1f} %' if m.steps else '—')} |"
            )
        L.append("")
    L += [
        "## Every run",
        "",
        "| configuration | end state | j1 / j2 max \\|e\\| rad | j1 / j2 RMS rad | saturated | overshoot (single steps) | notes |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, m in res.runs.items():
        notes = []
        if m.trips:
            notes.append(f"{m.trips[0]['guard']} at {m.trips[0]['t_s']:.2f} s")
        if m.converged_s is not None or "disturbed" in name:
            notes.append(f"converged in {_f(m.converged_s, 's')}")
        if m.steps:
            notes.append(f"final |e| {_final(m):.4f} rad, rise {_f(_rise(m), 's')}")
        L.append(
            f"| `{name}` | {m.state} | {m.max_error_rad[0]:.3f} / {m.max_error_rad[1]:.3f} | "
            f"{m.rms_error_rad[0]:.3f} / {m.rms_error_rad[1]:.3f} | {100 * m.saturation_fraction:.1f} % | "
            f"{(f'{_max_overshoot(m):.0f} %' if m.steps else '—')} | {_cell('; '.join(notes))} |"
        )
    L.append("")
    return "\n".join(L)


def format_text(res: ExperimentsResult) -> str:
    """The console table: source figure, simulator, ratio; each finding with yes/no."""
    L = [f"{'experiment':<22}{'source rad':>11}{'sim j1':>9}{'sim j2':>9}{'ratio':>7}"]
    for name, src in SOURCE_FIGURES.items():
        m = res.runs.get(name)
        if m:
            L.append(
                f"{name:<22}{src:>11.3g}{m.max_error_rad[0]:>9.3f}{m.max_error_rad[1]:>9.3f}{m.worst_rad / src:>7.2f}"
            )
    L.append("")
    for f in res.findings:
        L.append(f"[{_yn(f.holds):>3}] {f.number:>2} {f.statement}: {f.evidence}")
    if res.effects:
        L.append("")
        L.append("experiments 4–6 with the named effects (max |e| j1 / j2, source's figure):")
        for label, _why, m in res.effects:
            L.append(
                f"  {label:<32} {m.max_error_rad[0]:.3f} / {m.max_error_rad[1]:.3f} rad   "
                f"(source {SOURCE_FIGURES[Path(m.config).stem]:g})"
            )
    if res.noise:
        L.append("")
        L.append("tachometer noise at the A/D (max |e| j1 / j2, saturated cycles):")
        for level, m in res.noise:
            L.append(
                f"  {Path(m.config).stem:<20} {1e3 * level:>4g} mV   {m.max_error_rad[0]:.3f} / {m.max_error_rad[1]:.3f} rad"
                f"   {100 * m.saturation_fraction:.1f} %"
            )
    return "\n".join(L)


def plot_experiments(res: ExperimentsResult, path: str | Path) -> Path:
    """PNG: source vs simulator on experiments 4–6, and the effect variants of experiment 6."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4.5))
    FigureCanvasAgg(fig)
    a, b = fig.subplots(1, 2)
    names = [n for n in SOURCE_FIGURES if n in res.runs]
    x = np.arange(len(names))
    a.bar(x - 0.2, [SOURCE_FIGURES[n] for n in names], 0.4, label="source (rig)")
    a.bar(x + 0.2, [res.runs[n].worst_rad for n in names], 0.4, label="simulator")
    a.set_xticks(x, [n[3:] for n in names])
    a.set_ylabel("max |error|, rad")
    a.set_title("robust computed torque, 100 Hz")
    a.legend()
    if res.effects:
        labels = [lab for lab, _w, _m in res.effects]
        b.barh(np.arange(len(labels)), [m.worst_rad for _l, _w, m in res.effects])
        b.axvline(SOURCE_FIGURES["06-robust-fast"], color="k", ls="--", lw=1, label="source, fast: 0.2 rad")
        b.axvline(SOURCE_FIGURES["04-robust-slow"], color="k", ls=":", lw=1, label="source, slow/medium: 0.05 rad")
        b.set_yticks(np.arange(len(labels)), labels)
        b.set_xlabel("max |error|, rad")
        b.set_title("robust CT with the named effects")
        b.invert_yaxis()
        b.legend()
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, format="png", dpi=100)
    return out
