"""Every JSON channel of a log carries a JSON Schema that types every field its messages carry.

A lockstep simulated run with a fault (state changes, a guard trip, motion, the start check, the
driver's statistics, status messages) is read with the mcap library; each message is validated
against the schema stored in the file for its channel, by a small validator of the JSON Schema
subset the schemas use (type, enum, const, properties, required, additionalProperties, items,
allOf with if/then). A field that no schema types fails the test, so a new field must be typed
in sepa/recorder/channels.py first.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from _loop_helpers import run_loop
from mcap.reader import make_reader

from sepa.recorder.channels import (
    EVENT_COMMON_FIELDS,
    EVENT_JSON_SCHEMA,
    EVENT_KIND_FIELDS,
    EVENT_TOPIC,
    STATUS_JSON_SCHEMA,
    STATUS_TOPIC,
)

ROOT = Path(__file__).resolve().parents[1]

_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "null": lambda v: v is None,
}


def _type_ok(value, typ) -> bool:
    return any(_TYPES[t](value) for t in (typ if isinstance(typ, list) else [typ]))


def _matches(value, schema) -> bool:
    """Whether ``value`` satisfies ``schema`` (for if/then: no untyped-field bookkeeping)."""
    problems: list[str] = []
    validate(value, schema, "", problems, check_typed=False)
    return not problems


def validate(value, schema, path: str, problems: list[str], check_typed: bool = True) -> None:
    """Append to ``problems`` what is wrong with ``value`` under ``schema``; with ``check_typed``
    also every object field that no applicable ``properties`` or typed ``additionalProperties``
    declares ("untyped")."""
    if schema is True or schema == {}:
        return
    typ = schema.get("type")
    if typ is not None and not _type_ok(value, typ):
        problems.append(f"{path or '/'}: {value!r} is not of type {typ}")
        return
    if "enum" in schema and value not in schema["enum"]:
        problems.append(f"{path}: {value!r} is not one of {schema['enum']}")
    if "const" in schema and value != schema["const"]:
        problems.append(f"{path}: {value!r} is not {schema['const']!r}")
    if isinstance(value, list) and "items" in schema:
        for i, v in enumerate(value):
            validate(v, schema["items"], f"{path}[{i}]", problems, check_typed)
    if not isinstance(value, dict):
        return
    for name in schema.get("required", []):
        if name not in value:
            problems.append(f"{path}/{name}: required, missing")
    props = schema.get("properties", {})
    addl = schema.get("additionalProperties", True)
    # if/then branches that apply (the event kinds): they name the fields that kind carries
    branches = [sub["then"] for sub in schema.get("allOf", []) if "if" in sub and _matches(value, sub["if"])]
    branch_names = {n for sub in schema.get("allOf", []) if "then" in sub for n in sub["then"].get("properties", {})}
    common = set(props) - branch_names
    for name, v in value.items():
        where = f"{path}/{name}"
        spec = props.get(name)
        if branches:  # a known kind: its own fields and the common ones
            declared = name in common or any(name in t.get("properties", {}) for t in branches)
            for then in branches:
                if not declared and isinstance(then.get("additionalProperties"), dict):
                    declared, spec = True, then["additionalProperties"]
        else:
            declared = name in props
        if not declared and isinstance(addl, dict):
            declared, spec = True, addl
        if spec is not None:
            validate(v, spec, where, problems, check_typed)
        if addl is False and name not in props:
            problems.append(f"{where}: not allowed")
        elif check_typed and not declared:
            problems.append(f"{where}: untyped (no schema declares it)")


@pytest.fixture(scope="module")
def faulted_run(tmp_path_factory):
    """A lockstep simulated run of 2.5 s with a read timeout at 1.2 s: the driver guard trips."""
    tmp = tmp_path_factory.mktemp("schemas")
    run = run_loop(tmp, overrides=['sim.faults=[{kind="read_timeout", t_start_s=1.2}]'], duration_s=2.5)
    return run.result.parts


def _json_messages(parts):
    out = []
    for path in parts:
        with open(path, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
                if channel.message_encoding == "json":
                    assert schema is not None and schema.encoding == "jsonschema", channel.topic
                    out.append((channel.topic, json.loads(schema.data), json.loads(message.data)))
    return out


def test_every_message_of_a_real_log_is_typed_by_its_channels_schema(faulted_run):
    msgs = _json_messages(faulted_run)
    topics = {t for t, _, _ in msgs}
    assert topics == {EVENT_TOPIC, STATUS_TOPIC}
    kinds = {m["kind"] for t, _, m in msgs if t == EVENT_TOPIC}
    # the run has events of many kinds, status messages with the driver's statistics
    assert {"state", "trip", "motion", "start_check", "driver_stats"} <= kinds, kinds
    assert sum(t == STATUS_TOPIC for t, _, _ in msgs) >= 2
    problems: list[str] = []
    for topic, schema, msg in msgs:
        found: list[str] = []
        validate(msg, schema, "", found)
        problems += [f"{topic} {msg.get('kind', '')}: {p}" for p in found]
    assert problems == []


def test_every_message_of_a_service_run_is_typed(tmp_path):
    """The service's events: commands with their sender (accepted and refused), a controller
    switch, motions of the goto and track phases, the arm."""
    from test_service_task import Harness

    h = Harness(tmp_path)
    h.run(
        [
            (0.1, h.op("arm")),
            (0.2, h.track()),
            (0.6, h.switch("pid")),
            (0.8, h.op("no_such_op")),
            (1.0, h.op("hold")),
        ],
        end_t_s=1.4,
    )
    msgs = _json_messages([tmp_path / "service.mcap"])
    kinds = {m["kind"] for t, _, m in msgs if t == EVENT_TOPIC}
    assert {"command", "controller", "motion", "state"} <= kinds, kinds
    commands = [m for t, _, m in msgs if t == EVENT_TOPIC and m["kind"] == "command"]
    assert {c["result"] for c in commands} == {"accepted", "refused"}
    problems: list[str] = []
    for topic, schema, msg in msgs:
        found: list[str] = []
        validate(msg, schema, "", found)
        problems += [f"{topic} {msg.get('kind', '')}: {p}" for p in found]
    assert problems == []


def test_the_validator_fails_on_untyped_and_mistyped_fields():
    ev = json.loads(EVENT_JSON_SCHEMA)
    st = json.loads(STATUS_JSON_SCHEMA)

    def problems(msg, schema):
        out: list[str] = []
        validate(msg, schema, "", out)
        return out

    assert problems({"t_s": 1.0, "kind": "trip", "guard": "driver", "reason": "timeout"}, ev) == []
    assert problems({"t_s": 1.0, "kind": "trip", "guard": "driver", "new_field": 3}, ev) == [
        "/new_field: untyped (no schema declares it)"
    ]
    # a field typed for another kind is not this kind's
    assert problems({"t_s": 1.0, "kind": "trip", "guard": "driver", "policy": "hold"}, ev) == [
        "/policy: untyped (no schema declares it)"
    ]
    assert problems({"t_s": "late", "kind": "state"}, ev) == ["/t_s: 'late' is not of type number"]
    assert problems({"kind": "state"}, ev) == ["/t_s: required, missing"]
    assert problems({"t_s": 0.0, "kind": "motion", "phase": "dance"}, ev) == [
        "/phase: 'dance' is not one of ['goto', 'approach', 'reference']"
    ]
    # open-ended figures of a driver are typed as scalars
    assert problems({"t_s": 0.0, "kind": "link_check", "backend": "ad512", "round_trip_p50_s": 0.001}, ev) == []
    assert problems({"t_s": 0.0, "kind": "link_check", "figures": {"a": 1}}, ev) == [
        "/figures: {'a': 1} is not of type ['number', 'string', 'boolean', 'null']"
    ]
    assert problems({"t_s": 0.0, "driver": {"backend": "sim", "seed": 3}, "trips": []}, st) == []
    assert problems({"t_s": 0.0, "trips": [{"t_s": 0.1, "guard": "g", "reason": "r", "x": 1}]}, st) == [
        "/trips[0]/x: untyped (no schema declares it)"
    ]
    assert problems({"t_s": 0.0, "mood": "fine"}, st) == ["/mood: untyped (no schema declares it)"]
    # a newer sepa's event kind still validates on the common fields (forward compatibility)
    assert problems({"t_s": 0.0, "kind": "future.kind", "reason": "x"}, ev) == []


def test_every_kinds_fields_are_typed_once_at_the_top_level_for_foxglove():
    ev = json.loads(EVENT_JSON_SCHEMA)
    top = ev["properties"]
    for kind, fields in EVENT_KIND_FIELDS.items():
        for name, spec in fields.items():
            if name == "*":
                continue
            assert top[name]["type"] == spec["type"], (kind, name)
    assert set(top) == set(EVENT_COMMON_FIELDS) | {n for f in EVENT_KIND_FIELDS.values() for n in f if n != "*"}
    kinds = [sub["if"]["properties"]["kind"]["const"] for sub in ev["allOf"]]
    assert kinds == list(EVENT_KIND_FIELDS)


def test_every_event_kind_written_by_the_code_has_a_schema_branch():
    import re

    pattern = re.compile(r"""(?:put_event\([^,]+,\s*|_own_event\(\s*)"([a-z_.]+)\"""")
    found = set()
    for path in list((ROOT / "daemon").rglob("*.py")) + list((ROOT / "drivers").rglob("*.py")):
        found |= set(pattern.findall(path.read_text()))
    assert found, "no put_event calls found"
    assert found <= set(EVENT_KIND_FIELDS), found - set(EVENT_KIND_FIELDS)


def test_the_foxglove_layout_names_only_typed_fields():
    layout = (ROOT / "foxglove" / "sepa-layout.json").read_text()
    from sepa.record_layout import CYCLE_FIELDS

    schemas = {EVENT_TOPIC: json.loads(EVENT_JSON_SCHEMA), STATUS_TOPIC: json.loads(STATUS_JSON_SCHEMA)}
    cycle_fields = {name for name, _, _, _ in CYCLE_FIELDS}
    import re

    for topic, field in re.findall(r'"(/sepa/[a-z]+)\.([A-Za-z_]+)', layout):
        if topic == "/sepa/cycle":
            assert field in cycle_fields, field
        else:
            assert field in schemas[topic]["properties"], (topic, field)
