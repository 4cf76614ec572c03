"""The ``sepa-socket`` python-can interface: a bus segment across processes over a Unix socket."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import numpy as np
import pytest

import sepa.drivers.canbridge  # noqa: F401 - registers the interface
from sepa.drivers.base import DriverError
from sepa.drivers.canbridge import BridgeEmulator, CanBridgeDriver, CanBridgeParams, SocketBus, SocketBusHub
from sepa.drivers.canbridge.socketbus import SegmentClosed

ROOT = Path(__file__).resolve().parents[1]

ECHO_CHILD = textwrap.dedent("""
    import sys, can
    import sepa.drivers.canbridge            # registers sepa-socket
    bus = can.Bus(interface="sepa-socket", channel=sys.argv[1])
    print("ready", flush=True)
    while True:
        m = bus.recv(10.0)
        if m is None or (m.arbitration_id == 0x7FF and not m.is_error_frame):
            break
        bus.send(can.Message(arbitration_id=m.arbitration_id if m.is_error_frame else m.arbitration_id + 1,
                             data=bytes(reversed(m.data)), dlc=m.dlc, is_extended_id=m.is_extended_id,
                             is_error_frame=m.is_error_frame, is_remote_frame=m.is_remote_frame))
    bus.shutdown()
""")


@pytest.fixture
def sock_path(tmp_path):
    # AF_UNIX paths are limited to 108 bytes: keep them short
    path = Path("/tmp") / f"sepa-test-{os.getpid()}-{time.monotonic_ns() % 10**9}.sock"
    yield str(path)
    for p in (path, Path(f"{path}.ctl")):
        try:
            p.unlink()
        except FileNotFoundError:
            pass


def recv_n(bus, n, budget_s=10.0):
    out = []
    deadline = time.monotonic() + budget_s
    while len(out) < n and time.monotonic() < deadline:
        m = bus.recv(0.2)
        if m is not None:
            out.append(m)
    return out


def test_interface_is_registered_with_python_can():
    assert "sepa-socket" in can.interfaces.BACKENDS
    assert "sepa-socket" in can.util.VALID_INTERFACES


def test_frames_relay_between_two_processes_like_a_bus_segment(sock_path):
    hub = SocketBusHub(sock_path).start()
    child = subprocess.Popen([sys.executable, "-c", ECHO_CHILD, sock_path], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        me = can.Bus(interface="sepa-socket", channel=sock_path)  # through python-can's config path
        listener = SocketBus(sock_path)  # a third participant
        sent = [
            can.Message(arbitration_id=0x100 + i, data=bytes([i, 255 - i, i * 3 % 256]), is_extended_id=False)
            for i in range(60)
        ]
        sent.append(can.Message(arbitration_id=0x1ABCDE0, data=b"\x01", is_extended_id=True))
        sent.append(can.Message(arbitration_id=0x040, data=bytes(8), is_error_frame=True, is_extended_id=False))
        sent.append(can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=3, is_extended_id=False))
        for m in sent:
            me.send(m)
        echoes = recv_n(me, len(sent))
        assert len(echoes) == len(sent)
        for m, e in zip(sent, echoes):  # in order, from the other process
            assert e.arbitration_id == (m.arbitration_id if m.is_error_frame else m.arbitration_id + 1)
            assert bytes(e.data) == bytes(reversed(m.data)) and e.dlc == m.dlc
            assert (e.is_extended_id, e.is_error_frame, e.is_remote_frame) == (
                m.is_extended_id,
                m.is_error_frame,
                m.is_remote_frame,
            )
        heard = recv_n(listener, 2 * len(sent))  # the third participant hears both sides
        assert len(heard) == 2 * len(sent)
        assert me.recv(0.05) is None  # a sender does not hear itself
        me.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))
        assert child.wait(timeout=10) == 0
        me.shutdown()
        listener.shutdown()
    finally:
        if child.poll() is None:
            child.kill()
        hub.stop()


def test_a_slow_reader_gets_every_frame_in_order(sock_path):
    """The kernel queues only ~10 datagrams per socket; the hub's backlog must hold the rest."""
    hub = SocketBusHub(sock_path).start()
    fast, slow = SocketBus(sock_path), SocketBus(sock_path)
    try:
        for i in range(500):
            fast.send(
                can.Message(arbitration_id=0x100 + (i % 0x100), data=i.to_bytes(2, "little"), is_extended_id=False)
            )
        time.sleep(0.2)  # the slow participant has not read anything yet
        got = [int.from_bytes(m.data, "little") for m in recv_n(slow, 500)]
        assert got == list(range(500))
        assert hub.dropped == 0
    finally:
        fast.shutdown()
        slow.shutdown()
        hub.stop()


def test_a_closed_segment_is_reported(sock_path):
    hub = SocketBusHub(sock_path).start()
    bus = SocketBus(sock_path)
    hub.stop()
    with pytest.raises(SegmentClosed):
        for _ in range(50):
            bus.recv(0.1)
    bus.shutdown()


def test_no_hub_is_a_clear_initialisation_error(sock_path):
    with pytest.raises(can.CanInitializationError, match="no hub at"):
        SocketBus(sock_path, connect_timeout_s=0.05)


def test_hub_replaces_a_stale_socket_file_but_not_a_live_hub(sock_path):
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    stale.bind(sock_path)
    stale.close()  # the file stays, nobody listens
    hub = SocketBusHub(sock_path).start()
    try:
        with pytest.raises(can.CanInitializationError, match="another hub"):
            SocketBusHub(sock_path)
        a, b = SocketBus(sock_path), SocketBus(sock_path)
        a.send(can.Message(arbitration_id=0x10, data=b"x", is_extended_id=False))
        assert bytes(b.recv(5.0).data) == b"x"
        a.shutdown()
        b.shutdown()
    finally:
        hub.stop()


def test_auto_hub_hosts_the_segment_for_later_participants(sock_path):
    first = SocketBus(sock_path, hub="auto")
    assert first.hub is not None
    second = SocketBus(sock_path, hub="auto")
    assert second.hub is None
    second.send(can.Message(arbitration_id=0x22, data=b"\x05", is_extended_id=False))
    assert bytes(first.recv(5.0).data) == b"\x05"
    second.shutdown()
    first.shutdown()


def test_driver_over_the_socket_bus_reports_the_hub_gone_as_disconnected(sock_path):
    params = CanBridgeParams()
    hub = SocketBusHub(sock_path).start()
    emu = BridgeEmulator(params, None, interface="sepa-socket", channel=sock_path).start()
    drv = CanBridgeDriver(params, "sepa-socket", sock_path)
    try:
        emu.set_analog_inputs([1.5, -1.5, 0.25, 0.0])
        drv.open()
        s = drv.read(0.5)
        assert s.volts[0] == pytest.approx(1.5, abs=1e-3) and s.volts[1] == pytest.approx(-1.5, abs=1e-3)
        drv.write(np.array([0.1, 0.2]), True, 0.5)
        hub.stop()
        with pytest.raises(DriverError) as err:
            for _ in range(50):
                drv.read(0.1)
                drv.write(np.zeros(2), False, 0.1)
        assert err.value.kind == "disconnected"
    finally:
        drv.close()
        emu.stop()
        hub.stop()
