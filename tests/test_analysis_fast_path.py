"""The fast path of `sepa analyze --json`: what it imports, and that every shortcut gives exactly
the figures of the plain path.

* the process imports neither matplotlib nor pydantic nor the configuration model nor other verbs'
  modules (checked with ``python -X importtime`` on the real entry point);
* chunks decompressed ahead by threads read exactly as the walk's own decoding, damaged or not;
* ``read_log(columns=...)`` columns are the cycle array's fields, also after chunks were
  reordered or repeated;
* ``analyze`` over the reader's columns, over columns copied from the array, and with a validated
  configuration all give the same result.

No timing is asserted (bench/analysis_bench.py measures it).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from sepa.analysis import metrics
from sepa.analysis.synth import blank_cycles, write_log
from sepa.config import load_config, resolved_json
from sepa.recorder import reader as reader_mod
from sepa.recorder.reader import read_log
from sepa.states import STATE_CODES


def _cycles(n: int = 40_000, seed: int = 3) -> np.ndarray:
    """Plausible cycles: a tracked sine with noise, set-point steps, saturation, late cycles, a trip."""
    rng = np.random.default_rng(seed)
    c = blank_cycles(n)
    t = c["t_s"]
    ref = np.stack([0.8 + 0.3 * np.sin(t), 2.2 - 0.3 * np.sin(t)], axis=1)
    hold = t > 0.7 * t[-1]
    k = int(np.argmax(hold))
    ref[hold] = ref[k] + 0.2 * (np.floor((t[hold] - t[k]) / 3.0) % 2)[:, None]
    c["q_ref_rad"] = ref
    c["qd_ref_rad_s"][~hold] = np.stack([0.3 * np.cos(t), -0.3 * np.cos(t)], axis=1)[~hold]
    err = 0.002 * rng.standard_normal((n, 2))
    c["q_raw_rad"] = ref - err
    c["error_rad"] = err
    c["error_rate_rad_s"] = 0.01 * rng.standard_normal((n, 2))
    c["tau_ctrl_nm"] = 0.2 * rng.standard_normal((n, 2))
    c["tau_motor_nm"][:, :2] = c["tau_ctrl_nm"]
    c["command_v"][:, :2] = c["tau_ctrl_nm"] / 0.276
    sat = rng.random(n) < 0.01
    c["saturation_mask"][sat] = 1
    c["period_s"][1:] = 1e-3 + 1e-6 * rng.standard_normal(n - 1)
    c["latency_s"] = 1e-5 * rng.random(n)
    c["compute_s"] = 6e-5 + 2e-5 * rng.random(n)
    c["driver_s"] = 3e-5 * rng.random(n)
    c["missed_deadlines"][rng.choice(n, 7, replace=False)] = 1
    c["guard_mask"][n - 500 :] = 1
    c["state"][n - 500 :] = STATE_CODES["faulted"]
    c["drive_enable"][n - 500 :] = 0
    return c


@pytest.fixture(scope="module")
def log_path(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fast")
    config = resolved_json(load_config(None, ["sim.time_base=lockstep"]).config)
    return write_log(
        d / "run.mcap",
        _cycles(),
        events=[
            {"t_s": 0.0, "kind": "state", "from": "starting", "to": "tracking", "reason": "task"},
            {"t_s": 39.5, "kind": "trip", "guard": "driver", "reason": "timeout"},
            {"t_s": 39.5, "kind": "state", "from": "tracking", "to": "faulted", "reason": "driver"},
        ],
        config_json=config,
        chunk_records=1000,
    )


def _imports(*args: str) -> set[str]:
    r = subprocess.run([sys.executable, "-X", "importtime", "-m", "sepa", *args], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    return {line.rsplit("|", 1)[1].strip() for line in r.stderr.splitlines() if line.startswith("import time:")}


def test_analyze_json_imports_only_what_it_needs(tmp_path):
    # a run without a trip (a trip's guard names come from sepa.guards, which imports pydantic)
    c = _cycles(5000)
    c["guard_mask"] = 0
    config = resolved_json(load_config(None, ["sim.time_base=lockstep"]).config)
    path = write_log(tmp_path / "clean.mcap", c, config_json=config)
    mods = _imports("analyze", str(path), "--json")
    assert "sepa.analysis.metrics" in mods and "sepa.recorder.reader" in mods  # the probe sees the work
    tops = {m.split(".")[0] for m in mods}
    assert not tops & {"matplotlib", "pydantic", "pydantic_core", "scipy"}, tops & {"matplotlib", "pydantic"}
    heavy = {"sepa.config", "sepa.guards", "sepa.loop", "sepa.analysis.plots", "sepa.analysis.report"}
    assert not mods & heavy, mods & heavy
    other_verbs = {m for m in mods if m.startswith("sepa.cli.") and m not in ("sepa.cli.analyze", "sepa.cli._logs")}
    assert all(m in ("sepa.cli._args", "sepa.cli._service", "sepa.cli.__main__") for m in other_verbs), other_verbs


def _damaged_copy(path: Path, dst: Path) -> Path:
    """A copy with one chunk's compressed bytes flipped and the file cut inside a later chunk."""
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    a = chunks[5]
    data[a.chunk_start_offset + a.chunk_length // 2] ^= 0x5A
    cut = chunks[-4].chunk_start_offset + chunks[-4].chunk_length // 3
    dst.write_bytes(bytes(data[:cut]))
    return dst


def _same_log(a, b) -> None:
    assert a.cycles.tobytes() == b.cycles.tobytes()
    assert a.events == b.events and a.status == b.status
    assert a.warnings == b.warnings and a.damage == b.damage
    assert (a.truncated, a.bytes_lost, a.records_lost_to_damage) == (
        b.truncated,
        b.bytes_lost,
        b.records_lost_to_damage,
    )


def test_chunks_decoded_ahead_by_threads_read_exactly_as_the_walks_own(log_path, tmp_path, monkeypatch):
    damaged = _damaged_copy(log_path, tmp_path / "damaged.mcap")
    with_threads = [read_log(log_path), read_log(damaged)]
    assert with_threads[1].damage and with_threads[1].truncated  # the damage is seen either way
    monkeypatch.setattr(reader_mod._ChunkPrefetch, "start", classmethod(lambda cls, scan, fd: None))
    without = [read_log(log_path), read_log(damaged)]
    for a, b in zip(with_threads, without):
        _same_log(a, b)


def test_the_prefetch_is_used_on_an_intact_log(log_path, monkeypatch):
    taken = []
    orig = reader_mod._ChunkPrefetch.take

    def take(self, pos, length):
        fut = orig(self, pos, length)
        taken.append(fut is not None)
        return fut

    monkeypatch.setattr(reader_mod._ChunkPrefetch, "take", take)
    read_log(log_path)
    if (reader_mod.os.cpu_count() or 1) >= 2:
        assert len(taken) == 40 and all(taken)  # every chunk came from the threads


def _without_plans(monkeypatch) -> None:
    """The prefetch threads decompress only; the walk reads every chunk's records itself."""
    monkeypatch.setattr(reader_mod, "_plan_chunk", lambda *a, **k: None)


def test_chunk_plans_made_by_the_threads_replay_exactly_as_the_walks_own(log_path, tmp_path, monkeypatch):
    damaged = _damaged_copy(log_path, tmp_path / "damaged.mcap")
    kinds = ({}, {"columns": metrics.FIELDS}, {"columns": metrics.FIELDS, "records": False})
    planned = [read_log(p, **kw) for p in (log_path, damaged) for kw in kinds]
    _without_plans(monkeypatch)
    plain = [read_log(p, **kw) for p in (log_path, damaged) for kw in kinds]
    for a, b in zip(planned, plain):
        if isinstance(a.cycles, np.ndarray):
            _same_log(a, b)
        else:  # the columns-only read: each column the same
            assert a.cycles.fields == b.cycles.fields
            for f in a.cycles.fields:
                assert a.cycles[f].tobytes() == b.cycles[f].tobytes(), f
            assert (a.events, a.warnings, a.damage) == (b.events, b.warnings, b.damage)
        if a.columns is not None:
            assert {f: c.tobytes() for f, c in a.columns.items()} == {f: c.tobytes() for f, c in b.columns.items()}


def test_the_threads_plans_are_used_on_an_intact_log(log_path, monkeypatch):
    replayed = []
    orig = reader_mod.FileScan._replay

    def replay(self, data, info, plan):
        replayed.append(plan.cid)
        return orig(self, data, info, plan)

    monkeypatch.setattr(reader_mod.FileScan, "_replay", replay)
    log = read_log(log_path, columns=metrics.FIELDS, records=False)
    if (reader_mod.os.cpu_count() or 1) >= 2:
        # every chunk (this log's schema and channel records are outside them, before the first)
        assert len(replayed) == 40 and set(replayed) == {1}
    assert len(log.cycles) == 40_000


def test_a_plan_made_for_another_cycle_channel_is_not_used(log_path):
    with open(log_path, "rb") as f:
        chunk = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[3]
    scan = reader_mod.FileScan(log_path)
    body = log_path.read_bytes()[chunk.chunk_start_offset + 9 : chunk.chunk_start_offset + chunk.chunk_length]
    _, data = scan._decode_chunk(body, chunk.chunk_start_offset)
    mine = reader_mod._plan_chunk(data, 1, ("t_s",), False)
    other = reader_mod._plan_chunk(data, 7, ("t_s",), False)
    assert mine is not None and other is not None
    assert [len(op) for op in mine.ops] == [5] and all(len(op) == 4 for op in other.ops)  # one run / messages
    assert len(mine.ops[0][2]["t_s"]) == len(other.ops)  # every message of the chunk is a cycle record


def test_read_log_columns_are_the_cycle_fields(log_path, tmp_path):
    log = read_log(log_path, columns=metrics.FIELDS)
    assert set(log.columns) == set(metrics.FIELDS)
    for f in metrics.FIELDS:
        assert log.columns[f].flags.c_contiguous
        assert np.array_equal(log.columns[f], log.cycles[f]), f
    assert read_log(log_path).columns is None
    with pytest.raises(ValueError, match="'nope' is not a cycle field"):
        read_log(log_path, columns=("t_s", "nope"))


def test_columns_follow_the_cycles_when_chunks_were_swapped_or_repeated(log_path, tmp_path):
    data = log_path.read_bytes()
    with open(log_path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    a, b = chunks[3], chunks[4]
    span_a = data[a.chunk_start_offset : b.chunk_start_offset]
    span_b = data[b.chunk_start_offset : chunks[5].chunk_start_offset]
    swapped = data[: a.chunk_start_offset] + span_b + span_a + data[chunks[5].chunk_start_offset :]
    repeated = data[: b.chunk_start_offset] + span_a + data[b.chunk_start_offset :]
    for name, blob in (("swapped", swapped), ("repeated", repeated)):
        p = tmp_path / f"{name}.mcap"
        p.write_bytes(blob)
        log = read_log(p, columns=metrics.FIELDS)
        assert log.damaged, name
        assert np.array_equal(log.cycles["cycle"], np.arange(len(log.cycles))), name
        for f in metrics.FIELDS:
            assert np.array_equal(log.columns[f], log.cycles[f]), (name, f)


def test_analyze_gives_the_same_figures_from_every_path(log_path):
    plain = read_log(log_path)
    fast = read_log(log_path, columns=metrics.FIELDS)
    config = load_config(None, ["sim.time_base=lockstep"]).config
    whole = None
    for window in ((None, None), (3.0, 31.5)):
        a = metrics.analyze(plain, *window, progress=False)
        whole = whole or a
        b = metrics.analyze(fast, *window, progress=False)
        c = metrics.analyze(plain, *window, config=config, progress=False)
        assert json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)
        assert json.dumps(a, sort_keys=True, default=str) == json.dumps(c, sort_keys=True, default=str)
    assert whole["controller"] == config.controller.name and len(whole["outputs"]) == len(config.output.channels)
    assert whole["steps"] and whole["guards"]["tripped_at_end"] == metrics.guard_names(1) != []


def test_loop_figures_are_the_run_summarys(log_path):
    from sepa import summary

    cyc = read_log(log_path).cycles
    m = metrics.loop_metrics(metrics.columns(cyc))
    for key, value in summary.loop_timing(cyc).items():
        assert m[key] == value, key


def test_the_run_summary_from_its_fields_alone_is_the_full_records_summary(log_path):
    from sepa import summary

    full = read_log(log_path)
    cols = read_log(log_path, columns=summary.SUMMARY_FIELDS, records=False)
    steps = metrics.detect_steps(full.cycles)
    assert steps
    args = ([str(log_path)], 1000.0, [(s["t_s"], s["target"]) for s in steps], steps[0]["before"], 3)
    a, b = summary.summarize(full, *args), summary.summarize(cols, *args)
    assert a["steps"] and a["untracked"] and a["loop"]["late_cycles"]
    assert json.dumps(a, default=str) == json.dumps(b, default=str)


@pytest.mark.parametrize("p", [0.0, 0.002, 0.5, 0.999, 1.0])
def test_longest_saturation_is_the_plain_formulas(p):
    rng = np.random.default_rng(11)
    for n in (1, 2, 3, 5000):
        flag = rng.random(n) < p
        hold = 1e-3 + 1e-4 * rng.random(n)
        if not flag.any():
            plain = 0.0
        else:  # the straightforward way: edges of the padded flag, a running sum with a 0 first
            d = np.diff(np.r_[False, flag, False].astype(np.int8))
            csum = np.r_[0.0, np.cumsum(hold)]
            plain = float(np.max(csum[np.nonzero(d == -1)[0]] - csum[np.nonzero(d == 1)[0]]))
        assert metrics._longest_run_s(flag, metrics._elapsed(hold)) == plain


def test_steps_are_found_as_the_plain_formula_finds_them():
    rng = np.random.default_rng(12)
    c = blank_cycles(20_000)
    c["q_ref_rad"] = np.repeat(rng.random((200, 2)), 100, axis=0)  # a new set point every 100 cycles
    c["q_ref_rad"][rng.random(20_000) < 0.01, 1] += 1e-13  # changes below STEP_MIN_RAD
    c["qd_ref_rad_s"][rng.random(20_000) < 0.05] = 0.3  # moving now and then: not a step there
    q, qd = c["q_ref_rad"], c["qd_ref_rad_s"]
    jump = np.any(np.abs(q[1:] - q[:-1]) > metrics.STEP_MIN_RAD, axis=1)
    still = np.all(qd[1:] == 0.0, axis=1) & np.all(qd[:-1] == 0.0, axis=1)
    plain = np.nonzero(jump & still)[0] + 1
    found = [s["index"] for s in metrics.detect_steps(c)]
    assert found == plain.tolist() and 100 < len(found) < 199


@pytest.mark.parametrize("half", [0, 1, 2, 5, 50])
def test_the_phase_planes_centred_mean_is_the_plain_formulas(half):
    from sepa.analysis import plots

    rng = np.random.default_rng(13)
    for n in (0, 1, 2, 3, 4, 7, 11, 12, 101, 10_001):
        x = rng.standard_normal(n)
        if half < 1 or n < 3:
            plain = np.asarray(x, float)
        else:  # every window by index arrays, narrower at the ends
            cs = np.r_[0.0, np.cumsum(x, dtype=float)]
            i = np.arange(n)
            lo, hi = np.maximum(i - half, 0), np.minimum(i + half + 1, n)
            plain = (cs[hi] - cs[lo]) / (hi - lo)
        assert plots.centred_mean(x, half).tobytes() == plain.tobytes(), n
