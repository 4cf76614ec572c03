"""`sepa status` against a real daemon (`sepa start`, the simulated rig in real time at 500 Hz, the
real CLI and socket; helpers of tests/test_service_daemon.py): while tracking, the tracking error,
its window figures and trend; their agreement with the daemon's own log; `--watch --count`; a
fault shown as the fault, not as an error figure; `--watch` ending when the daemon goes away.

No timing is asserted: the waits are generous, the assertions are about what status answered and
what the log recorded.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from test_service_daemon import REPO, SEPA, Daemon, never_fifo, sepa, subreaper, wait_until  # noqa: F401

from sepa.cli.status import BLOCKS
from sepa.recorder import read_log
from sepa.states import STATE_CODES


@pytest.fixture
def daemon(tmp_path):
    d = Daemon(tmp_path)  # tolerant of late cycles (the Daemon's default): the fault here is the e-stop's
    yield d
    d.kill()


def status_json(d: Daemon) -> dict:
    r = sepa("status", "--config", d.config, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_status_while_tracking_matches_the_log_and_a_fault_shows_no_error(daemon):
    daemon.start()
    st = status_json(daemon)
    assert st["state"] == "disarmed" and st["error_rad"] is None and st["rms_error_rad"] is None
    assert "none: not tracking (disarmed, drives disabled)" in sepa("status", "--config", daemon.config).stdout

    daemon.send("arm")
    daemon.send("track")
    daemon.wait_state("tracking", phase="reference")
    # enough tracking for a few trend points and a window with samples
    st = wait_until(
        lambda: (lambda s: s if s["state"] == "tracking" and s["error_window_samples"] >= 20 else None)(
            status_json(daemon)
        ),
        20.0,
    )
    e = st["error_rad"]
    assert all(math.isfinite(x) for x in e)
    assert e == pytest.approx(np.subtract(st["q_ref_rad"], st["q_rad"]), abs=1e-12)
    assert st["error_window_s"] == 5.0 and all(math.isfinite(x) for x in st["rms_error_rad"])
    assert all(r <= m + 1e-12 for r, m in zip(st["rms_error_rad"], st["max_abs_error_rad"]))
    trend = [v for v in st["trend_max_abs_error_rad"] if v is not None]
    assert trend and all(v >= 0 for v in trend)

    text = sepa("status", "--config", daemon.config)
    assert text.returncode == 0, text.stderr
    assert "θd − θ now (" in text.stdout and "max |e| (" in text.stdout
    trend_line = next(line for line in text.stdout.splitlines() if line.startswith("  trend"))
    assert "|e| " in trend_line and trend_line.endswith("mrad") and set(BLOCKS) & set(trend_line)

    r = sepa("status", "--config", daemon.config, "--watch", "0.2", "--count", "3")
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("sepa daemon pid") == 3 and "\x1b[" not in r.stdout  # not a terminal: 3 blocks

    daemon.send("estop", "--reason", "status test")
    faulted = daemon.wait_state("faulted")
    assert faulted["error_rad"] is None and faulted["rms_error_rad"] is None
    assert faulted["max_abs_error_rad"] is None
    text = sepa("status", "--config", daemon.config).stdout
    assert "none: not tracking (faulted, latched by estop: emergency stop command from" in text
    assert "mrad" not in text

    assert sepa("stop", "--config", daemon.config).returncode == 0
    log = read_log(Path(st["log"]))
    c = log.cycles
    # the error is that of the cycle the status was taken at, as the loop recorded it
    k = int(np.flatnonzero(c["t_s"] == st["t_s"])[0])
    assert c["state"][k] == STATE_CODES["tracking"]
    assert e == pytest.approx(c["q_ref_rad"][k] - c["q_rad"][k], abs=1e-12)
    # the window's figures are over samples of the recorded cycles of the last 5 s
    win = c[(c["t_s"] > st["t_s"] - 5.0) & (c["t_s"] <= st["t_s"]) & (c["state"] == STATE_CODES["tracking"])]
    abs_e = np.abs(win["q_ref_rad"] - win["q_rad"])
    for j in (0, 1):
        assert abs_e[:, j].min() - 1e-12 <= st["rms_error_rad"][j] <= abs_e[:, j].max() + 1e-12
        assert st["max_abs_error_rad"][j] <= abs_e[:, j].max() + 1e-12
    tracked = c[c["state"] == STATE_CODES["tracking"]]
    assert max(trend) <= np.abs(tracked["q_ref_rad"] - tracked["q_rad"]).max() + 1e-12


def watcher(d: Daemon) -> subprocess.Popen:
    """`sepa status --watch 0.2` in the background, once it has printed its first block."""
    p = subprocess.Popen(
        SEPA + ["status", "--config", str(d.config), "--watch", "0.2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=REPO,
        preexec_fn=never_fifo,
    )
    assert p.stdout is not None and p.stdout.readline().startswith("sepa daemon pid")
    return p


def finish(p: subprocess.Popen) -> tuple[str, str]:
    try:
        return p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_watch_ends_on_ctrl_c_and_with_a_message_when_the_daemon_stops(daemon):
    daemon.start()
    w = watcher(daemon)
    time.sleep(0.5)
    w.send_signal(signal.SIGINT)
    out, err = finish(w)
    assert w.returncode == 0 and err == ""

    w = watcher(daemon)
    assert sepa("stop", "--config", daemon.config).returncode == 0
    out, err = finish(w)
    assert w.returncode == 1, (out, err)
    assert "sepa status: the daemon went away after" in err and str(daemon.sock) in err
