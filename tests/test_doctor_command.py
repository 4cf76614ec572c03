"""`sepa doctor`: the latency figures, the verdict, cyclictest's parser, and the command end to end.

The end-to-end test runs the real command (the daemon's loop in real time on the simulator, and
cyclictest when installed) for a short time and checks the report's structure and that its
figures agree with each other, never that they are small (this machine is shared).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from sepa.doctor import latency as lat
from sepa.doctor.checks import STATUSES, Finding
from sepa.doctor.cyclictest import HISTOGRAM_US, find_cyclictest, parse_cyclictest
from sepa.doctor.report import overall

# What `cyclictest -m -p 80 -i 1000 -l 200 -q -h 20` printed on a loaded machine (zero bins left out).
CYCLICTEST_OUT = """# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000
000009 000001
000010 000002
000011 000003
000012 000005
000019 000043
# Total: 000000054
# Min Latencies: 00009
# Avg Latencies: 00032
# Max Latencies: 00103
# Histogram Overflows: 00146
# Histogram Overflow at cycle number:
# Thread 0: 00000 00001 00005 # 00126 others
"""


def test_parse_cyclictest_counts_overflows_as_samples():
    ct = parse_cyclictest(CYCLICTEST_OUT)
    assert ct.samples == 200 and ct.overflows == 146 and int(ct.histogram.sum()) == 54
    assert (ct.min_us, ct.avg_us, ct.max_us) == (9.0, 32.0, 103.0)
    assert ct.percentile_us(0.5) == 9.0  # rank 1
    assert ct.percentile_us(27.0) == 19.0  # rank 54: the last histogram sample
    assert ct.percentile_us(50.0) == math.inf  # among the overflows
    assert ct.late(10.0) == 3 + 5 + 43 + 146 and ct.late(1000.0) == 146  # bins 11, 12, 19 and the overflows
    with pytest.raises(ValueError, match="Total"):
        parse_cyclictest("000001 000002\n")


def loop_of(latency_us, compute_us, rate_hz=1000.0, missed=None) -> lat.LoopLatency:
    missed = np.zeros(len(latency_us), dtype=np.uint64) if missed is None else np.asarray(missed, dtype=np.uint64)
    return lat.LoopLatency(
        rate_hz=rate_hz,
        period_us=1e6 / rate_hz,
        duration_s=len(latency_us) / rate_hz,
        latency_us=np.asarray(latency_us, float),
        compute_us=np.asarray(compute_us, float),
        late_cycles=int(np.count_nonzero(missed)),
        missed_deadlines=int(missed.sum()),
        fifo_priority=80,
        lock_memory=True,
        cpus=None,
        warnings=[],
        trips=[],
        log_dropped=0,
    )


def test_margin_is_the_period_less_worst_wakeup_and_worst_compute():
    loop = loop_of([10, 300, 20], [400, 100, 50])
    assert loop.margin_us == 1000 - (300 + 400)
    assert loop.worst_cycle_us == 410  # the worst single cycle: 10 + 400
    assert loop.wakeup.max_us == 300 and loop.compute.percentiles_us["p50"] == 100


def test_verdict_states():
    assert lat.verdict(loop_of([10, 20], [100, 200])).status == "ok"  # margin 780 µs
    v = lat.verdict(loop_of([10, 500], [100, 400]))  # margin 100 µs
    assert v.status == "warning" and "margin of 100 µs" in v.text and "loop.rate_hz" in v.fix
    v = lat.verdict(loop_of([10, 900], [100, 400]))  # margin −300 µs
    assert v.status == "problem" and "margin of -300 µs" in v.text
    v = lat.verdict(loop_of([10, 1500, 20], [100, 100, 100], missed=[0, 1, 0]))
    assert v.status == "problem" and "1 late cycle(s)" in v.text
    # a late cycle is a problem whatever the margin says (it cannot be, but the verdict does not rely on it)
    assert lat.verdict(loop_of([10, 20], [100, 100], missed=[0, 1])).status == "problem"


def test_verdict_says_whether_the_host_explains_the_worst_wakeup():
    ct_host = parse_cyclictest(CYCLICTEST_OUT.replace("Max Latencies: 00103", "Max Latencies: 00900"))
    run = lat.CyclictestRun(["cyclictest"], ct_host, "ran")
    assert "the host's scheduling causes it" in lat.verdict(loop_of([10, 1000], [50, 50]), run).text
    run = lat.CyclictestRun(["cyclictest"], parse_cyclictest(CYCLICTEST_OUT), "ran")  # max 103 µs
    assert "look at the loop's process" in lat.verdict(loop_of([10, 1000], [50, 50]), run).text


def test_log2_histogram_counts_every_sample():
    h = lat.log2_histogram(np.array([0.2, 0.9, 1.0, 3.0, 1000.0, 5000.0]))
    assert sum(h["counts"]) == 6 and h["edges_us"][:4] == [0.0, 1.0, 2.0, 4.0]
    assert h["edges_us"][-1] > 5000.0 and len(h["edges_us"]) == len(h["counts"]) + 1
    assert h["counts"][:3] == [2, 1, 1]


def test_overall_status_is_the_worst():
    ok, warn, prob = (Finding("a", s, "") for s in ("ok", "warning", "problem"))
    na = Finding("b", "n/a", "")
    assert overall([ok, na], None) == "ok"
    assert overall([ok, warn], lat.Verdict("ok", "")) == "warning"
    assert overall([ok], lat.Verdict("problem", "")) == "problem"
    assert overall([prob], None) == "problem"
    assert overall([ok], None, latency_failed=True) == "problem"


def sepa(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "sepa", *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--duration", "-1"], "--duration"),
        (["--duration", "0", "--plot", "x.png"], "--plot needs a latency test"),
        (["--plot", "x.jpg"], "must end in .png"),
        (["--plot", "/nonexistent/x.png"], "no directory /nonexistent"),
        (["--config", "/nonexistent/sepa.toml", "--duration", "0"], "cannot read config /nonexistent/sepa.toml"),
        (["--duration", "0", "--bogus"], "unrecognized arguments: --bogus"),
    ],
)
def test_bad_usage_exits_2_naming_it(args, message):
    proc = sepa("doctor", *args)
    assert proc.returncode == 2, proc
    assert message in proc.stderr and proc.stdout == ""


def test_checks_only_text_report_lists_every_item():
    proc = sepa("doctor", "--duration", "0")
    assert proc.returncode in (0, 1), proc.stderr
    for item in (
        "kernel",
        "governor",
        "smt",
        "isolation",
        "irq_affinity",
        "cpu_dma_latency",
        "rt_throttling",
        "rlimit_rtprio",
        "rlimit_memlock",
        "swap",
        "serial_latency_timer",
        "can",
    ):
        assert f" {item} " in proc.stdout
    assert "Overall: " in proc.stdout and "Latency test" not in proc.stdout


def test_doctor_end_to_end_json_and_plot(tmp_path):
    plot = tmp_path / "latency.png"
    proc = sepa("doctor", "--duration", "0.5", "--json", "--plot", str(plot))
    assert proc.returncode in (0, 1), proc.stderr
    doc = json.loads(proc.stdout)

    # the checks
    assert len(doc["checks"]) == 12 and len({c["item"] for c in doc["checks"]}) == 12
    for c in doc["checks"]:
        assert c["status"] in STATUSES and c["value"]
        assert bool(c["fix"]) == (c["status"] in ("warning", "problem")), c
    assert sum(doc["check_counts"].values()) == 12
    assert doc["config"] == {
        "source": "<embedded default>",
        "rate_hz": 1000.0,
        "period_us": 1000.0,
        "backend": "sim",
        "fifo_priority": 80,
        "lock_memory": True,
        "cpus": None,
    }

    # the loop's figures agree with each other
    L = doc["latency"]
    assert L["forced"] == ["daq.backend=sim", "sim.time_base=realtime"] and L["duration_s"] == 0.5
    loop = L["loop"]
    n = loop["wakeup"]["samples"]
    assert n >= 500 and loop["compute"]["samples"] == n  # 0.5 s at 1 kHz, plus the stop ramp
    for d in (loop["wakeup"], loop["compute"]):
        ps = [d["p50_us"], d["p90_us"], d["p99_us"], d["p99.9_us"], d["max_us"]]
        assert ps == sorted(ps)
    assert loop["compute"]["p50_us"] > 0
    assert sum(loop["histogram"]["counts"]) == n
    assert 0 <= loop["late_cycles"] <= loop["missed_deadlines"] and loop["late_cycles"] <= n
    worst = loop["wakeup"]["max_us"] + loop["compute"]["max_us"]
    assert loop["margin_us"] == pytest.approx(L["period_us"] - worst)
    assert loop["worst_cycle_us"] <= worst + 1e-6
    if loop["late_cycles"]:
        assert loop["wakeup"]["max_us"] > L["period_us"]

    # the verdict follows from them
    v = L["verdict"]
    expected = (
        "problem"
        if loop["margin_us"] <= 0 or loop["late_cycles"]
        else "ok"
        if loop["margin_us"] > lat.MARGIN_OK_SHARE * L["period_us"]
        else "warning"
    )
    assert v["status"] == expected and f"margin of {loop['margin_us']:.0f} µs" in v["text"]
    assert doc["status"] == overall(
        [Finding(c["item"], c["status"], "") for c in doc["checks"]], lat.Verdict(v["status"], "")
    )
    assert proc.returncode == (1 if doc["status"] == "problem" else 0)

    # cyclictest beside it, when installed
    ct = L["cyclictest"]
    if find_cyclictest() is None:
        assert ct["status"].startswith("not installed") and ct["command"] is None
    elif ct["status"] == "ran":
        assert (
            ct["samples"] == n
            and f"-l {n}" in ct["command"]
            and "-i 1000" in ct["command"]
            and "-p 80" in ct["command"]
        )
        assert "--laptop" in ct["command"]  # like the loop, it leaves /dev/cpu_dma_latency alone
        finite = [x for x in (ct["p50_us"], ct["p90_us"], ct["p99_us"]) if x is not None]
        assert finite == sorted(finite) and ct["min_us"] <= ct["max_us"]
        assert 0 <= ct["late_cycles"] <= n
    else:
        assert ct["status"].startswith("failed")

    # the plot is a PNG
    assert doc["plot"] == str(plot) and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.skipif(find_cyclictest() is None, reason="cyclictest (rt-tests) is not installed")
def test_cyclictest_beside_runs_at_the_loops_period_priority_and_cpus():
    loop = loop_of(np.full(100, 50.0), np.full(100, 100.0), rate_hz=500.0)
    run = lat.run_cyclictest_beside(loop, 70, [0])
    if run.status.startswith("failed"):  # e.g. SCHED_FIFO refused here: the reason is kept
        assert run.command is None and run.result is None
        return
    assert run.status == "ran" and run.result.samples == 100
    assert run.command[1:] == [
        "-m",
        "-p",
        "70",
        "-i",
        "2000",
        "-l",
        "100",
        "-q",
        "-h",
        str(HISTOGRAM_US),
        "--laptop",
        "--affinity=0",
    ]


def test_the_two_functions_mount_on_any_parser(capsys):
    """How another CLI mounts the verb: add_arguments on its parser, run with the parsed args."""
    import argparse

    from sepa.doctor import command

    parser = argparse.ArgumentParser(prog="x")
    command.add_arguments(parser)
    rc = command.run(parser.parse_args(["--duration", "0", "--json"]))
    doc = json.loads(capsys.readouterr().out)
    assert rc == (1 if doc["status"] == "problem" else 0) and doc["latency"] is None and len(doc["checks"]) == 12
    assert command.run(parser.parse_args(["--duration", "-2"])) == 2
    assert "--duration" in capsys.readouterr().err
