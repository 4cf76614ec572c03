"""What a connected live client costs the loop: one real-time run at 1 kHz, two spans.

    python -m bench.live_bench [--duration S] [--write-docs]

One `sepa run --live` of the simulated rig in real time (the embedded default: 1 kHz, the
medium sine), in its own process as an operator runs it. For the first part of the run no client
is connected; from about the middle on a Foxglove-protocol client (the ``websockets`` library)
is connected and subscribed to every topic, and reads everything the server sends. The loop's
latency and compute time are read back from the run's log, per span (half a second around the
subscription left out), so both spans come from the same run under the same load.

``--write-docs`` rewrites the measured block of docs/live.md (between its ``live_bench``
markers) with the figures and this command. Default duration 20 s (8 s under
``SEPA_BENCH_QUICK=1``). Times in µs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np

from sepa.recorder import read_log

REPO = Path(__file__).resolve().parent.parent
DOC = REPO / "docs" / "live.md"
BEGIN, END = "<!-- live_bench:begin -->", "<!-- live_bench:end -->"
#: cycle time left out on either side of the subscription and at the start, s
MARGIN_S = 0.5


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_listener(port: int, proc: subprocess.Popen, limit_s: float = 120.0) -> None:
    """Until the live server accepts TCP connections: it is bound as the run's log opens, just
    before the loop's first cycle (one probe connection, closed at once, before the loop runs)."""
    deadline = time.monotonic() + limit_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                return
        except OSError:
            time.sleep(0.02)
    raise RuntimeError("the live server did not start listening")


class Subscriber(threading.Thread):
    """Connects after ``delay_s``, subscribes to every advertised topic, reads until closed."""

    def __init__(self, url: str, delay_s: float):
        super().__init__(daemon=True)
        self.url, self.delay_s = url, delay_s
        self.counts: Counter[str] = Counter()
        self.bytes = 0
        self.first_t_s: float | None = None  # cycle time of the first joints message received
        self.error: str | None = None

    def run(self) -> None:
        from websockets.sync.client import connect

        time.sleep(self.delay_s)
        try:
            with connect(self.url, subprotocols=["foxglove.sdk.v1"], proxy=None, max_size=None) as ws:
                topics: dict[int, str] = {}
                while not topics:
                    msg = json.loads(ws.recv(timeout=10))
                    if msg.get("op") == "advertise":
                        topics = {i: ch["topic"] for i, ch in enumerate(msg["channels"], start=1)}
                        ids = {ch["topic"]: ch["id"] for ch in msg["channels"]}
                subs = [{"id": i, "channelId": ids[t]} for i, t in topics.items()]
                ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                for frame in ws:
                    if isinstance(frame, bytes) and frame[0] == 1:
                        sub_id = struct.unpack_from("<I", frame, 1)[0]
                        topic = topics[sub_id]
                        self.counts[topic] += 1
                        self.bytes += len(frame)
                        if self.first_t_s is None and topic == "/sepa/live/joints":
                            self.first_t_s = json.loads(frame[13:])["t_s"]
        except Exception as exc:  # noqa: BLE001 - the end of the run closes the connection
            if self.first_t_s is None:
                self.error = f"{type(exc).__name__}: {exc}"


def span_figures(cycles: np.ndarray) -> dict:
    lat, comp = cycles["latency_s"] * 1e6, cycles["compute_s"] * 1e6
    return {
        "cycles": int(len(cycles)),
        "latency_p50_us": float(np.percentile(lat, 50)),
        "latency_p99_us": float(np.percentile(lat, 99)),
        "latency_max_us": float(lat.max()),
        "compute_p50_us": float(np.percentile(comp, 50)),
        "compute_p99_us": float(np.percentile(comp, 99)),
        "late_cycles": int((cycles["missed_deadlines"] > 0).sum()),
    }


def measure(duration_s: float, workdir: Path) -> dict:
    port = free_port()
    log = workdir / "live-bench.mcap"
    cmd = [
        sys.executable,
        "-m",
        "sepa",
        "run",
        "--live",
        "--duration",
        f"{duration_s:g}",
        "--set",
        f"live.port={port}",
        "--log",
        str(log),
        "--json",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=workdir)
    wait_for_listener(port, proc)
    client = Subscriber(f"ws://127.0.0.1:{port}", duration_s / 2)  # the loop started just now: half-way
    client.start()
    out, err = proc.communicate(timeout=duration_s + 120)
    client.join(timeout=30)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: {err.strip()}")
    if client.first_t_s is None:
        raise RuntimeError(f"the client received nothing ({client.error})")
    cycles = read_log([log]).cycles
    t = cycles["t_s"]
    sub = client.first_t_s
    end = min(duration_s, float(t[-1]))
    before = cycles[(t >= MARGIN_S) & (t < sub - MARGIN_S)]
    after = cycles[(t >= sub + MARGIN_S) & (t < end)]
    summary = json.loads(out)
    return {
        "command": "python -m bench.live_bench" + (f" --duration {duration_s:g}" if duration_s != 20.0 else ""),
        "duration_s": duration_s,
        "subscribed_at_s": sub,
        "no_client": span_figures(before),
        "client": span_figures(after),
        "received": dict(sorted(client.counts.items())),
        "received_bytes": client.bytes,
        "client_seconds": end - sub,
        "recorder": summary.get("recorder"),
        "warnings": [line for line in err.splitlines() if line.startswith("warning:")],
    }


def table(r: dict) -> str:
    rows = [
        "| span | cycles | latency p50 | latency p99 | latency max | compute p50 | compute p99 | late cycles |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, key in (("no client", "no_client"), ("client subscribed to every topic", "client")):
        f = r[key]
        rows.append(
            f"| {name} | {f['cycles']} | {f['latency_p50_us']:.1f} | {f['latency_p99_us']:.1f} | "
            f"{f['latency_max_us']:.1f} | {f['compute_p50_us']:.1f} | {f['compute_p99_us']:.1f} | {f['late_cycles']} |"
        )
    rate = sum(r["received"].values()) / r["client_seconds"] if r["client_seconds"] > 0 else 0.0
    kib = r["received_bytes"] / 1024 / r["client_seconds"] if r["client_seconds"] > 0 else 0.0
    rows.append("")
    rows.append(
        f"The client subscribed at cycle time {r['subscribed_at_s']:.2f} s of a {r['duration_s']:g} s run and "
        f"received {sum(r['received'].values())} messages ({rate:.0f} per second, {kib:.0f} KiB/s); the recorder "
        f"logged {r['recorder']['records']} cycles and dropped {r['recorder']['dropped']}. Times in µs; "
        f"{MARGIN_S:g} s of cycle time left out at the start and on either side of the subscription."
    )
    return "\n".join(rows)


def write_docs(r: dict) -> None:
    text = DOC.read_text()
    if BEGIN not in text or END not in text:
        raise RuntimeError(f"{DOC} has no {BEGIN} … {END} block to rewrite")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    machine = f"{platform.machine()}, {os.cpu_count()} CPUs, Linux {platform.release()}"
    block = (
        f"{BEGIN}\nWritten by `{r['command']} --write-docs` on {time.strftime('%Y-%m-%d', time.gmtime())} "
        f"({machine}); one real-time run of the simulated rig at 1 kHz:\n\n{table(r)}\n{END}"
    )
    DOC.write_text(head + block + tail)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.live_bench", description=__doc__.split("\n\n")[0])
    quick = os.environ.get("SEPA_BENCH_QUICK") == "1"
    ap.add_argument("--duration", type=float, default=8.0 if quick else 20.0, help="run length, s (at most 30)")
    ap.add_argument("--write-docs", action="store_true", help="rewrite the measured block of docs/live.md")
    args = ap.parse_args(argv if argv is not None else sys.argv[1:])
    if not 4.0 <= args.duration <= 30.0:
        ap.error("--duration: 4 … 30 s")
    with tempfile.TemporaryDirectory(prefix="sepa-live-bench-") as tmp:
        r = measure(args.duration, Path(tmp))
    print("live telemetry: the loop without and with a connected client (one run, real time, 1 kHz)")
    print(table(r))
    for w in r["warnings"]:
        print(f"  ({w})")
    if args.write_docs:
        write_docs(r)
        print(f"wrote {DOC.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
