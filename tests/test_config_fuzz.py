"""What `check-config` accepts, `sepa run` starts (issue 9, point 8): generated configurations.

Each example takes a shipped configuration, picks one to three of its numeric keys (from the
resolved configuration, so keys left at their defaults count too) and sets them, with ``--set`` as
a user would, to an extreme or mutated value: ±inf, nan, ±1e308, the smallest subnormal, zero,
negated, scaled by 1e±3 or 1e6, the 64-bit integer limits, or an arbitrary float. Then either

- ``load_config`` (what `sepa check-config` runs) refuses with a UsageError naming one of the
  mutated keys, or
- a lockstep ``run_task`` of a few cycles starts and ends without an uncaught exception (its
  own named refusal "trajectory refused before motion" counts as a clean end: it depends on the
  run's duration, so check-config cannot decide it).

Hypothesis is derandomized with a fixed number of examples, so the test is deterministic. Every
run is lockstep on the simulated backend (``daq.backend=sim``) with its log in the test's tmp dir.
"""

from __future__ import annotations

import itertools
import math
import os
from pathlib import Path

import pytest
from _loop_helpers import ALL_CONFIGS
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sepa.config import load_config
from sepa.errors import SepaError, UsageError
from sepa.run import run_task

#: Keys excluded from mutation because check-config still accepts values of them that defeat their
#: meaning (each with the reason). Empty: every key is mutated.
EXPECTED_LEAD_REFUSALS: dict[str, str] = {}
#: Keys whose refusal depends on the machine, not the file: `sepa run` refuses them at start, by key.
ENVIRONMENT_REFUSALS = {
    "recorder.min_free_bytes": "disk full",  # more free space than the disk has: logging refuses to start
}
#: Sections the run never reads (the daemon's, the other backends'): not mutated here.
NOT_RUN_SECTIONS = ("service.", "daq.ad512.", "daq.canbridge.")
#: Base overrides of every example: lockstep on the simulator, as short a run as possible.
LOCKSTEP = ["sim.time_base=lockstep", "daq.backend=sim"]
RUN_S = 0.01
#: Examples per run: 80 by default (about 15 of them reach `sepa run`); more for a longer search, e.g.
#: ``SEPA_CONFIG_FUZZ_EXAMPLES=1000 pytest tests/test_config_fuzz.py`` (still derandomized).
EXAMPLES = int(os.environ.get("SEPA_CONFIG_FUZZ_EXAMPLES", "80"))
_RUN_NUMBER = itertools.count()
RAN: list[str] = []  # bases of the examples that ran (the property test appends)

INT64_MAX = (1 << 63) - 1
EXTREME_FLOATS = [math.inf, -math.inf, math.nan, 1e308, -1e308, 5e-324, 0.0, -1.0, 1e12, 1e-12]


def _numeric_leaves(node, prefix: str = "") -> dict[str, object]:
    """Dotted key -> value for every number or list of numbers in a resolved configuration; an
    array of tables (output.channels, sim.faults) contributes ``section.key.INDEX.field`` keys."""
    out: dict[str, object] = {}
    if isinstance(node, dict):
        for k, v in node.items():
            out.update(_numeric_leaves(v, f"{prefix}.{k}" if prefix else k))
    elif isinstance(node, bool) or node is None or isinstance(node, str):
        pass
    elif isinstance(node, (int, float)):
        out[prefix] = node
    elif (
        isinstance(node, (list, tuple))
        and node
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in node)
    ):
        out[prefix] = list(node)
    elif isinstance(node, (list, tuple)) and node and all(isinstance(x, dict) for x in node):
        for i, item in enumerate(node):
            out.update(_numeric_leaves(item, f"{prefix}.{i}"))
    return out


#: The configurations mutated: every shipped file, and the default with scheduled faults (no
#: shipped file has any) so the fault parameters are mutated too. name -> (file, its base overrides)
BASES: dict[str, tuple[Path, list[str]]] = {p.stem: (p, []) for p in ALL_CONFIGS}
BASES["default+faults"] = (
    next(p for p in ALL_CONFIGS if p.stem == "default"),
    [
        'sim.faults=[{kind = "noise_burst", rms_v = 0.05, t_start_s = 0.0}, '
        '{kind = "disturbance", torque_nm = [0.1, -0.1], t_start_s = 0.002, t_end_s = 0.008}, '
        '{kind = "payload", payload_kg = 0.2, t_start_s = 0.005}]'
    ],
)


def _resolved(name: str) -> dict:
    path, extra = BASES[name]
    return load_config(path, [*LOCKSTEP, *extra]).config.model_dump(mode="json")


RESOLVED = {name: _resolved(name) for name in BASES}
LEAVES = {
    name: sorted(
        (k, v)
        for k, v in _numeric_leaves(data).items()
        if k not in EXPECTED_LEAD_REFUSALS and not k.startswith(NOT_RUN_SECTIONS)
    )
    for name, data in RESOLVED.items()
}


def _toml(value) -> str:
    """A TOML literal for a number, string, list or inline table (inf/nan spelled as TOML does)."""
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items() if v is not None) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    return str(int(value))


def as_override(name: str, key: str, value) -> str:
    """``--set`` for ``key = value``; a field of an array of tables sets the whole array, changed."""
    parts = key.split(".")
    index = next((i for i, part in enumerate(parts) if part.isdigit()), None)
    if index is None:
        return f"{key}={_toml(value)}"
    node = RESOLVED[name]
    for part in parts[:index]:
        node = node[part]
    array = [dict(item) for item in node]
    item = array[int(parts[index])]
    for part in parts[index + 1 : -1]:
        item[part] = dict(item[part])
        item = item[part]
    item[parts[-1]] = value
    return f"{'.'.join(parts[:index])}={_toml(array)}"


@st.composite
def _mutated_scalar(draw, original):
    if isinstance(original, int) and not isinstance(original, bool):
        return draw(st.sampled_from([0, -1, 1, INT64_MAX, -INT64_MAX - 1, 1 << 31, original * 1000, -original]))
    choice = draw(st.sampled_from(["extreme", "scale", "scale", "any"]))  # scaled values reach the run more often
    if choice == "extreme":
        return draw(st.sampled_from(EXTREME_FLOATS))
    if choice == "scale":
        return float(original) * draw(st.sampled_from([0.0, -1.0, 1e-3, 1e3, 1e6, 0.5, 1.5, 2.0]))
    return draw(st.floats(allow_nan=True, allow_infinity=True, width=64))


@st.composite
def _mutation(draw, leaves):
    key, original = draw(st.sampled_from(leaves))
    if isinstance(original, list):
        index = draw(st.integers(0, len(original) - 1))
        value = list(original)
        value[index] = draw(_mutated_scalar(original[index]))
    else:
        value = draw(_mutated_scalar(original))
    return key, value


@st.composite
def generated_configs(draw):
    name = draw(st.sampled_from(sorted(LEAVES)))
    # unique by array too: two --set of one array of tables would keep only the last change
    mutations = draw(
        st.lists(
            _mutation(LEAVES[name]),
            min_size=1,
            max_size=3,
            unique_by=lambda m: m[0].split(".0.")[0].split(".1.")[0].split(".2.")[0],
        )
    )
    return name, mutations


def names_a_key(message: str, keys: list[str]) -> bool:
    """The refusal names a mutated key: in full, or as its section and its own name
    ("limits: qd_max_rad_s[0] must be > 0" for limits.qd_max_rad_s). A control law's checks of its
    gains together (sampled stability of kp = K·Λ, Routh–Hurwitz) name the law's section."""
    for key in keys:
        section, _, leaf = key.rpartition(".")
        if key.startswith("controller.") and section.count(".") == 1 and f"{section}:" in message:
            return True
        array = [p for p in section.split(".") if not p.isdigit()]  # output.channels.1 -> output.channels
        in_array = section != ".".join(array) and (".".join(array) in message or f"{array[-1]}[" in message)
        if key in message or (section in message and leaf in message) or (in_array and leaf in message):
            return True
    return False


@settings(
    max_examples=EXAMPLES,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(example=generated_configs())
def test_what_check_config_accepts_sepa_run_starts(tmp_path, example):
    name, mutations = example
    keys = [k for k, _ in mutations]
    path, extra = BASES[name]
    overrides = [*LOCKSTEP, f"recorder.directory={tmp_path}", *extra] + [as_override(name, k, v) for k, v in mutations]
    try:
        loaded = load_config(path, overrides)
    except UsageError as exc:
        assert names_a_key(str(exc), keys), f"{name} {overrides}: refusal names none of {keys}: {exc}"
        return
    log = tmp_path / f"fuzz-{next(_RUN_NUMBER)}.mcap"  # hypothesis replays examples: a new name each run
    try:
        result = run_task(loaded, log_path=log, duration_s=RUN_S)
    except SepaError as exc:
        # refusals that depend on where the arm is, or on --duration, name what they refuse
        if str(exc).startswith(("trajectory refused before motion", "refused before motion")):
            return
        if any(k in ENVIRONMENT_REFUSALS and ENVIRONMENT_REFUSALS[k] in str(exc) and k in str(exc) for k in keys):
            return
        pytest.fail(f"{name} {overrides}: check-config accepted it but sepa run failed: {exc!r}")
    assert result.summary["cycles"] >= 1, f"{name} {overrides}: {result.summary}"
    RAN.append(name)


def test_the_generated_configs_reached_the_run():
    """Guards the generator itself: enough examples got past check-config to exercise `sepa run`.
    (Runs after the property test in file order; alone it checks nothing.)"""
    if RAN:
        assert len(RAN) >= EXAMPLES // 8, f"only {len(RAN)} of {EXAMPLES} generated configurations were run"
