"""`sepa calibrate`: the arithmetic, the TOML edit, and whole calibrations through real drivers.

End to end, the configuration given to `sepa calibrate` is deliberately mis-calibrated (the rig's
nominal [signals] values) while the emulated card's simulated sensors carry a different *true*
calibration (``TRUTH``: other pot gains — one negative —, centres and tach scales). The command
runs as a `sepa calibrate` process against the AD512 emulator, which runs in a thread of the
test with the simulated rig behind it; the written [signals] must match ``TRUTH``.

Who moves the arm: the emulator's backplane here is the simulated rig with a *hand* on it
(``HandOnTheArm``): an external torque on the simulated joints (the simulator's ``disturbance``
input), a stiff PD grip on the *true* joint angles, the way a person at the rig places the arm on
a known angle mark, or pushes a joint along at a steady speed. The command knows nothing of it:
it sees the arm only through the card, the link and the driver, as on the rig. The drives are
disabled throughout (the hand is the only torque), except in ``--tach drive``, where the hand lets
go and the daemon's own loop moves the joints.

Tolerances (what limits them): pot gain within POT_GAIN_REL (the hand holds a pose within
friction / stiffness ≈ 0.3 mrad; 12-bit A/D, 2 mV noise), pot centre within POT_CENTER_RAD; tach
scale within TACH_REL_REALTIME for a real-time move (the simulated tach carries 30 mV RMS of PWM
pickup: one 0.7–0.9 s steady part at 1 rad/s scatters 1–3 %; the seeded noise keeps it near 1–2 %
here) and TACH_REL_LOCKSTEP for the lockstep simulator (deterministic: 0.2 % and 0.6 %). The mis-calibration they
must correct is 4–17 % in gain, 70–110 mrad in centre and
7.7–8.4 % in tach scale.
"""

from __future__ import annotations

import math
import os
import select
import subprocess
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from _loop_helpers import REPO, config_path, sepa_command

from sepa.calibrate import (
    CalibrationError,
    ConstantSpeedMoves,
    PoseReading,
    TachFit,
    parse_positions,
    pot_calibration,
    set_toml_keys,
    tach_fit,
)
from sepa.cli import main as sepa_main
from sepa.config import load_config
from sepa.drivers.emulators.ad512 import Ad512Emulator, SimBackplane
from sepa.drivers.sim import SensorParams, SimParams
from sepa.errors import UsageError

TRUTH = SensorParams(pot_rad_per_v=(0.31, -0.285), pot_center_rad=(1.50, 3.25), tach_rad_s_per_v=(6.9, 8.1))
POSES = ((0.6, 2.0), (1.3, 2.7))  # (joint 1, joint 2) at pose 1 and at pose 2, rad
POSITIONS = "0.6,1.3;2.0,2.7"  # the same, as --positions: joint 1 a,b; joint 2 a,b
POT_GAIN_REL = 0.005
POT_CENTER_RAD = 0.003
TACH_REL_REALTIME = 0.04
TACH_REL_LOCKSTEP = 0.02
AD512_CONFIG = config_path("rig-ad512")
ROBUST = [
    "daq.ad512.request_timeout_s=0.02",
    "daq.ad512.watchdog_timeout_ms=250",
    "daq.read_timeout_s=0.1",
    "daq.write_timeout_s=0.1",
    "guards.max_consecutive_missed=1000",
    "loop.realtime.lock_memory=false",
    "guards.max_stall_s=1.0",
]


# --- the arithmetic ------------------------------------------------------------------------------
def reading(angles, volts) -> PoseReading:
    return PoseReading(tuple(angles), tuple(volts), (0.002, 0.002), (0.0, 0.0), 250, 0.5)


def test_pot_calibration_from_two_known_poses():
    g, c = (0.31, -0.285), (1.50, 3.25)
    volts = [[(a[j] - c[j]) / g[j] for j in range(2)] for a in POSES]
    cal = pot_calibration(reading(POSES[0], volts[0]), reading(POSES[1], volts[1]))
    assert cal.pot_rad_per_v == pytest.approx(g, rel=1e-12)
    assert cal.pot_center_rad == pytest.approx(c, rel=1e-12)
    assert float(cal.angle(1, volts[1][1])) == pytest.approx(POSES[1][1])
    # a joint whose pot did not change between the poses is named
    with pytest.raises(CalibrationError, match="joint 2: its potentiometer read .* did the joint move"):
        pot_calibration(reading(POSES[0], volts[0]), reading(POSES[1], [volts[1][0], volts[0][1] + 0.01]))


def test_parse_positions_names_what_is_wrong():
    assert parse_positions(POSITIONS) == ((0.6, 1.3), (2.0, 2.7))
    assert parse_positions(" -0.5 , 1 ; 2,3 ") == ((-0.5, 1.0), (2.0, 3.0))
    for bad, what in (
        ("0.6,1.3", "two joints"),
        ("0.6;2,3", "joint 1 needs two angles"),
        ("0.6,x;2,3", "joint 1: '0.6,x' are not numbers"),
        ("0.6,1;2,nan", "finite"),
    ):
        with pytest.raises(UsageError, match=what):
            parse_positions(bad)


def synthetic_move(k_true: float, speed: float, noise_v: float, seed: int, rate_hz: float = 500.0):
    """A trapezoidal-speed move of 1 rad (rest, accelerate, cruise, decelerate, rest) sampled at
    rate_hz: t, the pot angle (0.6 mrad noise), the tach volts (q̇/k_true + noise)."""
    traj = ConstantSpeedMoves((0.5, 2.0), [(0, math.copysign(1.0, speed))], abs(speed), 4.0, hold_s=0.4)
    t = np.arange(0.0, traj.duration_s, 1.0 / rate_hz)
    q = np.array([traj.sample(x)[0][0] for x in t])
    qd = np.array([traj.sample(x)[1][0] for x in t])
    rng = np.random.default_rng(seed)
    return t, q + rng.normal(0, 6e-4, t.size), qd / k_true + rng.normal(0, noise_v, t.size), traj


def test_tach_fit_recovers_the_scale_of_a_noisy_constant_speed_move():
    t, q, v, traj = synthetic_move(6.9, 0.8, 0.03, seed=3)
    fit = tach_fit(0, t, q, v)
    assert isinstance(fit, TachFit) and fit.ratio_rad_s_per_v == pytest.approx(6.9, rel=0.02)
    assert fit.tach_sign == 1 and fit.speed_rad_s == pytest.approx(0.8, rel=0.01)
    ((_, c0, c1),) = traj.cruise
    assert c0 - 0.05 <= fit.t_start_s and fit.t_end_s <= c1 + 0.05  # the steady part is the cruise
    assert fit.steady_s > 0.8 * (c1 - c0)
    # backwards, with the tach wired the other way round: a negative ratio → tach_sign −1
    t, q, v, _ = synthetic_move(-8.1, -0.8, 0.0, seed=4)
    fit = tach_fit(1, t, q, v)
    assert fit.ratio_rad_s_per_v == pytest.approx(-8.1, rel=2e-3) and fit.tach_sign == -1
    assert fit.tach_rad_s_per_v == pytest.approx(8.1, rel=2e-3)


def test_tach_fit_refuses_no_motion_an_unsteady_move_and_an_open_tach():
    t = np.arange(0.0, 2.0, 0.002)
    with pytest.raises(CalibrationError, match="tachometer 1: no motion recorded"):
        tach_fit(0, t, np.full(t.size, 0.7) + np.random.default_rng(0).normal(0, 6e-4, t.size), np.zeros(t.size))
    wobble = 0.5 * t + 0.3 * np.sin(2 * math.pi * 3.0 * t)  # speed swings ±5.7 rad/s around 0.5
    with pytest.raises(CalibrationError, match="held steady .* for only"):
        tach_fit(0, t, wobble, np.gradient(wobble, t) / 7.0)
    t, q, _, _ = synthetic_move(6.9, 0.8, 0.0, seed=5)
    with pytest.raises(CalibrationError, match="open tachometer, or the wrong input"):
        tach_fit(0, t, q, np.zeros(t.size))


# --- the TOML edit ---------------------------------------------------------------------------------
VALUES = {"pot_rad_per_v": [0.310102, -0.284903], "pot_center_rad": [1.50038, 3.24968], "tach_rad_s_per_v": [6.9, 8.1]}


def test_set_toml_keys_changes_those_keys_and_keeps_every_other_line():
    text = AD512_CONFIG.read_text()
    new = set_toml_keys(text, "signals", VALUES, note="2025-01-01 12:00 (ad512): test")
    cfg = tomllib.loads(new)
    for k, v in VALUES.items():
        assert cfg["signals"][k] == v
    old_cfg = tomllib.loads(text)
    for k, v in VALUES.items():
        old_cfg["signals"][k] = v
    assert cfg == old_cfg  # nothing else changed …
    removed = [line for line in text.splitlines() if line not in new.splitlines()]
    added = [line for line in new.splitlines() if line not in text.splitlines()]
    assert len(removed) == 3 and all(line.split(" = ")[0] in VALUES for line in removed)  # … not even a comment
    assert added[0] == "# sepa calibrate 2025-01-01 12:00 (ad512): test"
    assert "pot_rad_per_v = [0.310102, -0.284903]" in added
    # a second calibration replaces the note instead of piling notes up; a missing key is added
    again = set_toml_keys(new, "signals", {"tach_rad_s_per_v": [7.0, 8.0], "tach_sign": [1, -1]}, note="second")
    assert again.count("# sepa calibrate ") == 1 and "# sepa calibrate second" in again
    assert tomllib.loads(again)["signals"]["tach_sign"] == [1, -1]
    assert load_config_text(again).signals.tach_sign == (1, -1)
    # a key's own trailing comment stays
    commented = text.replace("tach_rad_s_per_v = [7.48, 7.48]", "tach_rad_s_per_v = [7.48, 7.48]   # tach gain")
    assert "tach_rad_s_per_v = [6.9, 8.1]   # tach gain" in set_toml_keys(commented, "signals", VALUES)


def load_config_text(text: str):
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(text)
    try:
        return load_config(f.name).config
    finally:
        os.unlink(f.name)


def test_set_toml_keys_adds_a_missing_section_and_refuses_what_it_cannot_edit():
    text = 'schema_version = 1\n\n[robot]\nkind = "rig"   # the rig\n'
    new = set_toml_keys(text, "signals", VALUES)
    assert new.startswith(text) and tomllib.loads(new)["signals"] == VALUES
    with pytest.raises(CalibrationError, match="would change more than|would not leave valid TOML"):
        set_toml_keys('signals.pot_rad_per_v = [1.0, 1.0]\n[robot]\nkind = "rig"\n', "signals", VALUES)
    with pytest.raises(CalibrationError, match="not valid TOML"):
        set_toml_keys("[signals\n", "signals", VALUES)
    # a multi-line value is replaced as a whole
    multi = "[signals]\npot_rad_per_v = [\n  0.2967,   # joint 1\n  0.2967,\n]\ntach_cutoff_hz = 20.0\n"
    out = set_toml_keys(multi, "signals", {"pot_rad_per_v": [0.3, 0.29]})
    assert tomllib.loads(out)["signals"] == {"pot_rad_per_v": [0.3, 0.29], "tach_cutoff_hz": 20.0}


# --- the command, on the lockstep simulator ----------------------------------------------------------
def miscalibrated_config(tmp_path: Path, truth_toml: str = "") -> Path:
    """config/rig-computed-torque.toml (nominal [signals]) with a true sensor calibration in [sim.sensors]."""
    path = tmp_path / "rig.toml"
    path.write_text(config_path("rig-computed-torque").read_text() + truth_toml)
    return path


def test_drive_mode_on_the_lockstep_simulator_writes_the_true_tach_scale(tmp_path, capsys):
    """Every backend goes through the DaqDriver interface: here the simulator, in lockstep (deterministic)."""
    path = miscalibrated_config(tmp_path, "\n[sim.sensors]\ntach_rad_s_per_v = [6.9, 8.1]\n")
    original = path.read_text()
    rc = sepa_main(
        [
            "calibrate",
            "--config",
            str(path),
            "--set",
            "sim.time_base=lockstep",
            "--tach",
            "drive",
            "--yes",
            "--no-prompt",
            "--log",
            str(tmp_path / "drive.mcap"),
            "--json",
        ]
    )
    assert rc == 0
    import json

    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["backend"] == "sim" and out["previous"] == {"tach_rad_s_per_v": [7.48, 7.48]}
    written = load_config(path).config.signals
    assert written.tach_rad_s_per_v == pytest.approx((6.9, 8.1), rel=TACH_REL_LOCKSTEP)
    assert written.pot_rad_per_v == (0.2967, 0.2967) and written.tach_sign == (1, 1)
    assert Path(out["backup"]).read_text() == original
    assert (tmp_path / "drive.mcap").exists() and out["log"].endswith("drive.mcap")
    assert [t["steady_s"] > 0.5 for t in out["tach"]] == [True, True]


def test_usage_errors_name_the_problem(tmp_path, capsys):
    path = miscalibrated_config(tmp_path)
    cases = [
        (["calibrate", "--tach", "skip", "--positions", POSITIONS], "no file to write"),
        (["calibrate", "--config", str(path), "--tach", "skip"], "nothing to calibrate"),
        (["calibrate", "--config", str(path), "--tach", "drive", "--no-prompt"], "confirm it with --yes"),
        (["calibrate", "--config", str(path), "--set", "sim.time_base=lockstep"], "cannot be moved by hand"),
        (
            ["calibrate", "--config", str(path), "--positions", "0.6,0.61;2,2.7", "--tach", "skip"],
            "must differ by at least 0.05 rad",
        ),
        (
            [
                "calibrate",
                "--config",
                str(path),
                "--set",
                "daq.backend=ad512",
                "--set",
                "loop.rate_hz=200",
                "--set",
                "sim.time_base=lockstep",
                "--tach",
                "drive",
                "--yes",
            ],
            "lockstep time needs daq.backend = 'sim'",
        ),
    ]
    for argv, message in cases:
        assert sepa_main(argv) == 2, argv
        assert message in capsys.readouterr().err, argv
    assert path.read_text() == miscalibrated_config(tmp_path).read_text()


# --- the command against the AD512 emulator, with a hand on the arm -----------------------------------
class HandOnTheArm(SimBackplane):
    """The simulated rig behind the card, with a hand on it: an external PD grip on the true joint
    angles (N·m per rad, N·m·s per rad), refreshed from the emulator's own thread after every
    sample (and on its idle ticks) through the simulator's ``disturbance`` input."""

    STIFFNESS_NM_PER_RAD = 300.0
    DAMPING_NMS_PER_RAD = 5.0

    def __init__(self, sim_params: SimParams):
        super().__init__(sim_params)
        self.plan = None  # time.monotonic() → (q_target, qd_target), or None: hands off

    def place(self, q) -> None:
        target = np.array(q, dtype=float)
        self.plan = lambda t: (target, np.zeros(2))

    def push(self, joint: int, distance_rad: float, speed_rad_s: float, accel_rad_s2: float = 6.0) -> None:
        """Move one joint by distance at a steady speed from where it is, the other held."""
        moves = ConstantSpeedMoves(self.sim.true_q, [(joint, distance_rad)], speed_rad_s, accel_rad_s2, hold_s=0.0)
        t0 = time.monotonic()
        self.plan = lambda t: moves.sample(t - t0)[:2]

    def release(self) -> None:
        self.plan = None

    def settled(self, q, tol_rad: float = 1e-3) -> bool:
        return bool(np.all(np.abs(self.sim.true_q - q) < tol_rad) and np.all(np.abs(self.sim.true_qd) < 0.01))

    def _grip(self) -> None:
        plan = self.plan
        if plan is None:
            if self.sim.faults:
                self.sim.clear_faults()
            return
        qr, qdr = plan(time.monotonic())
        tau = self.STIFFNESS_NM_PER_RAD * (qr - self.sim.true_q) + self.DAMPING_NMS_PER_RAD * (qdr - self.sim.true_qd)
        self.sim.clear_faults()
        self.sim.inject("disturbance", torque_nm=(float(tau[0]), float(tau[1])))

    def sample_volts(self):
        volts = super().sample_volts()
        self._grip()
        return volts

    def idle(self) -> None:
        super().idle()
        self._grip()


@pytest.fixture
def rig_with_hand(tmp_path):
    """The AD512 emulator (link of config/rig-ad512.toml) in a thread, TRUTH sensors, a hand on the arm at pose 1."""
    cfg = load_config(AD512_CONFIG).config
    hand = HandOnTheArm(cfg.sim.model_copy(update={"sensors": TRUTH, "initial_q_rad": POSES[0]}))
    link = f"/tmp/sepa-cal-{os.getpid()}-{time.monotonic_ns() % 10**9}"
    params = cfg.daq.ad512.model_copy(update={"request_timeout_s": 0.02, "watchdog_timeout_ms": 250})
    emu = Ad512Emulator(link, params, backplane=hand, record_path=str(tmp_path / "card.jsonl")).start()
    hand.place(POSES[0])
    try:
        yield hand, link
    finally:
        emu.stop()


def start_calibrate(tmp_path: Path, link: str, *args: str) -> tuple[subprocess.Popen, Path]:
    path = tmp_path / "rig-ad512.toml"
    path.write_text(AD512_CONFIG.read_text())  # nominal [signals]: mis-calibrated for TRUTH
    proc = subprocess.Popen(
        [
            *sepa_command(),
            "calibrate",
            "--config",
            str(path),
            f"--set=daq.port={link}",
            *(f"--set={o}" for o in ROBUST),
            "--positions",
            POSITIONS,
            "--json",
            *args,
        ],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    return proc, path


def messages(proc: subprocess.Popen, budget_s: float = 90.0):
    """The command's messages (stderr with --json), line by line, read from the pipe's descriptor
    (a buffered readline would hide lines already read ahead from select())."""
    fd = proc.stderr.fileno()
    buf = b""
    deadline = time.monotonic() + budget_s
    while time.monotonic() < deadline:
        while b"\n" in buf:
            line, _, buf = buf.partition(b"\n")
            yield line.decode()
        if select.select([fd], [], [], 0.2)[0]:
            chunk = os.read(fd, 65536)
            if not chunk:
                return
            buf += chunk
        elif proc.poll() is not None and not select.select([fd], [], [], 0)[0]:
            return
    proc.kill()
    raise AssertionError("sepa calibrate did not finish in time")


def wait_until(predicate, budget_s: float = 20.0) -> None:
    deadline = time.monotonic() + budget_s
    while not predicate():
        assert time.monotonic() < deadline, "the hand did not settle"
        time.sleep(0.02)


def check_written(path: Path, proc: subprocess.Popen, tach_rel: float) -> dict:
    import json

    out = json.loads(proc.stdout.read().strip().splitlines()[-1])
    assert proc.wait(30) == 0
    sig = load_config(path).config.signals
    print(
        f"calibrated (truth {TRUTH.pot_rad_per_v}, {TRUTH.pot_center_rad}, {TRUTH.tach_rad_s_per_v}): "
        f"{sig.pot_rad_per_v}, {sig.pot_center_rad}, {sig.tach_rad_s_per_v}"
    )
    assert sig.pot_rad_per_v == pytest.approx(TRUTH.pot_rad_per_v, rel=POT_GAIN_REL)
    assert sig.pot_center_rad == pytest.approx(TRUTH.pot_center_rad, abs=POT_CENTER_RAD)
    assert sig.tach_rad_s_per_v == pytest.approx(TRUTH.tach_rad_s_per_v, rel=tach_rel)
    assert sig.tach_sign == (1, 1)
    assert Path(out["backup"]).read_text() == AD512_CONFIG.read_text()
    assert out["backend"] == "ad512" and len(out["poses"]) == 2
    return out


def test_calibrate_by_hand_with_prompts_against_the_ad512_emulator(tmp_path, rig_with_hand):
    """Interactive: Enter at each prompt, each pose placed by the hand, each tach move pushed by it."""
    hand, link = rig_with_hand
    proc, path = start_calibrate(tmp_path, link, "--tach", "manual", "--record", "3")
    pose, seen = 0, []
    for line in messages(proc):
        seen.append(line)
        if line.startswith("pose 2 of 2"):
            pose = 1
            hand.place(POSES[1])
        elif "press Enter to measure" in line:
            wait_until(lambda pose=pose: hand.settled(POSES[pose]))
            proc.stdin.write("\n")
            proc.stdin.flush()
        elif "press Enter, then start moving" in line:
            proc.stdin.write("\n")
            proc.stdin.flush()
        elif line.startswith("recording joint"):
            j = int(line.split()[2]) - 1
            hand.push(j, -1.0 if j == 0 else 1.0, 1.0)
    assert any(line.startswith("wrote [signals]") for line in seen), seen
    out = check_written(path, proc, TACH_REL_REALTIME)
    assert out["log"] is None and [f["joint"] for f in out["tach"]] == [1, 2]


def test_calibrate_without_prompts_and_a_driven_tach_move_against_the_ad512_emulator(tmp_path, rig_with_hand):
    """Scripted: each pose is measured once the arm has moved there and is still; the tachometers
    from the daemon's own constant-speed moves (the hand lets go first)."""
    hand, link = rig_with_hand
    proc, path = start_calibrate(
        tmp_path, link, "--no-prompt", "--tach", "drive", "--yes", "--log", str(tmp_path / "drive.mcap")
    )
    seen = []
    for line in messages(proc):
        seen.append(line)
        if line.startswith("pose 2 of 2"):
            hand.place(POSES[1])
        elif line.startswith("pose 2:"):
            hand.release()
    assert any(line.startswith("drive: calibration moves") for line in seen), seen
    out = check_written(path, proc, TACH_REL_REALTIME)
    assert Path(out["log"]).exists()
    from sepa.recorder.reader import read_log

    log = read_log(out["log"])
    assert not log.events_of("trip") and log.events_of("calibration")
    assert np.any(log.cycles["drive_enable"] == 1)
