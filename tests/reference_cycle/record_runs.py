"""One side of the equivalence runs: ``python record_runs.py CASES.json OUT.pkl``.

Each case is {"name", "config" (path or null), "overrides" [...], "duration_s"}; it is run in
lockstep through ``sepa.run.Runtime`` with its own RunTask (approach included), the recorder
tapped: every cycle's values (the list the loop passes to ``put_cycle``) and every event are
kept. Writes {name: {"values": float64 array (cycles × values), "events": [(t_s, kind, fields)]}}.
"""

from __future__ import annotations

import json
import os
import pickle
import sys
import tempfile
from pathlib import Path

import numpy as np


class Tap:
    """Forwards everything to the real recorder and keeps copies of cycles and events."""

    def __init__(self, inner):
        self._inner = inner
        self.values: list[list[float]] = []
        self.events: list[tuple] = []

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def put_cycle(self, values) -> None:
        self.values.append([float(v) for v in values])
        self._inner.put_cycle(values)

    def put_event(self, t_s, kind, **fields) -> None:
        self.events.append((float(t_s), kind, {k: repr(v) for k, v in fields.items()}))
        self._inner.put_event(t_s, kind, **fields)


def main() -> None:
    import sepa
    from sepa.config import load_config
    from sepa.run import Runtime

    expect = os.environ.get("SEPA_EXPECT_OVERLAY")
    if expect and not Path(sepa.__file__).resolve().is_relative_to(Path(expect).resolve()):
        raise SystemExit(f"sepa imported from {sepa.__file__}, not from the overlay {expect}")
    cases = json.loads(Path(sys.argv[1]).read_text())
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:
            loaded = load_config(case["config"], ["sim.time_base=lockstep", *case["overrides"]])
            rt = Runtime(loaded, log_path=Path(tmp) / f"{case['name']}.mcap", duration_s=case["duration_s"])
            rt.start()
            tap = Tap(rt.loop.p.recorder)
            rt.loop.p.recorder = tap
            task = rt.task()
            try:
                rt.loop.run(task)
            finally:
                rt.loop.p.recorder = tap._inner
                rt.finish()
            out[case["name"]] = {"values": np.array(tap.values, dtype=float), "events": tap.events}
    Path(sys.argv[2]).write_bytes(pickle.dumps(out))


if __name__ == "__main__":
    main()
