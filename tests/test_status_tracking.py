"""The tracking-error figures of `sepa status` and their text, without a daemon: the server's
monitor fed through a real status block (shared memory, as the loop publishes it), the sparkline,
the status text per state, and `--watch` against a real Unix socket served by this test.

Deterministic: the samples are fed with their loop times; nothing here depends on the clock except
the watch loop's refresh period (kept short; no timing is asserted).
"""

from __future__ import annotations

import fcntl
import io
import json
import math
import os
import select
import socket
import struct
import termios
import threading

import pytest

import sepa.cli as sepa_cli
from sepa.cli.status import BLOCKS, GAP, error_lines, format_status, sparkline, watch
from sepa.loop import LoopCounters
from sepa.record_layout import CYCLE_N_VALUES, CYCLE_OFFSETS
from sepa.service.link import StatusBlock, StatusReader
from sepa.service.tracking import TrackingMonitor, joint_error
from sepa.states import STATE_CODES

TRACKING, IDLE = STATE_CODES["tracking"], STATE_CODES["idle"]
RATE_HZ = 500.0


def record(cycle: int, state: int, q, q_ref) -> list:
    """One cycle's record values, as ControlLoop.last_record holds them."""
    v = [0.0] * CYCLE_N_VALUES
    v[CYCLE_OFFSETS["cycle"][0]] = cycle
    v[CYCLE_OFFSETS["t_s"][0]] = cycle / RATE_HZ
    v[CYCLE_OFFSETS["state"][0]] = state
    for name, pair in (("q_rad", q), ("q_ref_rad", q_ref)):
        v[CYCLE_OFFSETS[name][0]], v[CYCLE_OFFSETS[name][0] + 1] = pair
    for name in ("drive_enable", "guard_mask", "missed_deadlines"):
        v[CYCLE_OFFSETS[name][0]] = 0
    return v


def error_at(cycle: int) -> tuple[float, float]:
    """The test's error per joint at a cycle, rad: a slow ramp on joint 0, a square wave on joint 1."""
    return (1e-3 * (cycle / RATE_HZ), 2e-3 if (cycle // 250) % 2 else -1e-3)


@pytest.fixture
def block():
    b = StatusBlock(64)
    r = StatusReader(b.path)
    yield b, r
    r.close()
    b.close()


def run(block, monitor, cycles, state_of=lambda k: TRACKING):
    """Publish ``cycles`` cycles (q_ref − q = error_at), sampling the block after each as the server
    would at any rate (the monitor keeps one sample per sample period of loop time)."""
    b, r = block
    c = LoopCounters()
    taken = []
    for k in cycles:
        e = error_at(k)
        c.cycles = k + 1
        b.publish(record(k, state_of(k), (0.5, 1.0), (0.5 + e[0], 1.0 + e[1])), c)
        snap = r.snapshot()
        if monitor.add(snap):
            taken.append((k, snap))
    return taken


def test_the_error_is_the_reference_minus_the_measured_angle(block):
    b, r = block
    c = LoopCounters()
    c.cycles = 1
    b.publish(record(0, TRACKING, (0.25, -1.0), (0.5, -1.5)), c)
    assert joint_error(r.snapshot()) == pytest.approx((0.25, -0.5))


def test_window_figures_are_those_of_the_samples_of_the_last_window(block):
    m = TrackingMonitor(window_s=2.0, sample_period_s=0.05, trend_period_s=0.25, trend_points=12)
    taken = run(block, m, range(0, 5 * int(RATE_HZ)))  # 5 s of tracking at 500 Hz
    # one sample per 0.05 s of loop time, each exactly one published cycle
    times = [s.t_s for _, s in taken]
    assert len(taken) == 100 and all(abs(b - a - 0.05) < 1e-9 for a, b in zip(times, times[1:]))
    fig = m.figures()
    t_last = taken[-1][1].t_s
    inside = [k for k, s in taken if s.t_s > t_last - 2.0]
    assert fig["error_window_samples"] == len(inside) == 40
    for j in (0, 1):
        e = [error_at(k)[j] for k in inside]
        assert fig["rms_error_rad"][j] == pytest.approx(math.sqrt(sum(x * x for x in e) / len(e)))
        assert fig["max_abs_error_rad"][j] == pytest.approx(max(abs(x) for x in e))
    # the trend: 12 buckets of 0.25 s ending with the last sample's, each the max over joints
    trend = fig["trend_max_abs_error_rad"]
    assert len(trend) == 12 and None not in trend
    last_bucket = math.floor(t_last / 0.25 + 1e-9)
    for i, value in enumerate(trend):
        b = last_bucket - 11 + i
        in_b = [k for k, s in taken if math.floor(s.t_s / 0.25 + 1e-9) == b]
        assert value == pytest.approx(max(max(abs(x) for x in error_at(k)) for k in in_b))
    # later, with no new sample (a stalled loop): the window ends at the time asked about
    assert m.figures(t_last + 1.0)["error_window_samples"] == 20
    assert m.figures(t_last + 2.5)["rms_error_rad"] is None


def test_only_tracking_cycles_count_and_the_rest_are_gaps_in_the_trend(block):
    m = TrackingMonitor(window_s=5.0, sample_period_s=0.05, trend_period_s=0.25, trend_points=20)
    # tracking for 1 s, idle for 1 s, tracking again for 1 s
    run(block, m, range(0, 1500), state_of=lambda k: IDLE if 500 <= k < 1000 else TRACKING)
    fig = m.figures()
    assert fig["error_window_samples"] == 40  # 2 s of tracking samples, none of the idle second
    trend = fig["trend_max_abs_error_rad"]
    assert len(trend) == 12  # 3 s of buckets since the first sample, not 20
    assert trend[4:8] == [None] * 4 and None not in trend[:4] + trend[8:]


def test_nothing_before_the_first_sample_and_one_sample_per_cycle(block):
    m = TrackingMonitor()
    assert m.figures()["trend_max_abs_error_rad"] == [] and m.figures()["rms_error_rad"] is None
    b, r = block
    c = LoopCounters()
    c.cycles = 1
    b.publish(record(0, TRACKING, (0.0, 0.0), (0.001, 0.0)), c)
    assert m.add(r.snapshot()) and not m.add(r.snapshot())  # the same cycle twice: one sample
    fig = m.figures()
    assert fig["error_window_samples"] == 1 and fig["max_abs_error_rad"] == pytest.approx([0.001, 0.0])


def test_a_nan_angle_is_not_hidden_by_the_window(block):
    m = TrackingMonitor(sample_period_s=0.05)
    b, r = block
    c = LoopCounters()
    for k, q in ((0, 0.0), (50, math.nan), (100, 0.0)):
        c.cycles = k + 1
        b.publish(record(k, TRACKING, (q, 0.0), (0.001, 0.0)), c)
        assert m.add(r.snapshot())
    fig = m.figures()
    assert math.isnan(fig["max_abs_error_rad"][0]) and math.isnan(fig["rms_error_rad"][0])
    assert fig["max_abs_error_rad"][1] == 0.0
    assert math.inf in fig["trend_max_abs_error_rad"]  # (JSON: null, drawn as a gap)


# --- the sparkline -------------------------------------------------------------------------------
def test_sparkline_scales_to_the_largest_value():
    assert sparkline([0.0, 1.0, 2.0, 4.0, 8.0]) == "▁▂▃▅█"
    assert sparkline([i / 8 for i in range(8)] + [1.0]) == BLOCKS + "█"
    assert sparkline([1.0, 2.0], scale=4.0) == "▃▅"
    assert sparkline([8.0], scale=4.0) == "█"  # above the scale: clipped, not an index error


def test_sparkline_empty_constant_and_zero():
    assert sparkline([]) == ""
    assert sparkline([3.0, 3.0, 3.0]) == "███"
    assert sparkline([0.0, 0.0]) == "▁▁"


def test_sparkline_missing_and_non_finite_values_are_gaps():
    assert sparkline([None, 1.0, math.nan, 0.5, math.inf]) == f"{GAP}█{GAP}▅{GAP}"
    assert sparkline([None, math.nan]) == GAP * 2


# --- the status text -----------------------------------------------------------------------------
def status(state="tracking", **kw) -> dict:
    st = {
        "state": state,
        "pid": 1234,
        "controller": "pid",
        "trajectory": "sine",
        "q_rad": [0.5, 1.0],
        "drive_enable": state in ("idle", "tracking"),
        "cycles": 2500,
        "rate_hz": 500.0,
        "t_s": 5.0,
        "loop": {},
        "loop_window_cycles": 1000,
        "trips": [],
        "log": "/tmp/x.mcap",
        "socket": "/tmp/s.sock",
        "error_rad": [0.0012, -0.0042] if state == "tracking" else None,
        "error_window_s": 5.0,
        "error_window_samples": 100,
        "rms_error_rad": [0.001, 0.003] if state == "tracking" else None,
        "max_abs_error_rad": [0.002, 0.0042] if state == "tracking" else None,
        "trend_period_s": 0.25,
        "trend_max_abs_error_rad": [0.0, 0.0021, 0.0042, None],
    }
    st.update(kw)
    return st


def test_tracking_text_shows_the_error_and_the_trend_with_its_scale():
    text = format_status(status())
    assert "θd − θ now (1.20, -4.20) mrad" in text
    assert "last 5 s (100 samples): rms (1.00, 3.00), max |e| (2.00, 4.20) mrad" in text
    assert f"|e| 1 s ▁▅█{GAP} max 4.20 mrad" in text


def test_an_error_of_a_stale_cycle_says_how_old_it_is():
    assert (
        "mrad (of a cycle 2.5 s old: the loop has published nothing since)"
        in error_lines(status(heartbeat_age_s=2.5))[0]
    )
    assert error_lines(status(heartbeat_age_s=0.01))[0].endswith("(1.20, -4.20) mrad")


@pytest.mark.parametrize(
    "state, why",
    [("idle", "idle, holding position"), ("disarmed", "disarmed, drives disabled"), ("stopping", "stopping")],
)
def test_states_that_do_not_track_say_so_instead_of_a_figure(state, why):
    lines = error_lines(status(state))
    assert lines == [f"  error       none: not tracking ({why})"]


def test_a_daemon_without_the_tracking_fields_gets_no_error_lines():
    old = {k: v for k, v in status().items() if "error" not in k and "trend" not in k}
    assert error_lines(old) == [] and "sepa daemon pid 1234: tracking" in format_status(old)


def test_a_fault_shows_the_fault_and_no_error_figure():
    trip = {"guard": "following_error", "t_s": 3.2, "reason": "joint 1 |e| 0.31 rad > 0.2 rad"}
    text = format_status(status("faulted", trips=[trip]))
    assert "none: not tracking (faulted, latched by following_error: joint 1 |e| 0.31 rad > 0.2 rad)" in text
    assert "mrad" not in text and "|e| " not in text.split("trips")[0].split("error")[1]


# --- --watch against a socket served here --------------------------------------------------------
class StatusServer:
    """A Unix socket answering ``answers`` status requests (one per connection), then going away."""

    def __init__(self, path, answers: int):
        self.path = str(path)
        self.listen = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listen.bind(self.path)
        self.listen.listen(4)
        self.answers = answers
        self.served = 0
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        while self.served < self.answers:
            conn, _ = self.listen.accept()
            with conn:
                f = conn.makefile("rb")
                assert json.loads(f.readline()) == {"op": "status"}
                self.served += 1
                st = status(cycles=self.served)
                conn.sendall((json.dumps({"ok": True, "op": "status", "data": st}) + "\n").encode())
        self.listen.close()
        os.unlink(self.path)


def test_watch_count_prints_that_many_blocks_when_not_a_terminal(tmp_path):
    srv = StatusServer(tmp_path / "s.sock", 3)
    out = io.StringIO()
    assert watch(srv.path, 0.05, 3, False, out) == 0
    blocks = out.getvalue().split("\n\n")
    assert [b.split("\n")[0] for b in blocks[:3]] == ["sepa daemon pid 1234: tracking"] * 3
    assert blocks[3] == "" and "\x1b[" not in out.getvalue()
    assert [f"cycles      {k} at" in b for k, b in zip((1, 2, 3), blocks)] == [True] * 3


def read_all(fd: int) -> bytes:
    """Everything written to the pty so far (a pty read returns a part at a time)."""
    data = b""
    while select.select([fd], [], [], 0.5)[0]:
        data += os.read(fd, 1 << 16)
    return data


def test_watch_on_a_terminal_redraws_in_place(tmp_path):
    srv = StatusServer(tmp_path / "s.sock", 2)
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 72, 0, 0))
    try:
        with open(slave, "w", encoding="utf-8", closefd=False) as out:
            assert watch(srv.path, 0.05, 2, False, out) == 0
        data = read_all(master).decode()
    finally:
        os.close(master)
        os.close(slave)
    lines = format_status(status()).split("\n")
    # back up exactly the first block's rows (its long lines wrap on 72 columns), clear, redraw
    rows = len(lines) + sum(1 for line in lines if len(line) > 72)
    first, second = data.split(f"\x1b[{rows}F\x1b[J")
    assert first.count("sepa daemon pid") == 1 and second.count("sepa daemon pid") == 1


def test_watch_json_is_one_object_a_line(tmp_path):
    srv = StatusServer(tmp_path / "s.sock", 2)
    out = io.StringIO()
    assert watch(srv.path, 0.05, 2, True, out) == 0
    lines = out.getvalue().splitlines()
    assert [json.loads(line)["cycles"] for line in lines] == [1, 2]
    assert json.loads(lines[0])["trend_max_abs_error_rad"][-1] is None


def test_watch_ends_with_a_message_when_the_daemon_goes_away(tmp_path, capsys):
    srv = StatusServer(tmp_path / "s.sock", 2)
    rc = sepa_cli.main(["status", "--socket", srv.path, "--watch", "0.05"])
    out, err = capsys.readouterr()
    assert rc == 1 and out.count("sepa daemon pid") == 2
    assert "the daemon went away after 2 refreshes" in err and srv.path in err


def test_watch_without_a_daemon_is_the_usual_error(tmp_path, capsys):
    rc = sepa_cli.main(["status", "--socket", str(tmp_path / "none.sock"), "--watch", "--count", "2"])
    assert rc == 1 and "no sepa daemon at" in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["0", "-1", "nan", "x"])
def test_watch_period_and_count_are_checked(bad, capsys):
    with pytest.raises(SystemExit) as exc:
        sepa_cli.main(["status", "--watch", bad])
    assert exc.value.code == 2 and "--watch" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sepa_cli.main(["status", "--count", bad])
