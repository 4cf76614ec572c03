"""Recorder benchmark (timing is measured here, never asserted by tests).

    python -m sepa.recorder.benchmark [--records 3600000] [--seconds 10] [--dir DIR] [--json]

Measures:
  * put_cycle cost (p50/p99/max, µs) in bursts that fit the ring;
  * writer throughput (records/s) and file size: a lockstep run of --records records put as fast
    as possible (back-pressure makes the producer wait for the writer);
  * read_log decode time for that file (3.6 M records = an hour at 1 kHz);
  * drops and put cost for a paced real-time loop at 1 kHz and 5 kHz for --seconds each.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from sepa.record_layout import CYCLE_FIELDS, CYCLE_N_VALUES, CYCLE_OFFSETS
from sepa.recorder.params import RecorderParams
from sepa.recorder.reader import read_log
from sepa.recorder.recorder import Recorder

UINT = {name for name, typ, _, _ in CYCLE_FIELDS if typ == "uint64"}


class CycleSource:
    """Plausible cycle values (smooth signals plus noise) updated in place, cheaply."""

    def __init__(self, rate_hz: float, seed: int = 1):
        self.dt = 1.0 / rate_hz
        self.values = [0.0] * CYCLE_N_VALUES
        for name in UINT:
            self.values[CYCLE_OFFSETS[name][0]] = 0
        self.values[CYCLE_OFFSETS["state"][0]] = 3
        self.values[CYCLE_OFFSETS["drive_enable"][0]] = 1
        self.noise = np.random.default_rng(seed).standard_normal(4096).tolist()
        self.float_slots = [
            i
            for name, (start, count) in CYCLE_OFFSETS.items()
            if name not in UINT and name not in ("t_s",)
            for i in range(start, start + count)
        ]

    def at(self, i: int) -> list:
        v = self.values
        t = i * self.dt
        v[0] = i
        v[1] = t
        v[2] = t
        s = math.sin(t)
        noise = self.noise
        for k, slot in enumerate(self.float_slots):
            v[slot] = s * (k + 1) + 1e-3 * noise[(i + k) & 4095]
        return v


def put_cost(directory: Path, bursts: int = 20, burst: int = 20000) -> dict:
    rec = Recorder(RecorderParams(directory=str(directory)), "cost.mcap", lockstep=False)
    rec.start()
    src = CycleSource(1000.0)
    samples = []
    clock = time.perf_counter_ns
    gc.disable()
    try:
        i = 0
        for _ in range(bursts):
            for _ in range(burst):
                v = src.at(i)
                t0 = clock()
                rec.put_cycle(v)
                samples.append(clock() - t0)
                i += 1
            while rec.stats().queued:
                time.sleep(0.01)
    finally:
        gc.enable()
    result = rec.close()
    # the cost of the clock call pair itself
    empty = []
    for _ in range(100000):
        t0 = clock()
        empty.append(clock() - t0)
    a = np.array(samples) / 1000.0
    return {
        "put_cycle_us_p50": float(np.percentile(a, 50)),
        "put_cycle_us_p99": float(np.percentile(a, 99)),
        "put_cycle_us_max": float(a.max()),
        "timer_overhead_us_p50": float(np.median(empty)) / 1000.0,
        "samples": len(a),
        "dropped": result.dropped,
    }


def throughput_and_decode(directory: Path, records: int) -> dict:
    rec = Recorder(RecorderParams(directory=str(directory)), "hour.mcap", lockstep=True, rate_hz=1000.0)
    rec.start()
    src = CycleSource(1000.0)
    t0 = time.perf_counter()
    for i in range(records):
        rec.put_cycle(src.at(i))
        if i % 1000 == 0:
            rec.put_status(i / 1000.0, {"state": "run", "i": i})
    t_put = time.perf_counter() - t0
    result = rec.close(timeout_s=600)
    t_write = time.perf_counter() - t0
    size = sum(p.stat().st_size for p in result.parts)
    t1 = time.perf_counter()
    log = read_log(result.parts)
    t_read = time.perf_counter() - t1
    assert len(log.cycles) == records, (len(log.cycles), records)
    raw = records * log.cycles.dtype.itemsize
    return {
        "records": records,
        "writer_records_per_s": records / t_write,
        "producer_s": t_put,
        "write_total_s": t_write,
        "file_bytes": size,
        "raw_bytes": raw,
        "compression_ratio": raw / size,
        "read_log_s": t_read,
        "read_log_records_per_s": records / t_read,
        "errors": result.errors,
    }


def paced(directory: Path, rate_hz: float, seconds: float) -> dict:
    rec = Recorder(RecorderParams(directory=str(directory)), f"paced{int(rate_hz)}.mcap", lockstep=False)
    rec.start()
    src = CycleSource(rate_hz)
    n = int(rate_hz * seconds)
    period = 1.0 / rate_hz
    costs = np.zeros(n)
    dropped = 0
    late = 0
    clock = time.perf_counter
    gc.disable()
    try:
        start = clock()
        for i in range(n):
            deadline = start + i * period
            while True:
                left = deadline - clock()
                if left <= 0:
                    break
                if left > 0.0002:
                    time.sleep(left - 0.0001)
            if clock() - deadline > period:
                late += 1
            v = src.at(i)
            t0 = clock()
            ok = rec.put_cycle(v)
            costs[i] = clock() - t0
            dropped += not ok
            if i % int(rate_hz) == 0:
                rec.put_status(i * period, {"i": i})
    finally:
        gc.enable()
    result = rec.close()
    us = costs * 1e6
    return {
        "rate_hz": rate_hz,
        "seconds": seconds,
        "records": n,
        "dropped": dropped,
        "written": result.records,
        "late_cycles": late,
        "put_cycle_us_p50": float(np.percentile(us, 50)),
        "put_cycle_us_p99": float(np.percentile(us, 99)),
        "put_cycle_us_max": float(us.max()),
        "errors": result.errors,
    }


def startup(directory: Path, n: int = 5) -> dict:
    times = []
    for k in range(n):
        rec = Recorder(RecorderParams(directory=str(directory)), f"start{k}.mcap", lockstep=False)
        t0 = time.perf_counter()
        rec.start()
        times.append(time.perf_counter() - t0)
        rec.close()
    return {"start_s_median": float(np.median(times)), "start_s_max": float(max(times))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--records", type=int, default=3_600_000, help="records of the throughput/decode run")
    ap.add_argument("--seconds", type=float, default=10.0, help="duration of each paced run, s")
    ap.add_argument("--dir", type=Path, default=None, help="where to write (default: a temporary dir)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="sepa-recbench-", dir=args.dir))
    try:
        out = {"startup": startup(tmp), "put_cost": put_cost(tmp)}
        for rate in (1000.0, 5000.0):
            out[f"paced_{int(rate)}hz"] = paced(tmp, rate, args.seconds)
        out["throughput_decode"] = throughput_and_decode(tmp, args.records)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            print(k)
            for kk, vv in v.items():
                print(f"  {kk}: {vv:.4g}" if isinstance(vv, float) else f"  {kk}: {vv}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
