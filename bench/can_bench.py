"""CAN bridge path benchmark: SYNC→TPDO round trip and the highest sustainable cycle rate.

    .venv/bin/python bench/can_bench.py [--cycles N] [--rates 500,1000,2000,3000] [--no-bus-timing]

Two set-ups, each with a realtime SimDriver behind the emulated bridge:
  in-process   — driver and BridgeEmulator thread in this process, python-can ``virtual`` bus;
  socket bus   — BridgeEmulator in another process (``python -m sepa.cli.emulate``),
                 driver here, over the ``sepa-socket`` interface.

For each: a free-running burst (read+write back to back: the software ceiling), then paced runs
sleeping to absolute deadlines at each rate. A rate counts as sustained when fewer than 1 % of
its cycles miss their deadline and no read times out. The bus itself (1 Mbit/s, worst-case
stuffing) caps the rate separately: see ``bus-limited rate`` (create() refuses rates above
``max_bus_load`` of it; this bench builds the driver directly to measure the software).
Results are printed, never asserted.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sepa.drivers.base import DriverError  # noqa: E402
from sepa.drivers.canbridge import BridgeEmulator, CanBridgeDriver, CanBridgeParams, bus_load  # noqa: E402
from sepa.drivers.canbridge.params import BridgeEmulatorParams  # noqa: E402
from sepa.drivers.sim import SimDriver, SimParams  # noqa: E402
from sepa.robots import rig  # noqa: E402


def run_cycles(drv: CanBridgeDriver, n: int, rate_hz: float | None, timeout_s: float = 0.02) -> dict:
    """n read/write cycles, free running (rate None) or paced to absolute deadlines."""
    rtts = np.empty(n)
    late = timeouts = 0
    period = None if rate_hz is None else 1.0 / rate_hz
    u = np.zeros(2)
    t0 = time.monotonic()
    deadline = t0
    done = 0
    for k in range(n):
        try:
            drv.read(timeout_s)
            rtts[done] = drv.stats.round_trip_s_last
            done += 1
        except DriverError as exc:
            if exc.kind != "timeout":
                raise
            timeouts += 1
        u[0] = 0.05 * np.sin(k * 0.01)
        u[1] = -u[0]
        drv.write(u, True, timeout_s)
        if period is not None:
            deadline += period
            now = time.monotonic()
            if now > deadline:
                late += 1
                if now > deadline + period:  # fell a whole period behind: resynchronise
                    deadline = now
            else:
                time.sleep(deadline - now)
    elapsed = time.monotonic() - t0
    r = rtts[:done] * 1e3
    return {
        "cycles": n,
        "rate_hz": n / elapsed,
        "p50_ms": float(np.percentile(r, 50)) if done else float("nan"),
        "p99_ms": float(np.percentile(r, 99)) if done else float("nan"),
        "max_ms": float(r.max()) if done else float("nan"),
        "late": late,
        "timeouts": timeouts,
    }


def report(title: str, drv: CanBridgeDriver, cycles: int, rates: list[float]) -> None:
    print(f"\n== {title} ==")
    run_cycles(drv, 200, None)  # warm-up
    free = run_cycles(drv, cycles, None)
    print(
        f"free-running: {free['rate_hz']:7.0f} cycles/s  RTT p50 {free['p50_ms']:.3f} ms  p99 {free['p99_ms']:.3f} ms  "
        f"max {free['max_ms']:.3f} ms  timeouts {free['timeouts']}"
    )
    best = None
    for rate in rates:
        res = run_cycles(drv, cycles, rate)
        ok = res["late"] < 0.01 * cycles and res["timeouts"] == 0
        best = rate if ok else best
        print(
            f"paced {rate:6.0f} Hz: achieved {res['rate_hz']:7.0f} Hz  RTT p50 {res['p50_ms']:.3f} ms  p99 {res['p99_ms']:.3f} ms  "
            f"late {res['late']:5d}/{cycles}  timeouts {res['timeouts']}  {'sustained' if ok else 'NOT sustained'}"
        )
    print(f"highest sustained rate tried: {best if best else 'none'} Hz")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--rates", default="500,1000,2000,3000")
    ap.add_argument("--no-bus-timing", action="store_true", help="emulator delivers at once (software overhead only)")
    args = ap.parse_args(argv)
    rates = [float(x) for x in args.rates.split(",")]
    params = CanBridgeParams(emulator=BridgeEmulatorParams(bus_timing=not args.no_bus_timing))
    load_1k = bus_load(params, 1000.0)
    print(
        f"bus: {params.bitrate_bit_s / 1e6:g} Mbit/s, worst-case cycle {load_1k:.3f} ms of bus "
        f"→ bus-limited rate {1.0 / load_1k * 1e3:.0f} Hz at 100 % load, "
        f"{params.max_bus_load / load_1k * 1e3:.0f} Hz at max_bus_load {params.max_bus_load:g}"
    )
    print(
        f"emulator bus timing: {'off' if args.no_bus_timing else 'on (' + params.emulator.stuffing + ' stuffing)'}; "
        f"python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}"
    )

    sim_params = SimParams(time_base="realtime")
    emu = BridgeEmulator(params, SimDriver(sim_params, rig(), 1000.0), channel="bench")
    drv = CanBridgeDriver(params, "virtual", "bench", emulator=emu)
    drv.open()
    try:
        report("in-process emulator, python-can virtual bus", drv, args.cycles, rates)
    finally:
        drv.close()

    tmp = tempfile.mkdtemp(prefix="sepa-can-bench-")
    sock = os.path.join(tmp, "bus.sock")
    cfg = os.path.join(tmp, "bench.toml")
    with open(cfg, "w") as f:
        f.write(
            f"schema_version = 1\n[daq.canbridge.emulator]\nbus_timing = {'false' if args.no_bus_timing else 'true'}\n"
        )
    proc = subprocess.Popen(
        [sys.executable, "-m", "sepa.cli.emulate", "canbridge", "--socket", sock, "--config", cfg],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        if not line.startswith("ready:"):
            print(f"emulator process did not start: {line!r}")
            return 1
        drv = CanBridgeDriver(params, "sepa-socket", sock)
        drv.open()
        try:
            report("emulator in another process, sepa-socket bus", drv, args.cycles, rates)
        finally:
            drv.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
