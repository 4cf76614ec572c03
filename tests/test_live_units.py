"""The pieces of the live view on their own: decimation, the arm's links, the [live] section, the flags."""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest

from sepa.cli import build_parser
from sepa.cli.run import LIVE_OVERRIDE, run_overrides
from sepa.config import load_config
from sepa.errors import UsageError
from sepa.live import LiveError, channels, check_port, live_section
from sepa.live.arm import cell_count, joints, link_segments, scene_update
from sepa.live.decimate import Decimator
from sepa.record_layout import CYCLE_DTYPE
from sepa.robots import ROBOT_KINDS, RobotParams, multicell


def records(n: int, rate_hz: float = 1000.0, start: int = 0) -> np.ndarray:
    """``n`` encoded cycle records at ``rate_hz``: cycle k at t = k/rate, q = (k, -k) mrad."""
    arr = np.zeros(n, dtype=CYCLE_DTYPE)
    arr["_cdr_header"] = b"\x00\x01\x00\x00"
    k = np.arange(start, start + n)
    arr["cycle"] = k
    arr["t_s"] = k / rate_hz
    arr["q_rad"] = np.stack([k * 1e-3, -k * 1e-3], axis=1)
    arr["error_rad"] = np.stack([np.full(n, 0.01), np.full(n, -0.02)], axis=1)
    arr["latency_s"] = 1e-5
    arr["compute_s"] = 2e-5
    return arr


# --- decimation ---------------------------------------------------------------------------------------------


def test_each_slot_gives_its_last_record_and_its_peaks():
    arr = records(100)
    arr["latency_s"][7] = 3e-3  # one late cycle inside slot 0
    arr["error_rad"][33] = (-0.5, 0.25)  # an error spike inside slot 1
    arr["missed_deadlines"][45] = 2
    arr["guard_mask"][61] = 1 << 3
    arr["saturation_mask"][62] = 0b100
    d = Decimator(50.0)
    slots = d.feed(arr.tobytes())
    assert [s.index for s in slots] == [0, 1, 2, 3]  # slot 4 (cycles 80…99) is still open
    assert [int(s.last["cycle"]) for s in slots] == [19, 39, 59, 79]
    assert [s.cycles for s in slots] == [20, 20, 20, 20]
    assert slots[0].latency_max_s == 3e-3 and slots[1].latency_max_s == 1e-5
    assert slots[1].error_abs_max_rad == (0.5, 0.25) and slots[0].error_abs_max_rad == (0.01, 0.02)
    assert slots[2].missed_deadlines == 2 and slots[1].missed_deadlines == 0
    assert slots[3].guard_mask == 8 and slots[3].saturation_mask == 4 and slots[2].guard_mask == 0
    assert slots[0].raw == arr[19].tobytes()
    (last,) = d.flush()
    assert int(last.last["cycle"]) == 99 and last.cycles == 20 and d.flush() == []


def test_batches_split_anywhere_give_the_same_slots():
    arr = records(457)
    arr["latency_s"][::37] = np.linspace(1e-4, 9e-4, len(arr[::37]))
    whole = Decimator(50.0)
    expected = whole.feed(arr.tobytes()) + whole.flush()
    cut = Decimator(50.0)
    got = []
    rng = np.random.default_rng(7)
    i = 0
    while i < len(arr):
        n = int(rng.integers(1, 60))
        got += cut.feed(arr[i : i + n].tobytes())
        i += n
    got += cut.flush()
    assert len(got) == len(expected) == 23
    for a, b in zip(got, expected):
        assert (a.index, a.cycles, a.raw, a.latency_max_s, a.error_abs_max_rad) == (
            b.index,
            b.cycles,
            b.raw,
            b.latency_max_s,
            b.error_abs_max_rad,
        )


def test_slot_boundaries_hold_despite_rounding_of_the_cycle_time():
    """t = k·0.001 s times 50 Hz falls a rounding error short of the integer for some k (0.58·50)."""
    slots = Decimator(50.0).feed(records(2000).tobytes())
    assert [int(s.last["cycle"]) for s in slots] == list(range(19, 1999, 20))


def test_a_rate_at_or_above_the_loop_rate_sends_every_cycle():
    slots = Decimator(1000.0).feed(records(10).tobytes())
    assert [int(s.last["cycle"]) for s in slots] == list(range(9))


def test_a_nan_does_not_hide_a_peak():
    arr = records(40)
    arr["latency_s"][3] = math.nan
    arr["latency_s"][4] = 5e-4
    arr["error_rad"][5] = (math.nan, 0.3)
    slot = Decimator(50.0).feed(arr.tobytes())[0]
    assert slot.latency_max_s == 5e-4 and slot.error_abs_max_rad == (0.01, 0.3)


def test_decimator_refuses_a_rate_that_is_not_positive():
    with pytest.raises(ValueError, match="rate_hz"):
        Decimator(0.0)


# --- the arm ------------------------------------------------------------------------------------------------


MODELS = [RobotParams(kind=k).build() for k in ROBOT_KINDS] + [multicell(cells=4, half_length_m=0.05)]


@pytest.mark.parametrize("model", MODELS, ids=[m.kind + str(cell_count(m)) for m in MODELS])
def test_links_are_rhombi_of_side_2L_ending_at_the_models_tip(model):
    q = (0.4, 2.1)
    segs = link_segments(model, q)
    n = cell_count(model)
    assert n == {"rig": 2, "multicell": round(model.reach_m / (2 * model.half_length_m))}.get(model.kind, 1)
    assert len(segs) == 4 * n
    for (x0, y0), (x1, y1) in segs:
        assert math.hypot(x1 - x0, y1 - y0) == pytest.approx(2 * model.half_length_m, rel=1e-12)
    np.testing.assert_allclose(segs[-1][1], model.tip_position(q), rtol=0, atol=1e-12)
    assert segs[0][0] == (0.0, 0.0)  # the input links pivot at the base
    # every link stays parallel to one of the two input links
    for (x0, y0), (x1, y1) in segs:
        angle = math.atan2(y1 - y0, x1 - x0)
        assert min(abs(math.remainder(angle - a, 2 * math.pi)) for a in q) < 1e-9
    pins = joints(model, q)
    assert pins[-1] == segs[-1][1] and len(pins) == len(set(pins)) == 3 * n + 1


def test_scene_update_draws_measured_and_reference_arms():
    model = MODELS[ROBOT_KINDS.index("rig")]
    scene = scene_update(model, (0.5, 2.0), (0.6, 2.1), 1_700_000_000_123_456_789, "tracking")
    arm, ref = scene["entities"]
    assert (arm["id"], ref["id"]) == ("arm", "reference")
    assert arm["timestamp"] == {"sec": 1_700_000_000, "nsec": 123_456_789}
    pts = ref["lines"][0]["points"]
    assert ref["lines"][0]["type"] == 2 and len(pts) == 2 * len(link_segments(model, (0.6, 2.1)))
    assert (pts[-1]["x"], pts[-1]["y"]) == link_segments(model, (0.6, 2.1))[-1][1]
    assert arm["texts"][0]["text"] == "tracking" and len(arm["spheres"]) == 7
    # the schema lists every key the message has
    props = channels.SCENE_SCHEMA["properties"]["entities"]["items"]["properties"]
    assert set(arm) == set(props) and set(arm["lines"][0]) == set(props["lines"]["items"]["properties"])


# --- messages and schemas -----------------------------------------------------------------------------------


def test_every_view_message_has_exactly_its_schemas_fields():
    arr = records(40)
    arr["state"] = 4
    arr["guard_mask"][25] = (1 << 0) | (1 << 11)
    arr["error_rad"][1] = (math.nan, 0.0)
    slot = Decimator(50.0).feed(arr.tobytes())[0]
    for topic, build in (
        (channels.JOINTS, channels.joints_message),
        (channels.DRIVE, channels.drive_message),
        (channels.STATE, channels.state_message),
        (channels.TIMING, channels.timing_message),
    ):
        schema = channels.JSON_SCHEMAS[topic]
        msg = build(slot)
        assert set(msg) == set(schema["properties"]) == set(schema["required"]), topic
        assert schema["additionalProperties"] is False
    d = Decimator(50.0)
    d.feed(arr.tobytes())
    state = channels.state_message(d.flush()[0])  # slot 1, cycles 20…39
    assert state["state"] == "faulted" and state["guards_tripped"] == ["singularity", "following_error"]
    # a non-finite value is sent as null, never as invalid JSON
    arr["q_rad"][19] = (math.inf, 1.0)
    text = channels.dumps(channels.joints_message(Decimator(50.0).feed(arr.tobytes())[0]))
    assert b'"q_rad":[null,1.0]' in text


# --- the [live] section and the flags -----------------------------------------------------------------------


def test_live_is_off_by_default_on_loopback_8765_at_50_hz():
    live = load_config(None, []).config.live
    assert (live.enabled, live.host, live.port, live.rate_hz, live.allow_remote) == (
        False,
        "127.0.0.1",
        8765,
        50.0,
        False,
    )


@pytest.mark.parametrize(
    "override, words",
    [
        ("live.host=0.0.0.0", ["live.host", "not a loopback address", "live.allow_remote = true"]),
        ("live.host=192.168.1.5", ["live.host", "allow_remote"]),
        ("live.host=example.com", ["live.host", "not an IP address"]),
        ("live.port=0", ["live.port"]),
        ("live.port=65536", ["live.port"]),
        ("live.rate_hz=0", ["live.rate_hz"]),
        ("live.rate_hz=5000", ["live.rate_hz"]),
        ("live.bogus=1", ["live.bogus"]),
    ],
)
def test_bad_live_values_are_refused_naming_the_key(override, words):
    with pytest.raises(UsageError) as exc:
        load_config(None, [override])
    for w in words:
        assert w in str(exc.value), str(exc.value)


def test_a_remote_host_is_allowed_only_explicitly():
    live = load_config(None, ["live.host=0.0.0.0", "live.allow_remote=true"]).config.live
    assert live.host == "0.0.0.0"
    assert load_config(None, ["live.host=::1"]).config.live.host == "::1"
    assert load_config(None, ["live.host=localhost"]).config.live.host == "localhost"


def test_live_flags_of_run_and_start_enable_the_section():
    parser = build_parser()
    args = parser.parse_args(["run", "--live", "--lockstep"])
    assert LIVE_OVERRIDE in run_overrides(args)
    assert load_config(None, run_overrides(args)).config.live.enabled
    assert LIVE_OVERRIDE not in run_overrides(parser.parse_args(["run"]))
    start = parser.parse_args(["start", "--live", "--foreground"])
    assert start.live and start.foreground


def test_the_writer_finds_live_only_when_enabled():
    cfg = load_config(None, []).config
    assert live_section({"metadata": {"sepa.config": {"json": cfg.model_dump_json()}}})[0] is None
    assert live_section({"metadata": {}})[0] is None  # a recorder used on its own
    on = load_config(None, [LIVE_OVERRIDE, "live.port=9999"]).config
    section, whole = live_section({"metadata": {"sepa.config": {"json": on.model_dump_json()}}})
    assert section["port"] == 9999 and whole["robot"]["kind"] == "rig"


def test_check_port_names_the_key_when_the_port_is_taken():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        with pytest.raises(LiveError, match=rf"live\.port {port} on live\.host 127\.0\.0\.1: .*in use"):
            check_port("127.0.0.1", port)
    check_port("127.0.0.1", port)  # free again


# --- the server object in this process ----------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def live_server(**live):
    from sepa.live.params import LiveParams
    from sepa.live.server import LiveServer

    params = LiveParams(enabled=True, port=free_port(), **live)
    server = LiveServer(params, RobotParams().build(), loop_rate_hz=1000.0, start_wall_ns=10**18)
    server.start()
    return server


def ring_with(arr: np.ndarray, capacity: int, first_seq: int):
    """A shared block laid out as the recorder's, records ``first_seq…`` placed at ``seq % capacity``."""
    from sepa.recorder import ring

    layout = ring.RingLayout(cycle_capacity=capacity, record_size=CYCLE_DTYPE.itemsize, msg_slots=4, msg_slot_bytes=64)
    mm = bytearray(layout.total_bytes)
    for i, rec in enumerate(arr):
        off = layout.cycle_base + ((first_seq + i) % capacity) * layout.record_size
        mm[off : off + layout.record_size] = rec.tobytes()
    return mm, layout


def test_records_across_the_end_of_the_ring_are_read_in_order():
    server = live_server(rate_hz=500.0)  # a slot every 2 cycles
    try:
        arr = records(7)
        mm, layout = ring_with(arr, capacity=8, first_seq=13)  # slots 5, 6, 7 then 0, 1, 2, 3
        server.publish_ring(bytes(mm), layout, 13, 7)
        assert not server.failed, server.errors
        assert server.cycles_seen == 7 and server.slots_published == 3 and server.last_cycle == 5
        (open_slot,) = server.decimator.flush()
        assert int(open_slot.last["cycle"]) == 6
    finally:
        assert server.close() == []


def test_a_failing_live_view_is_switched_off_and_reported_not_raised():
    from sepa.recorder import ring

    server = live_server()
    layout = ring.RingLayout(cycle_capacity=8, record_size=100, msg_slots=4, msg_slot_bytes=64)  # not a record's size
    mm = bytes(layout.total_bytes)
    server.publish_ring(mm, layout, 0, 3)  # the decoder fails
    assert server.failed and "live telemetry switched off" in server.errors[0], server.errors
    server.publish_ring(mm, layout, 0, 3)  # a no-op from now on
    server.publish_message(1, 0.0, b"{}")
    server.tick(1e9)
    assert len(server.errors) == 1
    assert server.close() == server.errors


def test_a_second_server_on_the_same_port_is_refused_naming_live_port():
    from sepa.live.params import LiveParams
    from sepa.live.server import LiveServer

    first = live_server()
    try:
        second = LiveServer(
            LiveParams(enabled=True, port=first.port), RobotParams().build(), loop_rate_hz=1e3, start_wall_ns=0
        )
        with pytest.raises(LiveError, match=rf"live\.port {first.port} on live\.host 127\.0\.0\.1: .*in use"):
            second.start()
    finally:
        first.close()


def test_the_server_speaks_foxglove_sdk_v1_and_refuses_the_older_subprotocol_alone():
    """What a client must offer: Foxglove's apps offer both; the SDK picks foxglove.sdk.v1."""
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    server = live_server()
    try:
        both = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
        with connect(server.url, subprotocols=both, proxy=None) as ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            assert '"op":"serverInfo"' in ws.recv(timeout=10)
        with pytest.raises(InvalidStatus, match="400"):
            connect(server.url, subprotocols=["foxglove.websocket.v1"], proxy=None).close()
    finally:
        server.close()


# --- what stays light ---------------------------------------------------------------------------------------


def imported(*args: str) -> set[str]:
    """Top-level names of every module ``python -X importtime ARGS`` imports."""
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-X", "importtime", *args], capture_output=True, text=True, timeout=120)
    names = set()
    for line in r.stderr.splitlines():
        if line.startswith("import time:") and not line.rstrip().endswith("package"):
            names.add(line.rsplit("|", 1)[1].strip().split(".")[0])
    return names


def test_the_writer_and_the_client_verbs_import_no_foxglove_and_no_numpy(tmp_path):
    writer = imported("-c", "import sepa.recorder.writer")
    assert "sepa" in writer and not writer & {"foxglove", "numpy", "pydantic"}
    for verb in (["status", "--json"], ["stop"], ["send", "arm"]):
        names = imported("-m", "sepa", *verb, "--socket", str(tmp_path / "none.sock"))
        assert "sepa" in names and "foxglove" not in names, verb
    assert "foxglove" in imported("-c", "import sepa.live.server")  # the probe sees it where it is
