"""AD512 link benchmark: round-trip latency and the highest sustainable cycle rate against the emulator.

    .venv/bin/python bench/ad512_bench.py [--quick] [--json]     (also run by `python -m bench`)

For each link model (UART 115200 and 921600 baud, USB full speed 1 ms frames, USB high speed
125 µs microframes) the emulator runs in its own process (``python -m sepa emulate
ad512``, the simulated rig behind it) and the host driver in this one:

- back to back: write()+read() as fast as possible → round trip p50/p99/max (the driver's own
  per-request measurement) and the cycle throughput;
- paced: cycles at absolute deadlines (clock_nanosleep) at increasing rates; a rate is
  sustained when at most 1 % of cycles overrun their period and no request fails;
- the host's CPU time per back-to-back cycle (the driver's Python cost, the emulator excluded).

Results are printed, never asserted: timing belongs to benchmarks (ARCHITECTURE.md).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from sepa.drivers.ad512 import Ad512Driver, Ad512Params, LinkParams
from sepa.drivers.base import DriverError
from sepa.realtime import DeadlineSleeper

MODELS = [
    ("UART 115200 baud", {"kind": "uart", "baud_rate": 115200}, [150, 200, 250, 300, 350, 400]),
    ("UART 921600 baud", {"kind": "uart", "baud_rate": 921600}, [500, 1000, 1500, 2000, 2500, 3000]),
    ("USB full speed (1 ms frames)", {"kind": "usb", "usb_frame_s": 1e-3}, [250, 500, 700, 900, 1000, 1200]),
    ("USB high speed (125 µs)", {"kind": "usb", "usb_frame_s": 125e-6}, [1000, 1500, 2000, 2500, 3000, 4000]),
]


def start_emulator(link: str, link_fields: dict, params: Ad512Params) -> subprocess.Popen:
    sets = [f"daq.ad512.link.{k}={json.dumps(v)}" for k, v in link_fields.items()]
    sets += [
        f"daq.ad512.request_timeout_s={params.request_timeout_s}",
        f"daq.ad512.max_retries={params.max_retries}",
        f"daq.ad512.watchdog_timeout_ms={params.watchdog_timeout_ms}",
    ]
    cmd = [sys.executable, "-m", "sepa", "emulate", "ad512", "--pty-link", link]
    for s in sets:
        cmd += ["--set", s]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if not select.select([proc.stdout], [], [], 30.0)[0] or "ad512 emulator" not in proc.stdout.readline():
        proc.kill()
        raise RuntimeError(f"emulator did not start: {proc.stderr.read()}")
    return proc


def back_to_back(drv: Ad512Driver, n: int) -> dict:
    units = np.array([0.05, -0.05])
    rtt = np.empty(n)
    t0, c0 = time.perf_counter(), time.process_time()
    for i in range(n):
        drv.write(units, True, 0.5)
        drv.read(0.5)
        rtt[i] = drv.stats.round_trip_s_last
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "cycles": n,
        "rate_hz": n / wall,
        "rtt_p50_ms": float(np.percentile(rtt, 50) * 1e3),
        "rtt_p99_ms": float(np.percentile(rtt, 99) * 1e3),
        "rtt_max_ms": float(rtt.max() * 1e3),
        "host_cpu_us_per_cycle": cpu / n * 1e6,
    }


def paced(drv: Ad512Driver, rate_hz: float, duration_s: float) -> dict:
    period_ns = int(1e9 / rate_hz)
    n = max(1, int(duration_s * rate_hz))
    sleeper = DeadlineSleeper()
    units = np.array([0.05, -0.05])
    overruns = errors = 0
    deadline = time.monotonic_ns() + period_ns
    for _ in range(n):
        sleeper.sleep_until_ns(deadline)
        try:
            drv.write(units, True, 0.5)
            drv.read(0.5)
        except DriverError:
            errors += 1
        deadline += period_ns
        now = time.monotonic_ns()
        if now > deadline:
            overruns += 1
            deadline = now + period_ns - (now - deadline) % period_ns  # skip missed deadlines, no burst
    return {"rate_hz": rate_hz, "cycles": n, "overrun_pct": 100.0 * overruns / n, "errors": errors}


def bench_model(name: str, link_fields: dict, rates: list[int], quick: bool) -> dict:
    params = Ad512Params(
        link=LinkParams(**link_fields), request_timeout_s=0.05, max_retries=2, watchdog_timeout_ms=1000
    )
    with tempfile.TemporaryDirectory() as d:
        link = os.path.join(d, "ad512")
        emu = start_emulator(link, link_fields, params)
        try:
            drv = Ad512Driver(params, link)  # no rate check: the bench measures past the limit
            drv.open()
            try:
                back_to_back(drv, 100)  # warm up
                b2b = back_to_back(drv, 500 if quick else 2000)
                runs = []
                best = 0.0
                for r in rates:
                    res = paced(drv, r, 0.5 if quick else 1.5)
                    runs.append(res)
                    if res["overrun_pct"] <= 1.0 and res["errors"] == 0:
                        best = max(best, r)
                drv.refresh_stats()
                retrans = drv.stats.retransmits
            finally:
                drv.close()
        finally:
            emu.send_signal(signal.SIGTERM)
            emu.wait(10)
    return {
        "link": name,
        "model_rtt_worst_ms": params.round_trip_s(True) * 1e3,
        "model_rtt_mean_ms": params.round_trip_s(False) * 1e3,
        "accepted_max_rate_hz": params.max_rate_hz(),
        "back_to_back": b2b,
        "paced": runs,
        "highest_sustained_rate_hz": best,
        "retransmits": retrans,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="shorter runs")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    args = ap.parse_args(argv)
    quick = args.quick or os.environ.get("SEPA_BENCH_QUICK") == "1"  # `python -m bench --quick`
    results = [bench_model(n, f, r, quick) for n, f, r in MODELS]
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print(f"AD512 link vs emulator (separate process), {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    print(
        f"{'link':30} {'model RTT':>14} {'RTT p50':>8} {'p99':>7} {'max':>7} {'b2b rate':>9} "
        f"{'sustained':>10} {'accepted':>9} {'retx':>5} {'host CPU':>9}"
    )
    for r in results:
        b = r["back_to_back"]
        print(
            f"{r['link']:30} {r['model_rtt_mean_ms']:5.2f}–{r['model_rtt_worst_ms']:5.2f} ms "
            f"{b['rtt_p50_ms']:6.2f}ms {b['rtt_p99_ms']:5.2f}ms {b['rtt_max_ms']:5.2f}ms {b['rate_hz']:7.0f}Hz "
            f"{r['highest_sustained_rate_hz']:8.0f}Hz {r['accepted_max_rate_hz']:7.0f}Hz {r['retransmits']:5d} "
            f"{b['host_cpu_us_per_cycle']:6.0f} µs"
        )
        print("    paced: " + ", ".join(f"{p['rate_hz']:g} Hz {p['overrun_pct']:.1f}% over" for p in r["paced"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
