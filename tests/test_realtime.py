"""Real-time plumbing: absolute-deadline sleep, and a warning (not a failure) where RT is not permitted."""

import os
import subprocess
import sys
import textwrap
import time

import pytest

from sepa.realtime import DeadlineSleeper, GcGuard, setup_control_thread


def test_sleep_until_an_absolute_deadline_never_returns_early():
    sleeper = DeadlineSleeper()
    for delay_ns in (0, 200_000, 2_000_000):
        deadline = time.monotonic_ns() + delay_ns
        sleeper.sleep_until_ns(deadline)
        assert time.monotonic_ns() >= deadline


def test_a_deadline_in_the_past_returns_at_once():
    sleeper = DeadlineSleeper()
    t0 = time.monotonic_ns()
    sleeper.sleep_until_ns(t0 - 10_000_000_000)  # ten seconds ago: no sleeping "until then"
    assert time.monotonic_ns() - t0 < 1_000_000_000


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to an unprivileged uid in a child")
def test_unprivileged_control_thread_gets_warnings_not_errors():
    child = textwrap.dedent("""
        import os, resource, json
        from sepa.realtime import setup_control_thread  # import before losing access to the venv
        resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
        resource.setrlimit(resource.RLIMIT_MEMLOCK, (0, 0))
        os.setgid(65534); os.setuid(65534)
        rep = setup_control_thread(80, True, None)
        print(json.dumps({"fifo": rep.fifo_priority, "locked": rep.memory_locked, "warnings": rep.warnings}))
    """)
    out = subprocess.run(
        [sys.executable, "-c", child],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert out.returncode == 0, out.stderr
    import json

    rep = json.loads(out.stdout)
    assert rep["fifo"] is None and rep["locked"] is False
    assert any("SCHED_FIFO" in w for w in rep["warnings"])
    assert any("mlockall" in w for w in rep["warnings"])


def test_pinning_to_a_cpu_that_does_not_exist_is_a_warning():
    rep = setup_control_thread(None, False, [4096])
    assert rep.cpus is None and any("pin" in w for w in rep.warnings)


def test_gc_guard_disables_and_restores_collection():
    import gc

    assert gc.isenabled()
    with GcGuard():
        assert not gc.isenabled()
    assert gc.isenabled()
