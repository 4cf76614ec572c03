"""The daemon through the real drivers against their emulators: AD512 over a pty, the CAN bridge
in-process (python-can virtual bus) and in its own process (sepa-socket bus).

What is shown, per path:

- tracking: ``config/rig-ad512.toml`` / ``config/rig-canbridge.toml`` run for RUN_S seconds in
  real time at the rate the modelled link sustains (500 Hz), and track the reference about as
  well as the same configuration on the simulated backend (``daq.backend = sim``, lockstep):
  per joint, the RMS and the largest error stay within TRACKING_FACTOR × the simulated
  backend's (the emulated link adds one period of delay and the scheduling jitter of a shared
  machine). The log shows the cycles, no trip, and the emulator saw the daemon drive it.
- faults injected through the emulators' control channels: AD512 dropped reply (retransmitted,
  counted, no trip), unplugged pty (trip 'driver', disconnected), e-stop chain open (trip
  'estop'); CAN bridge heartbeat lost and bus-off (trip 'driver', link). Every trip leaves the
  log at card_units 0 and drive_enable 0 from the trip cycle on.
- the daemon killed (SIGKILL of a `sepa run` process) while it drives an emulator in another
  process: the emulator's own record shows its outputs zeroed and drive enable dropped once the
  configured watchdog (AD512) or heartbeat consumer (CAN bridge) timed out.

Robustness on a loaded 2-core VM: the real-time runs use SCHED_OTHER (fifo_priority None, set in
code: TOML has no null), no mlockall, guards.max_consecutive_missed raised, and link timeouts
raised well above the modelled round trips (a late emulator is retransmitted to, not tripped
on). Nothing here asserts wall-clock timing: the assertions are tracking-error bounds, trips and
their reasons, and the eventual state of the outputs, with generous waits.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from _loop_helpers import REPO, config_path, finish, first_set, guard_bit, rms, sepa_command, tracking

from bench.process_lines import read_process_line
from sepa.config import load_config
from sepa.drivers.canbridge import control_request
from sepa.drivers.canbridge import read_record as read_bridge_record
from sepa.drivers.emulators.ad512 import read_record as read_ad512_record
from sepa.drivers.emulators.ad512 import send_control
from sepa.loop import RunTask
from sepa.recorder.reader import read_log
from sepa.run import Runtime
from sepa.states import STATE_CODES

AD512_CONFIG = config_path("rig-ad512")
CAN_CONFIG = config_path("rig-canbridge")
RUN_S = 3.0
FAULT_RUN_S = 2.0
FAULT_AT_S = 0.8
#: hardware-path error ≤ this × the simulated backend's, per joint (RMS and maximum)
TRACKING_FACTOR = 3.0
#: a sanity bound only a stalled loop fails: tracking cycles ≥ this share of duration × rate
MIN_CYCLE_SHARE = 0.5
WAIT_S = 20.0

#: what makes real-time runs robust on a shared VM (see the module doc)
ROBUST = [
    "guards.max_consecutive_missed=1000",
    "guards.max_stall_s=1.0",
    "loop.realtime.lock_memory=false",
    "daq.read_timeout_s=0.1",
    "daq.write_timeout_s=0.1",
]
AD512_ROBUST = ROBUST + ["daq.ad512.request_timeout_s=0.02", "daq.ad512.watchdog_timeout_ms=250"]
CAN_ROBUST = ROBUST + [
    "daq.canbridge.daemon_heartbeat_timeout_ms=500",
    "daq.canbridge.bridge_heartbeat_timeout_ms=1000",
]

_channels = itertools.count()


# --- helpers ---------------------------------------------------------------------------------------
def unique(tag: str) -> str:
    return f"/tmp/sepa-e2e-{tag}-{os.getpid()}-{next(_channels)}"


def wait_for(predicate, budget_s: float = WAIT_S, step_s: float = 0.02):
    """Poll ``predicate`` until it returns something truthy (returned) or the budget runs out (None)."""
    deadline = time.monotonic() + budget_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(step_s)
    return None


def stop_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10.0)


class FaultAt(RunTask):
    """A RunTask that calls ``inject()`` once, after the first cycle at or past ``t_fault_s``."""

    def __init__(self, duration_s: float, t_fault_s: float, inject):
        super().__init__(duration_s)
        self.t_fault_s = t_fault_s
        self.inject = inject
        self.fault_cycle: int | None = None

    def after_cycle(self, loop, t_s: float) -> bool:
        if self.fault_cycle is None and t_s >= self.t_fault_s:
            self.inject(loop)
            self.fault_cycle = loop.counters.cycles  # the next cycle is the first after the fault
        return super().after_cycle(loop, t_s)


def run_realtime(tmp_path: Path, config: Path, overrides: list[str], duration_s: float, task=None, name="run"):
    """Build (SCHED_OTHER: fifo_priority None), start, run and finish a real-time Runtime → Run."""
    loaded = load_config(config, overrides)
    loaded.config.loop.realtime.fifo_priority = None
    rt = Runtime(loaded, log_path=tmp_path / f"{name}.mcap", duration_s=duration_s)
    rt.start()
    task = task if task is not None else rt.task()
    try:
        rt.loop.run(task)
    finally:
        run = finish(rt, task)
    return run


def joint_errors(run) -> list[tuple[float, float]]:
    track = tracking(run.cycles)
    return [(rms(track["error_rad"][:, j]), float(np.max(np.abs(track["error_rad"][:, j])))) for j in range(2)]


def assert_tracks_like_sim(run, sim_errors, what: str) -> None:
    s = run.summary
    assert s["trips"] == [], (what, s["trips"])
    assert s["state"] == "completed", what
    assert not run.trip_events()
    rate = run.rt.rate_hz
    assert len(tracking(run.cycles)) >= MIN_CYCLE_SHARE * RUN_S * rate, what
    print(f"{what}: (rms, max) per joint {joint_errors(run)}; simulated backend {sim_errors}")
    for j, ((rms_hw, max_hw), (rms_sim, max_sim)) in enumerate(zip(joint_errors(run), sim_errors)):
        assert rms_hw <= TRACKING_FACTOR * rms_sim, (what, j, rms_hw, rms_sim)
        assert max_hw <= TRACKING_FACTOR * max_sim, (what, j, max_hw, max_sim)


def assert_safe_from_trip_on(run, guard: str, reason_part: str) -> int:
    """The run tripped ``guard`` (reason containing ``reason_part``); from that cycle on the log
    shows card_units 0 and drive_enable 0. → the trip cycle's index."""
    trips = run.trip_events()
    assert trips and trips[0]["guard"] == guard, trips
    assert reason_part in trips[0]["reason"], trips[0]
    assert run.summary["state"] == "faulted"
    c = run.cycles
    k = first_set(c["guard_mask"], guard_bit(guard))
    assert k is not None and k > 0
    assert c["drive_enable"][k - 1] == 1  # it was driving until then
    assert np.all(c["card_units"][k:] == 0.0)
    assert np.all(c["drive_enable"][k:] == 0)
    assert np.all(c["state"][k:] == STATE_CODES["faulted"])
    return k


# --- the simulated baseline ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim_errors(tmp_path_factory):
    """Per config: the same file on the simulated backend (lockstep, deterministic) → [(rms, max)] per joint."""
    out = {}
    for path in (AD512_CONFIG, CAN_CONFIG):
        loaded = load_config(path, ["daq.backend=sim", "sim.time_base=lockstep"])
        rt = Runtime(loaded, log_path=tmp_path_factory.mktemp("sim") / "sim.mcap", duration_s=RUN_S)
        rt.start()
        try:
            rt.loop.run(RunTask(RUN_S))
        finally:
            run = finish(rt)
        assert run.summary["trips"] == []
        out[path.name] = joint_errors(run)
    return out


# --- AD512 ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ad512_emulator(tmp_path_factory):
    """`sepa emulate ad512` in its own process, on the link of config/rig-ad512.toml."""
    d = tmp_path_factory.mktemp("ad512")
    link, ctl, record = unique("ad512"), unique("ad512-ctl"), str(d / "ad512.jsonl")
    proc = subprocess.Popen(
        [
            *sepa_command(),
            "emulate",
            "ad512",
            "--pty-link",
            link,
            "--config",
            str(AD512_CONFIG),
            "--fault-socket",
            ctl,
            "--record",
            record,
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = read_process_line(proc)
        assert "ad512 emulator" in line and link in line, line
        read_process_line(proc)  # the fault-socket line
        yield {"link": link, "ctl": ctl, "record": record}
    finally:
        stop_process(proc)
    assert proc.returncode == 0, proc.stderr.read()


def ad512_overrides(emu) -> list[str]:
    return [f"daq.port={emu['link']}", *AD512_ROBUST]


def ad512_events(emu, since_s: float, event: str | None = None) -> list[dict]:
    rec = [e for e in read_ad512_record(emu["record"]) if e["t_s"] >= since_s]
    return rec if event is None else [e for e in rec if e["event"] == event]


def inject_ad512(emu, **fault) -> dict:
    answer = send_control(emu["ctl"], {"cmd": "inject", **fault})
    assert answer["ok"], answer
    return answer


def test_ad512_tracks_like_the_simulated_backend(tmp_path, ad512_emulator, sim_errors):
    emu = ad512_emulator
    t0 = time.monotonic()
    run = run_realtime(tmp_path, AD512_CONFIG, ad512_overrides(emu), RUN_S)
    assert_tracks_like_sim(run, sim_errors[AD512_CONFIG.name], "ad512")
    assert run.log.metadata["sepa"]["daq_backend"] == "ad512"
    drv = run.rt.driver
    assert drv.name == "ad512" and drv.stats.cycles >= len(run.cycles) - 1
    assert drv.stats.extra["round_trip_s_p50"] > 0.0 and drv.stats.timeouts == 0
    # the link self-check at open() is in the log, with its figures
    (check,) = run.log.events_of("link_check")
    assert check["backend"] == "ad512" and check["verdict"] == "ok" and check["rate_hz"] == 500.0
    assert 0.0 < check["round_trip_p50_s"] <= check["budget_s"] and check["link"] == "UART 921600 baud"
    # the card saw the daemon drive it, and was left safe (0 V, drive enable low) and disarmed
    outputs = ad512_events(emu, t0, "outputs")
    assert any(e["drive_enable"] and e["ao"] != [2048, 2048] for e in outputs)
    final = wait_for(lambda: [e for e in ad512_events(emu, t0, "armed") if e["timeout_ms"] == 0])
    assert final, "the daemon did not disarm the card at the end"
    last = [e for e in ad512_events(emu, t0, "outputs")][-1]
    assert last["ao"] == [2048, 2048] and last["drive_enable"] is False


def test_ad512_dropped_reply_is_retransmitted_without_a_trip(tmp_path, ad512_emulator):
    emu = ad512_emulator
    t0 = time.monotonic()
    task = FaultAt(FAULT_RUN_S, FAULT_AT_S, lambda loop: inject_ad512(emu, kind="drop", direction="reply", count=1))
    run = run_realtime(tmp_path, AD512_CONFIG, ad512_overrides(emu), FAULT_RUN_S, task)
    assert task.fault_cycle is not None
    assert run.summary["trips"] == [] and run.summary["state"] == "completed"
    assert run.rt.driver.stats.retransmits >= 1
    dropped = ad512_events(emu, t0, "dropped")
    assert len(dropped) == 1 and dropped[0]["direction"] == "reply"
    # the retransmission (same SEQ) was answered from the card's cache, not executed twice
    dup = [e for e in ad512_events(emu, dropped[0]["t_s"], "duplicate") if e["seq"] == dropped[0]["seq"]]
    assert dup and dup[0]["type"] == dropped[0]["type"]
    assert np.all(np.diff(run.cycles["cycle"]) == 1)  # every cycle recorded, none lost


def test_ad512_unplugged_trips_the_driver_guard_and_goes_safe(tmp_path, ad512_emulator):
    emu = ad512_emulator
    t0 = time.monotonic()
    task = FaultAt(FAULT_RUN_S, FAULT_AT_S, lambda loop: inject_ad512(emu, kind="disconnect"))
    try:
        run = run_realtime(tmp_path, AD512_CONFIG, ad512_overrides(emu), FAULT_RUN_S, task)
    finally:
        inject_ad512(emu, kind="reconnect")
    k = assert_safe_from_trip_on(run, "driver", "disconnected")
    assert k >= task.fault_cycle
    # the card itself: its watchdog zeroed the outputs the daemon could no longer reach
    wd = wait_for(lambda: ad512_events(emu, t0, "watchdog"))
    assert wd and wd[0]["timeout_ms"] == 250
    after = [e for e in ad512_events(emu, wd[0]["t_s"], "outputs")]
    assert after[0]["cause"] == "watchdog" and after[0]["ao"] == [2048, 2048] and after[0]["drive_enable"] is False


def test_ad512_estop_open_trips_the_estop_guard_and_goes_safe(tmp_path, ad512_emulator):
    emu = ad512_emulator
    t0 = time.monotonic()
    task = FaultAt(FAULT_RUN_S, FAULT_AT_S, lambda loop: inject_ad512(emu, kind="estop_open"))
    try:
        run = run_realtime(tmp_path, AD512_CONFIG, ad512_overrides(emu), FAULT_RUN_S, task)
    finally:
        inject_ad512(emu, kind="estop_close")
    k = assert_safe_from_trip_on(run, "estop", "emergency-stop chain is open")
    assert k >= task.fault_cycle
    # the card forced the safe state itself the moment the chain opened
    estop = [e for e in ad512_events(emu, t0, "outputs") if e["cause"] == "estop"]
    assert estop and estop[0]["ao"] == [2048, 2048] and estop[0]["drive_enable"] is False
    later = ad512_events(emu, estop[0]["t_s"], "outputs")
    assert not any(e["drive_enable"] for e in later)


def test_ad512_watchdog_zeroes_the_card_when_the_daemon_is_killed(tmp_path, ad512_emulator):
    emu = ad512_emulator
    t0 = time.monotonic()
    log = tmp_path / "killed.mcap"
    daemon = subprocess.Popen(
        [
            *sepa_command(),
            "run",
            "--config",
            str(AD512_CONFIG),
            "--duration",
            "60",
            "--log",
            str(log),
            *(f"--set={o}" for o in ad512_overrides(emu)),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        driving = wait_for(lambda: [e for e in ad512_events(emu, t0, "outputs") if e["drive_enable"]], 30.0)
        assert driving, (
            f"the daemon never drove the card: {daemon.poll()} {daemon.stderr.read() if daemon.poll() else ''}"
        )
        time.sleep(0.3)
        assert daemon.poll() is None
        t_kill = time.monotonic()
        daemon.send_signal(signal.SIGKILL)
        daemon.wait(10.0)
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait(10.0)
    assert daemon.returncode == -signal.SIGKILL
    wd = wait_for(lambda: ad512_events(emu, t_kill, "watchdog"))
    assert wd, "the card's watchdog never fired after the daemon was killed"
    assert wd[0]["timeout_ms"] == 250 and wd[0]["deadline_s"] - wd[0]["last_request_t_s"] == pytest.approx(0.25)
    before = [e for e in ad512_events(emu, t0, "outputs") if e["t_s"] < wd[0]["t_s"]]
    assert before[-1]["drive_enable"] is True and before[-1]["ao"] != [2048, 2048]  # live until the watchdog
    after = ad512_events(emu, wd[0]["t_s"], "outputs")
    assert after[0]["cause"] == "watchdog" and after[0]["ao"] == [2048, 2048] and after[0]["drive_enable"] is False
    assert not any(e["drive_enable"] for e in after)
    # the daemon's own log (its recorder process closes it when its parent dies): tracking, no trip
    logged = wait_for(lambda: log.exists() and len(read_log(log).cycles) > 0 and read_log(log))
    assert logged and not logged.events_of("trip")
    assert np.any(logged.cycles["state"] == STATE_CODES["tracking"])


# --- CAN bridge, in this process (virtual bus) ---------------------------------------------------
def can_inprocess_overrides(tmp_path: Path, extra=()) -> list[str]:
    return [
        f"daq.channel=e2e-{os.getpid()}-{next(_channels)}",
        f"daq.canbridge.emulator.record_path={tmp_path / 'bridge.jsonl'}",
        *CAN_ROBUST,
        *extra,
    ]


def test_canbridge_in_process_tracks_like_the_simulated_backend(tmp_path, sim_errors):
    run = run_realtime(tmp_path, CAN_CONFIG, can_inprocess_overrides(tmp_path), RUN_S)
    assert_tracks_like_sim(run, sim_errors[CAN_CONFIG.name], "canbridge in-process")
    drv = run.rt.driver
    assert drv.name == "canbridge" and drv.emulator is not None and drv.interface == "virtual"
    stats = drv.link_stats()
    assert drv.stats.cycles >= len(run.cycles) - 1 and stats["rtt_p50_s"] > 0.0 and stats["error_frames"] == 0
    (check,) = run.log.events_of("link_check")
    assert check["backend"] == "canbridge" and check["verdict"] == "ok" and check["syncs"] == 16
    assert 0.0 < check["round_trip_p50_s"] <= check["budget_s"] and check["dead_man"] == "heartbeat consumer (1016h)"
    assert not run.log.events_of("warning") or all(
        "bridge node" not in w["message"] for w in run.log.events_of("warning")
    )
    rec = read_bridge_record(tmp_path / "bridge.jsonl")
    assert any(e["event"] == "outputs" and e["drive_enable"] for e in rec)
    last = [e for e in rec if e["event"] == "outputs"][-1]
    assert last["drive_enable"] is False and last["ao_counts"][:2] == [0, 0]
    assert rec[-1]["event"] == "stop"


def test_canbridge_module_without_fault_objects_is_refused_or_accepted_with_logged_warnings(tmp_path):
    """A module lacking 1029h, 6206h/6207h, 6443h/6444h (the emulator's variant): `sepa run`
    refuses it naming the key; with daq.canbridge.accept_module_fault_defaults it runs, and each
    object not configured is a warning event in the log."""
    from sepa.errors import SepaError

    variant = ["daq.canbridge.emulator.omit_objects=[0x1029, 0x6206, 0x6207, 0x6443, 0x6444]"]
    with pytest.raises(SepaError, match="accept_module_fault_defaults = true"):
        run_realtime(tmp_path, CAN_CONFIG, can_inprocess_overrides(tmp_path, variant), FAULT_RUN_S, name="refused")
    run = run_realtime(
        tmp_path,
        CAN_CONFIG,
        can_inprocess_overrides(tmp_path, variant + ["daq.canbridge.accept_module_fault_defaults=true"]),
        FAULT_RUN_S,
    )
    assert run.summary["state"] == "completed" and run.summary["trips"] == []
    warned = [e["message"] for e in run.log.events_of("warning") if e["message"].startswith("bridge node 1:")]
    assert len(warned) == 7 and all("not configured" in w for w in warned)
    for index in (
        "1029h sub 1",
        "6206h sub 1",
        "6207h sub 1",
        "6443h sub 1",
        "6443h sub 2",
        "6444h sub 1",
        "6444h sub 2",
    ):
        assert any(index in w for w in warned), index
    assert all(w in run.rt.warnings for w in warned)


def test_canbridge_module_with_node_guarding_instead_of_1016h_runs(tmp_path):
    variant = ["daq.canbridge.emulator.omit_objects=[0x1016]", "daq.canbridge.emulator.node_guarding=true"]
    run = run_realtime(tmp_path, CAN_CONFIG, can_inprocess_overrides(tmp_path, variant), FAULT_RUN_S)
    assert run.summary["state"] == "completed" and run.summary["trips"] == []
    (check,) = run.log.events_of("link_check")
    assert check["dead_man"] == "node guarding (100Ch/100Dh)"
    assert run.rt.driver.stats.extra["life_guarding"] == "armed: 20 ms × 25"  # the 500 ms of CAN_ROBUST
    rec = read_bridge_record(tmp_path / "bridge.jsonl")
    assert any(e["event"] == "life_guarding_armed" for e in rec)
    assert not any(e["event"] == "life_guarding_lost" for e in rec)


def test_canbridge_lost_bridge_heartbeat_trips_the_driver_guard(tmp_path):
    task = FaultAt(FAULT_RUN_S, FAULT_AT_S, lambda loop: loop.p.driver.emulator.inject("stop_heartbeat"))
    run = run_realtime(
        tmp_path,
        CAN_CONFIG,
        can_inprocess_overrides(tmp_path, ["daq.canbridge.bridge_heartbeat_timeout_ms=300"]),
        FAULT_RUN_S,
        task,
    )
    k = assert_safe_from_trip_on(run, "driver", "heartbeat lost")
    assert "link" in run.trip_events()[0]["reason"] and k >= task.fault_cycle


def test_canbridge_bus_off_trips_the_driver_guard(tmp_path):
    task = FaultAt(FAULT_RUN_S, FAULT_AT_S, lambda loop: loop.p.driver.emulator.inject("bus_off"))
    run = run_realtime(tmp_path, CAN_CONFIG, can_inprocess_overrides(tmp_path), FAULT_RUN_S, task)
    k = assert_safe_from_trip_on(run, "driver", "bus-off")
    assert "link" in run.trip_events()[0]["reason"] and k >= task.fault_cycle


# --- CAN bridge in its own process (sepa-socket bus) -----------------------------------------------
@pytest.fixture(scope="module")
def can_emulator(tmp_path_factory):
    d = tmp_path_factory.mktemp("can")
    sock, record = unique("can") + ".sock", d / "bridge.jsonl"
    proc = subprocess.Popen(
        [
            *sepa_command(),
            "emulate",
            "canbridge",
            "--socket",
            sock,
            "--config",
            str(CAN_CONFIG),
            "--record",
            str(record),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = read_process_line(proc)
        assert line.startswith("ready:"), line
        yield {"socket": sock, "ctl": f"{sock}.ctl", "record": record}
    finally:
        stop_process(proc)
        for p in (sock, f"{sock}.ctl"):
            if os.path.lexists(p):
                os.unlink(p)
    assert proc.returncode == 0, proc.stderr.read()


def can_socket_overrides(emu) -> list[str]:
    return ["daq.interface=sepa-socket", f"daq.channel={emu['socket']}", "daq.emulate_bridge=false", *CAN_ROBUST]


def test_canbridge_process_tracks_like_the_simulated_backend(tmp_path, can_emulator, sim_errors):
    emu = can_emulator
    n0 = len(read_bridge_record(emu["record"]))
    run = run_realtime(tmp_path, CAN_CONFIG, can_socket_overrides(emu), RUN_S)
    assert_tracks_like_sim(run, sim_errors[CAN_CONFIG.name], "canbridge over sepa-socket")
    drv = run.rt.driver
    assert drv.emulator is None and drv.interface == "sepa-socket"
    assert drv.link_stats()["rtt_p50_s"] > 0.0
    rec = wait_for(lambda: [e for e in read_bridge_record(emu["record"])[n0:] if e["event"] == "outputs"])
    assert any(e["drive_enable"] for e in rec)
    status = control_request(emu["ctl"], {"cmd": "status"})
    assert status["drive_enable"] is False and status["ao_counts"][:2] == [0, 0]


def test_canbridge_heartbeat_consumer_zeroes_the_bridge_when_the_daemon_is_killed(tmp_path, can_emulator):
    emu = can_emulator
    log = tmp_path / "killed.mcap"
    n0 = len(read_bridge_record(emu["record"]))
    daemon = subprocess.Popen(
        [
            *sepa_command(),
            "run",
            "--config",
            str(CAN_CONFIG),
            "--duration",
            "60",
            "--log",
            str(log),
            *(f"--set={o}" for o in can_socket_overrides(emu)),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        driving = wait_for(lambda: control_request(emu["ctl"], {"cmd": "status"})["drive_enable"], 30.0, 0.05)
        assert driving, f"the daemon never drove the bridge: {daemon.poll()}"
        time.sleep(0.3)
        assert daemon.poll() is None
        n_kill = len(read_bridge_record(emu["record"]))
        daemon.send_signal(signal.SIGKILL)
        daemon.wait(10.0)
    finally:
        if daemon.poll() is None:
            daemon.kill()
            daemon.wait(10.0)
    assert daemon.returncode == -signal.SIGKILL

    def lost_then_safe():
        rec = read_bridge_record(emu["record"])
        lost = [i for i in range(n_kill, len(rec)) if rec[i]["event"] == "heartbeat_lost"]
        if not lost:
            return None
        after = [e for e in rec[lost[0] :] if e["event"] == "outputs"]
        return (rec, lost[0]) if after else None

    found = wait_for(lost_then_safe)
    assert found, "the bridge never recorded the daemon's heartbeat loss after the kill"
    rec, i_lost = found
    driven = [e for e in rec[n0:i_lost] if e["event"] == "outputs" and e["drive_enable"]]
    assert driven  # it was driven until the kill …
    lost = rec[i_lost]
    assert lost["node"] == 127 and lost["timeout_s"] == pytest.approx(0.5) and lost["silent_s"] > lost["timeout_s"]
    off = next(e for e in rec[i_lost:] if e["event"] == "outputs")
    assert off["drive_enable"] is False and off["ao_counts"] == [0, 0, 0, 0]  # … then zeroed, drive enable low
    assert not any(e["event"] == "outputs" and e["drive_enable"] for e in rec[i_lost:])
    status = control_request(emu["ctl"], {"cmd": "status"})
    assert status["comm_error"] is True and status["drive_enable"] is False
    logged = wait_for(lambda: log.exists() and len(read_log(log).cycles) > 0 and read_log(log))
    assert logged and not logged.events_of("trip")
