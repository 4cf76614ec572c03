"""Live telemetry end to end: a real WebSocket client against the real foxglove-sdk server.

The server runs where it runs in production, in the recorder's writer process, fed by a real
lockstep run of the simulated rig (``sepa.run.Runtime``). The client (the ``websockets``
library) speaks the Foxglove WebSocket protocol: it reads ``serverInfo`` and ``advertise``,
subscribes, and decodes the binary message frames (opcode 1: subscription id u32, log time
u64, payload). What it decodes is compared with what the log recorded for the same cycle.

No wall-clock time is asserted; waits have generous timeouts and only bound a hang.
"""

from __future__ import annotations

import json
import re
import socket
import struct
import subprocess
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from _loop_helpers import REPO, sepa_command
from websockets.sync.client import connect

from sepa.config import load_config
from sepa.live import channels
from sepa.live.arm import link_segments
from sepa.record_layout import CYCLE_DTYPE, CYCLE_FIELDS, CYCLE_SCHEMA_NAME
from sepa.recorder import Recorder, RecorderError, read_log
from sepa.run import build_runtime

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
#: a bound on every wait for the server (a hang fails the test instead of blocking the suite)
WAIT_S = 30.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LiveClient:
    """A Foxglove WebSocket protocol client: what the Foxglove app does, minus the drawing."""

    def __init__(self, url: str, subprotocol: str = "foxglove.sdk.v1"):
        self._cm = connect(url, subprotocols=[subprotocol], proxy=None, open_timeout=WAIT_S, max_size=None)
        self.ws = self._cm.__enter__()
        self.subprotocol = self.ws.subprotocol
        self.server_info: dict = {}
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self.statuses: list[dict] = []
        self.messages: dict[str, list[tuple[int, bytes]]] = defaultdict(list)  # topic -> (log_time, payload)
        self._topic_of_sub: dict[int, str] = {}
        self._cond = threading.Condition()
        self.closed = False
        deadline = time.monotonic() + WAIT_S
        while not (self.server_info and self.channels):
            self._handle(self.ws.recv(timeout=max(0.1, deadline - time.monotonic())))
        self._thread = threading.Thread(target=self._reader, daemon=True)
        self._thread.start()

    def _handle(self, frame) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            op = msg.get("op")
            with self._cond:
                if op == "serverInfo":
                    self.server_info = msg
                elif op == "advertise":
                    for ch in msg["channels"]:
                        self.channels[ch["topic"]] = ch
                elif op == "status":
                    self.statuses.append(msg)
                self._cond.notify_all()
            return
        opcode = frame[0]
        if opcode == 1:  # message data
            sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
            with self._cond:
                self.messages[self._topic_of_sub[sub_id]].append((log_time, bytes(frame[13:])))
                self._cond.notify_all()

    def _reader(self) -> None:
        try:
            for frame in self.ws:
                self._handle(frame)
        except Exception:  # noqa: BLE001 - the server went away: the test reads what arrived
            pass
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def subscribe(self, topics) -> None:
        subs = []
        for i, topic in enumerate(topics, start=1):
            self._topic_of_sub[i] = topic
            subs.append({"id": i, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def wait_for(self, predicate, what: str) -> None:
        with self._cond:
            if not self._cond.wait_for(lambda: predicate() or self.closed, timeout=WAIT_S) or not predicate():
                raise AssertionError(f"live client: {what} did not happen (closed={self.closed})")

    def json_messages(self, topic: str) -> list[dict]:
        with self._cond:
            return [json.loads(p) for _, p in self.messages[topic]]

    def close(self) -> None:
        self._cm.__exit__(None, None, None)
        self._thread.join(timeout=WAIT_S)


def live_runtime(tmp_path: Path, port: int, *overrides: str, duration_s: float = 1.0):
    loaded = load_config(
        None,
        ["sim.time_base=lockstep", "live.enabled=true", f"live.port={port}", f"recorder.directory={tmp_path}"]
        + list(overrides),
    )
    return build_runtime(loaded, log_path=tmp_path / "live.mcap", duration_s=duration_s)


def subscribed_client(port: int, topics=None) -> LiveClient:
    """A client subscribed to ``topics`` (default: every advertised one), once the server has
    taken the subscription (it answers a new subscriber's /sepa/live/info at its next chores)."""
    client = LiveClient(f"ws://127.0.0.1:{port}")
    wanted = sorted(client.channels) if topics is None else [*topics, channels.INFO]
    client.subscribe(wanted)
    client.wait_for(lambda: client.messages[channels.INFO], "the first /sepa/live/info")
    return client


# --- the stream against the log ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def streamed_run(tmp_path_factory):
    """One lockstep run of 1 s at 1 kHz (50 slots at 50 Hz) watched by a subscribed client."""
    tmp_path = tmp_path_factory.mktemp("live")
    port = free_port()
    rt = live_runtime(tmp_path, port)
    rt.start()
    try:
        client = subscribed_client(port)
        rt.loop.run(rt.task())
        # every completed slot is sent while the run goes on (the last one, open at the end, by finish())
        complete = rt.loop.counters.cycles // 20
        client.wait_for(lambda: len(client.messages[channels.JOINTS]) >= complete, f"{complete} slots")
    finally:
        result = rt.finish()
    client.wait_for(lambda: client.closed, "the server's close at the end of the run")
    log = read_log(result.parts)
    return client, log, result, rt


def test_server_speaks_the_foxglove_protocol_read_only(streamed_run):
    client, *_ = streamed_run
    assert client.subprotocol == "foxglove.sdk.v1"
    assert client.server_info["name"] == "sepa"
    assert client.server_info["capabilities"] == []  # no clientPublish, services, parameters
    assert set(client.channels) == {channels.CYCLE, channels.EVENTS, channels.STATUS, *channels.LIVE_ONLY_TOPICS}
    for topic, schema in channels.JSON_SCHEMAS.items():
        ch = client.channels[topic]
        assert (ch["encoding"], ch["schemaEncoding"], ch["schemaName"]) == ("json", "jsonschema", schema["title"])
        assert json.loads(ch["schema"]) == schema
    cyc = client.channels[channels.CYCLE]
    assert (cyc["encoding"], cyc["schemaEncoding"], cyc["schemaName"]) == ("cdr", "ros2msg", CYCLE_SCHEMA_NAME)


def assert_slot_cycles(cycles: list[int], log) -> None:
    """1 kHz decimated to 50 Hz: each slot's last cycle, 19, 39, …, through the task's 1 s and the
    stop ramp after it. The slot still open at the end is sent as the server stops, and the SDK may
    close the connection before it goes out: it may be missing, nothing else may."""
    n = len(log.cycles)
    expected = list(range(19, n, 20)) + ([n - 1] if n % 20 else [])
    assert cycles in (expected, expected[:-1]), (cycles[-3:], expected[-3:])


def test_joint_angles_streamed_are_those_logged_at_the_same_cycle(streamed_run):
    client, log, result, _ = streamed_run
    assert result.errors == [] and result.dropped == 0
    rows = {int(r["cycle"]): r for r in log.cycles}
    joints = client.json_messages(channels.JOINTS)
    # 1 kHz decimated to 50 Hz: each slot's last cycle, 19, 39, …; the task's 1 s and the stop ramp after it
    assert len(log.cycles) > 1000
    assert_slot_cycles([m["cycle"] for m in joints], log)
    for m in joints:
        r = rows[m["cycle"]]
        assert m["t_s"] == float(r["t_s"])
        for key in ("q_rad", "q_raw_rad", "q_ref_rad", "qd_rad_s", "qd_ref_rad_s", "error_rad", "error_rate_rad_s"):
            assert m[key] == r[key].tolist(), key
        assert m["cycles"] == m["cycle"] % 20 + 1  # 20, or fewer in the last slot
        window = log.cycles[(log.cycles["cycle"] > m["cycle"] - m["cycles"]) & (log.cycles["cycle"] <= m["cycle"])]
        assert m["error_abs_max_rad"] == np.abs(window["error_rad"]).max(axis=0).tolist()
    # log times: the log's wall-clock start plus the cycle time
    start_ns = int(log.metadata["sepa"]["start_wall_time_ns"])
    times = [t for t, _ in client.messages[channels.JOINTS]]
    assert times == [start_ns + round(m["t_s"] * 1e9) for m in joints]


def test_cycle_topic_carries_the_logged_record_bytes(streamed_run):
    client, log, *_ = streamed_run
    recs = np.frombuffer(b"".join(p for _, p in client.messages[channels.CYCLE]), dtype=CYCLE_DTYPE)
    assert_slot_cycles(recs["cycle"].tolist(), log)
    logged = log.cycles[np.isin(log.cycles["cycle"], recs["cycle"])]
    for name in CYCLE_DTYPE.names[1:]:
        np.testing.assert_array_equal(recs[name], logged[name], err_msg=name)


def test_drive_state_and_timing_views_match_the_log(streamed_run):
    client, log, *_ = streamed_run
    rows = {int(r["cycle"]): r for r in log.cycles}
    for topic in (channels.DRIVE, channels.STATE, channels.TIMING):
        assert_slot_cycles([m["cycle"] for m in client.json_messages(topic)], log)
    for m in client.json_messages(channels.DRIVE):
        r = rows[m["cycle"]]
        for key in ("tau_ctrl_nm", "tau_motor_nm", "command_v", "card_units"):
            assert m[key] == r[key].tolist(), key
    states = client.json_messages(channels.STATE)
    assert {m["state"] for m in states} <= {"tracking", "completed", "stopping"}
    assert states[0]["state"] == "tracking" and states[0]["guards_tripped"] == [] and states[0]["drive_enable"] == 1
    for m in client.json_messages(channels.TIMING):
        r = rows[m["cycle"]]
        assert m["period_s"] == float(r["period_s"]) and m["compute_s"] == float(r["compute_s"])
        window = log.cycles[(log.cycles["cycle"] > m["cycle"] - m["cycles"]) & (log.cycles["cycle"] <= m["cycle"])]
        assert m["compute_max_s"] == float(window["compute_s"].max())
        assert m["missed_deadlines"] == int(window["missed_deadlines"].sum())


def test_arm_view_draws_the_links_at_the_logged_angles(streamed_run):
    client, log, _, rt = streamed_run
    start_ns = int(log.metadata["sepa"]["start_wall_time_ns"])
    by_time = {start_ns + round(float(r["t_s"]) * 1e9): r for r in log.cycles}
    scenes = [(t, json.loads(p)) for t, p in client.messages[channels.ARM]]
    assert_slot_cycles([int(by_time[t]["cycle"]) for t, _ in scenes], log)
    model = rt.cfg.robot.build()
    for t, scene in scenes:
        arm = {e["id"]: e for e in scene["entities"]}
        assert arm["arm"]["timestamp"] == {"sec": t // 10**9, "nsec": t % 10**9}
        q, q_ref = by_time[t]["q_rad"], by_time[t]["q_ref_rad"]
        for entity_id, angles in (("arm", q), ("reference", q_ref)):
            pts = arm[entity_id]["lines"][0]["points"]
            drawn = [((a["x"], a["y"]), (b["x"], b["y"])) for a, b in zip(pts[::2], pts[1::2])]
            assert drawn == link_segments(model, angles)
            np.testing.assert_allclose(drawn[-1][1], model.tip_position(angles), rtol=0, atol=1e-12)


def test_events_and_status_are_passed_through_as_logged(streamed_run):
    client, log, *_ = streamed_run
    streamed = client.json_messages(channels.EVENTS)
    assert len(streamed) >= 2  # the motion event at cycle 0, the state changes, the driver's statistics
    k = log.events.index(streamed[0])
    assert k >= 1 and log.events[0]["kind"] == "start_check"  # logged before the client subscribed
    assert streamed == log.events[k : k + len(streamed)]
    status = client.json_messages(channels.STATUS)
    k = log.status.index(status[0])
    assert status == log.status[k : k + len(status)]


def test_info_names_the_run_and_its_subscriber(streamed_run):
    client, log, *_ = streamed_run
    info = client.json_messages(channels.INFO)[0]
    assert info["run_id"] == log.metadata["sepa"]["run_id"]
    assert info["clients"] == 1 and info["rate_hz"] == 50.0 and info["loop_rate_hz"] == 1000.0


# --- read-only, and clients that misbehave -------------------------------------------------------------------


def test_clients_cannot_publish_and_a_vanished_or_stalled_client_changes_nothing(tmp_path):
    """A client that advertises and publishes (what a command would take), asks for parameters,
    assets and services, one that subscribes and never reads, one that vanishes: all refused or
    dropped by the server, and the run and its log are what they are without them."""
    port = free_port()
    rt = live_runtime(tmp_path, port, duration_s=0.5)
    rt.start()
    stalled = None
    try:
        good = subscribed_client(port)
        rogue = LiveClient(f"ws://127.0.0.1:{port}")
        command = {"id": 1, "topic": "/sepa/command", "encoding": "json", "schemaName": "cmd"}
        rogue.ws.send(json.dumps({"op": "advertise", "channels": [command]}))
        rogue.ws.send(struct.pack("<BI", 1, 1) + json.dumps({"op": "stop"}).encode())  # client message data
        rogue.ws.send(json.dumps({"op": "setParameters", "parameters": [{"name": "live.rate_hz", "value": 1}]}))
        rogue.ws.send(json.dumps({"op": "fetchAsset", "uri": "file:///etc/passwd", "requestId": 3}))
        rogue.ws.send(struct.pack("<BIII", 2, 1, 1, 4) + b"json{}")  # a service call: there is no service
        rogue.wait_for(lambda: len(rogue.statuses) >= 4, "four refusals")
        stalled = LiveClient(f"ws://127.0.0.1:{port}")
        stalled.subscribe(sorted(stalled.channels))
        stalled._cond.acquire()  # its reader blocks: its socket fills and the server must drop for it
        vanished = LiveClient(f"ws://127.0.0.1:{port}")
        vanished.subscribe(sorted(vanished.channels))
        vanished.ws.socket.close()  # gone without a close handshake
        rt.loop.run(rt.task())
        complete = rt.loop.counters.cycles // 20
        good.wait_for(lambda: len(good.messages[channels.JOINTS]) >= complete, f"{complete} slots")
    finally:
        result = rt.finish()
        if stalled is not None:
            stalled._cond.release()
    refusals = " | ".join(s["message"] for s in rogue.statuses)
    for what in ("clientPublish", "Unknown channel ID: 1", "parameters", "assets"):
        assert what in refusals, refusals
    assert all(s["level"] == 2 for s in rogue.statuses)  # errors
    log = read_log(result.parts)
    assert result.errors == [] and result.dropped == 0 and len(log.cycles) == rt.loop.counters.cycles
    states = [e["to"] for e in log.events if e["kind"] == "state"]
    assert states[-1] == "completed" and "stopped" not in states  # nobody stopped it
    assert not any("command" in e["kind"] for e in log.events)
    assert [m["cycle"] for m in good.json_messages(channels.JOINTS)][:complete] == list(range(19, 20 * complete, 20))


# --- refusals ---------------------------------------------------------------------------------------------


@pytest.fixture
def held_port():
    """A port some other program listens on."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    yield s.getsockname()[1]
    s.close()


def test_sepa_run_live_on_a_taken_port_is_refused_naming_live_port(tmp_path, held_port):
    log = tmp_path / "x.mcap"
    r = subprocess.run(
        [
            *sepa_command(),
            "run",
            "--live",
            "--lockstep",
            "--duration",
            "0.1",
            "--set",
            f"live.port={held_port}",
            "--log",
            str(log),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 1, (r.stdout, r.stderr)
    assert f"live.port {held_port} on live.host 127.0.0.1" in r.stderr and "in use" in r.stderr, r.stderr
    assert not log.exists()


def test_the_writer_refuses_a_taken_port_before_any_log_file_exists(tmp_path, held_port):
    """The writer's own check (the port taken between the CLI's check and the server's bind)."""
    cfg = load_config(None, ["live.enabled=true", f"live.port={held_port}"]).config
    rec = Recorder(cfg.recorder, tmp_path / "w.mcap", lockstep=True, metadata={"sepa.config": cfg.model_dump_json()})
    with pytest.raises(RecorderError, match=rf"live\.port {held_port} on live\.host 127\.0\.0\.1: .*in use"):
        rec.start()
    assert list(tmp_path.iterdir()) == []


# --- the layouts ------------------------------------------------------------------------------------------


def layout_topics(path: Path) -> set[str]:
    """Every topic a Foxglove layout names: message paths (/topic.field…), topicPath, 3D topics."""
    doc = json.loads(path.read_text())
    topics: set[str] = set()

    def walk(node):
        if isinstance(node, dict):
            for key, value in node.items():
                if key == "topics" and isinstance(value, dict):
                    topics.update(value)
                walk(value)
        elif isinstance(node, list):
            for value in node:
                walk(value)
        elif isinstance(node, str):
            m = re.fullmatch(r"(/[\w/]+)(?:[.{].*)?", node)
            if m:
                topics.add(m.group(1))

    walk(doc["configById"])
    return topics


@pytest.mark.parametrize("name", ["sepa-layout.json", "sepa-live-layout.json"])
def test_each_layout_names_only_topics_the_live_server_advertises_and_a_log_has(streamed_run, name):
    client, _, result, _ = streamed_run
    from mcap.reader import make_reader

    with open(result.parts[0], "rb") as f:
        logged = {ch.topic for ch in make_reader(f).get_summary().channels.values()}
    topics = layout_topics(REPO / "foxglove" / name)
    assert topics, name
    assert topics <= set(client.channels), topics - set(client.channels)
    live_only = topics & set(channels.LIVE_ONLY_TOPICS)
    assert topics - live_only <= logged, topics - live_only - logged
    doc = json.loads((REPO / "foxglove" / name).read_text())
    panels: list[str] = []

    def leaves(node):
        if isinstance(node, str):
            panels.append(node)
        else:
            leaves(node["first"])
            leaves(node["second"])

    leaves(doc["layout"])
    assert sorted(panels) == sorted(doc["configById"])  # every panel placed, none missing
    fields = {name: count for name, _, count, _ in CYCLE_FIELDS}
    for cfg in doc["configById"].values():
        for p in [p["value"] for p in cfg.get("paths", [])] + [
            cfg.get("xAxisPath", {}).get("value", "/sepa/cycle.t_s")
        ]:
            m = re.fullmatch(r"/sepa/cycle\.(\w+)(?:\[(\d+)\])?", p)
            assert m and m.group(1) in fields, p
            assert (m.group(2) is None) == (fields[m.group(1)] == 1), p
    if name == "sepa-layout.json":
        assert live_only == set()  # the log's layout opens against the live server unchanged
    else:
        # the live view adds only the arm (a view the log does not store); everything else is in both
        assert live_only == {channels.ARM}
