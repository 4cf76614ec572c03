"""A CiA 401 analog I/O bridge on CAN, emulated, with the simulated rig behind it.

What the node implements (enough for the host driver, faithful to CiA 301/401 where it matters):

- **Object dictionary**: 1000h device type (CiA 401, analog + digital I/O), 1001h error
  register, 1005h COB-ID SYNC, 1014h COB-ID EMCY, 1016h consumer heartbeat times (4 entries),
  1017h producer heartbeat time, 1018h identity, 1029h error behaviour, RPDO 1…4
  (1400h…/1600h…), TPDO 1…4 (1800h…/1A00h…) with the CiA 401 default mapping, 6000h digital
  inputs, 6200h digital outputs, 6206h/6207h digital-output error mode/value, 6401h analog inputs,
  6411h analog outputs, 6423h analog-input global interrupt enable, 6443h/6444h analog-output
  error mode/value.
- **SDO server**: expedited upload and download, with the CiA 301 abort codes; PDO mapping may
  only change with the PDO invalid (COB-ID bit 31) and the mapping count (sub 0) at 0.
- **NMT**: boot-up → pre-operational; start, stop, enter pre-operational, reset node, reset
  communication. Leaving *operational* sets the outputs to their error values (6206h/6207h,
  6443h/6444h: by default analog 0, every digital output low — drive enable low).
- **Heartbeat producer** (1017h) and **consumer** (1016h). Monitoring of a producer starts with
  the first heartbeat received from it (CiA 301). When it is then missing for longer than its
  consumer time: EMCY 8130h, error register bit 4, the NMT state per 1029h (default:
  pre-operational), outputs to their error values, and a **latch**: RPDOs are ignored until an NMT
  start, reset node or reset communication — a dead daemon's last command never comes back.
- **SYNC**: synchronous TPDOs (transmission type 1…240, 0 = on change) sample the analog inputs
  at the SYNC; asynchronous ones (254/255) only on their event timer (1800h sub 5). RPDOs with
  type 254/255 act on reception, synchronous ones at the next SYNC.
- **Bus time**: every frame occupies the bus for its bit time (bustime.frame_bits, with bit
  stuffing); the emulator delivers its own frames when they would have finished on the wire
  (a SYNC + an 8-byte TPDO ≈ 0.2 ms at 1 Mbit/s), plus ``processing_delay_s`` of firmware.
- **The simulated rig**: a ``sepa.drivers.sim.SimDriver``. At each SYNC the card is read (volts →
  INTEGER16 counts in 6401h); analog outputs 6411h (counts → volts → card units) and the drive
  enable bit of 6200h are written to it. Lockstep sims get exactly one ``write`` per SYNC cycle
  (the outputs received since the last SYNC); realtime sims get every change at once, and are
  advanced in steps of at most ``plant_step_s`` (10 ms) from the node's own loop, busy or idle, so
  a frame after a long silence is answered within the documented latency, not after integrating
  the whole gap. 6401h read by SDO (pre-operational or operational) is the inputs as they are
  (in lockstep: this cycle's sample, which the next SYNC then sends).
- **Event timers** (1800h+n sub 5, asynchronous TPDOs): on a fixed grid from entering
  operational, the loop waking for them.
- **Module variants** (``[daq.canbridge.emulator]``): ``omit_objects`` (1016h, 1029h,
  6206h/6207h, 6443h/6444h missing: the built-in behaviour is then pre-operational and every
  output 0 / low on an error), ``fixed_mapping`` (PDO mappings read-only at the defaults),
  ``node_guarding`` (100Ch/100Dh: guard requests answered with state and toggle bit; the first
  one arms life guarding, and a life time without one acts as a lost heartbeat: EMCY 8130h,
  error values, the 1029h state, the latch).
- **Faults** (:meth:`BridgeEmulator.inject`): ``stop_heartbeat``, ``drop_tpdo``, ``error_frames``,
  ``bus_off``; ``clear_faults``. The separate process takes them as JSON lines on a control socket
  (:class:`ControlServer`).
- **Record**: JSON lines (``t_s`` since start, ``wall_s``, ``event``): ``outputs`` (analog counts and
  volts, drive enable, cause), ``nmt``, ``heartbeat_armed``, ``heartbeat_lost``, ``emcy``, ``fault``,
  ``sdo_download``.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from sepa.drivers.canbridge import cia401 as c
from sepa.drivers.canbridge.bustime import ERROR_FRAME_BITS, frame_bits
from sepa.drivers.canbridge.params import CanBridgeParams
from sepa.drivers.canbridge.socketbus import INTERFACE_NAME, SocketBus

#: fault kinds of :meth:`BridgeEmulator.inject`
FAULT_KINDS = ("stop_heartbeat", "drop_tpdo", "error_frames", "bus_off")

_TX_OBJECTS = (c.OD_DIGITAL_INPUT_8, c.OD_ANALOG_INPUT_16)  # mappable into TPDOs
_RX_OBJECTS = (c.OD_DIGITAL_OUTPUT_8, c.OD_ANALOG_OUTPUT_16)  # mappable into RPDOs


@dataclass
class OdEntry:
    """One object-dictionary value: ``size`` bytes, ``access`` ro/rw/const."""

    size: int
    signed: bool
    access: str
    default: int
    value: int = 0
    comm: bool = False  # 1000h…1FFFh: reset by NMT reset communication


class ObjectDictionary:
    """(index, sub) → OdEntry, with per-area defaults restorable."""

    def __init__(self) -> None:
        self.entries: dict[tuple[int, int], OdEntry] = {}
        self.indices: set[int] = set()

    def add(self, index: int, sub: int, size: int, access: str, default: int, signed: bool = False) -> None:
        self.entries[(index, sub)] = OdEntry(size, signed, access, default, default, comm=0x1000 <= index < 0x2000)
        self.indices.add(index)

    def __getitem__(self, key: tuple[int, int]) -> int:
        return self.entries[key].value

    def __setitem__(self, key: tuple[int, int], value: int) -> None:
        self.entries[key].value = value

    def get(self, index: int, sub: int, default: int | None = None) -> int | None:
        e = self.entries.get((index, sub))
        return default if e is None else e.value

    def reset(self, communication_only: bool) -> None:
        for e in self.entries.values():
            if e.comm or not communication_only:
                e.value = e.default


def build_object_dictionary(
    node_id: int,
    n_ai: int,
    n_ao: int,
    vendor_id: int,
    *,
    omit: tuple[int, ...] = (),
    fixed_mapping: bool = False,
    node_guarding: bool = False,
) -> ObjectDictionary:
    """The emulated module's object dictionary with CiA 401 defaults (``n_ai`` ≤ 8, ``n_ao`` ≤ 4).

    Module variants: ``omit`` optional indices the node lacks; ``fixed_mapping``: the PDO
    mappings read-only at their defaults; ``node_guarding``: 100Ch/100Dh offered.
    """
    od = _build_object_dictionary(node_id, n_ai, n_ao, vendor_id)
    if node_guarding:
        od.add(c.OD_GUARD_TIME, 0, 2, "rw", 0)
        od.add(c.OD_LIFE_TIME_FACTOR, 0, 1, "rw", 0)
    for index in omit:
        for key in [k for k in od.entries if k[0] == index]:
            del od.entries[key]
        od.indices.discard(index)
    if fixed_mapping:
        for (index, _), e in od.entries.items():
            if c.OD_RPDO_MAP <= index < c.OD_RPDO_MAP + 4 or c.OD_TPDO_MAP <= index < c.OD_TPDO_MAP + 4:
                e.access = "ro"
    return od


def _build_object_dictionary(node_id: int, n_ai: int, n_ao: int, vendor_id: int) -> ObjectDictionary:
    od = ObjectDictionary()
    od.add(c.OD_DEVICE_TYPE, 0, 4, "const", c.device_type_401(True, True, True, True))
    od.add(c.OD_ERROR_REGISTER, 0, 1, "ro", 0)
    od.add(c.OD_COB_ID_SYNC, 0, 4, "rw", c.SYNC_COB_ID)
    od.add(c.OD_COB_ID_EMCY, 0, 4, "rw", c.EMCY_BASE + node_id)
    od.add(c.OD_CONSUMER_HEARTBEAT, 0, 1, "const", 4)
    for s in range(1, 5):
        od.add(c.OD_CONSUMER_HEARTBEAT, s, 4, "rw", 0)
    od.add(c.OD_PRODUCER_HEARTBEAT, 0, 2, "rw", 0)
    od.add(c.OD_IDENTITY, 0, 1, "const", 4)
    for s, v in ((1, vendor_id), (2, 0x0401_0001), (3, 0x0001_0000), (4, 0x0000_0001)):
        od.add(c.OD_IDENTITY, s, 4, "ro", v)
    od.add(c.OD_ERROR_BEHAVIOR, 0, 1, "const", 1)
    od.add(c.OD_ERROR_BEHAVIOR, 1, 1, "rw", c.ERROR_BEHAVIOR_PRE_OPERATIONAL)
    # RPDOs (CiA 401: RPDO1 digital outputs, RPDO2 analog outputs 1…4)
    rpdo_maps = [
        [c.map_entry(c.OD_DIGITAL_OUTPUT_8, 1, 8)],
        [c.map_entry(c.OD_ANALOG_OUTPUT_16, s, 16) for s in range(1, min(n_ao, 4) + 1)],
        [],
        [],
    ]
    for n in range(4):
        valid = bool(rpdo_maps[n])
        od.add(c.OD_RPDO_COMM + n, 0, 1, "const", 2)
        od.add(c.OD_RPDO_COMM + n, 1, 4, "rw", (c.RPDO_BASE[n] + node_id) | (0 if valid else c.PDO_COB_INVALID))
        od.add(c.OD_RPDO_COMM + n, 2, 1, "rw", c.TT_EVENT_PROFILE)
        od.add(c.OD_RPDO_MAP + n, 0, 1, "rw", len(rpdo_maps[n]))
        for s in range(1, 9):
            od.add(c.OD_RPDO_MAP + n, s, 4, "rw", rpdo_maps[n][s - 1] if s <= len(rpdo_maps[n]) else 0)
    # TPDOs (CiA 401: TPDO1 digital inputs, TPDO2 analog inputs 1…4, TPDO3 5…8)
    tpdo_maps = [
        [c.map_entry(c.OD_DIGITAL_INPUT_8, 1, 8)],
        [c.map_entry(c.OD_ANALOG_INPUT_16, s, 16) for s in range(1, min(n_ai, 4) + 1)],
        [c.map_entry(c.OD_ANALOG_INPUT_16, s, 16) for s in range(5, n_ai + 1)],
        [],
    ]
    for n in range(4):
        valid = bool(tpdo_maps[n])
        od.add(c.OD_TPDO_COMM + n, 0, 1, "const", 5)
        od.add(
            c.OD_TPDO_COMM + n,
            1,
            4,
            "rw",
            (c.TPDO_BASE[n] + node_id) | c.PDO_COB_NO_RTR | (0 if valid else c.PDO_COB_INVALID),
        )
        od.add(c.OD_TPDO_COMM + n, 2, 1, "rw", c.TT_EVENT_PROFILE)
        od.add(c.OD_TPDO_COMM + n, 3, 2, "rw", 0)
        od.add(c.OD_TPDO_COMM + n, 5, 2, "rw", 0)
        od.add(c.OD_TPDO_MAP + n, 0, 1, "rw", len(tpdo_maps[n]))
        for s in range(1, 9):
            od.add(c.OD_TPDO_MAP + n, s, 4, "rw", tpdo_maps[n][s - 1] if s <= len(tpdo_maps[n]) else 0)
    # application objects (CiA 401)
    od.add(c.OD_DIGITAL_INPUT_8, 0, 1, "const", 1)
    od.add(c.OD_DIGITAL_INPUT_8, 1, 1, "ro", 0)
    for index, default in ((c.OD_DIGITAL_OUTPUT_8, 0), (c.OD_DO_ERROR_MODE_8, 0xFF), (c.OD_DO_ERROR_VALUE_8, 0)):
        od.add(index, 0, 1, "const", 1)
        od.add(index, 1, 1, "rw", default)
    od.add(c.OD_ANALOG_INPUT_16, 0, 1, "const", n_ai)
    for s in range(1, n_ai + 1):
        od.add(c.OD_ANALOG_INPUT_16, s, 2, "ro", 0, signed=True)
    for index, size, signed, default in (
        (c.OD_ANALOG_OUTPUT_16, 2, True, 0),
        (c.OD_AO_ERROR_MODE, 1, False, 1),
        (c.OD_AO_ERROR_VALUE, 4, True, 0),
    ):
        od.add(index, 0, 1, "const", n_ao)
        for s in range(1, n_ao + 1):
            od.add(index, s, size, "rw", default, signed=signed)
    od.add(c.OD_AI_GLOBAL_INTERRUPT, 0, 1, "rw", 0)
    return od


def value_is_zero(od: ObjectDictionary, index: int) -> bool:
    return od.get(index, 0, 0) == 0


class JsonlRecord:
    """The emulator's record: one JSON object per line; flushed on events and every 0.1 s."""

    def __init__(self, path: str | os.PathLike, t0: float, append: bool = False):
        self.path = Path(path)
        self._f = open(self.path, "a" if append else "w", encoding="utf-8")
        self._t0 = t0
        self._last_flush = 0.0

    def put(self, now: float, event: str, flush: bool = False, **fields: Any) -> None:
        line = {"t_s": round(now - self._t0, 6), "wall_s": round(time.time(), 6), "event": event, **fields}
        self._f.write(json.dumps(line) + "\n")
        if flush or now - self._last_flush > 0.1:
            self._f.flush()
            self._last_flush = now

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def read_record(path: str | os.PathLike) -> list[dict]:
    """Every complete line of an emulator record (a line being written is skipped)."""
    out = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            if line.endswith("\n"):
                out.append(json.loads(line))
    return out


@dataclass
class _Consumer:
    node: int = 0
    timeout_s: float = 0.0
    armed: bool = False
    last_s: float = 0.0
    lost: bool = False


class BridgeEmulator:
    """The emulated CiA 401 node on a python-can bus (its own thread: :meth:`start`/:meth:`stop`).

    params: the same ``CanBridgeParams`` the host uses (node id, bitrate, scaling, drive-enable
    bit) plus ``params.emulator``. sim: a DaqDriver for the rig behind the card (``SimDriver``), or
    None for a bare module whose analog inputs are set with :meth:`set_analog_inputs`.
    interface/channel: where to join (``virtual`` in-process; ``sepa-socket`` across processes).
    """

    def __init__(
        self,
        params: CanBridgeParams,
        sim=None,
        *,
        interface: str = "virtual",
        channel: str = "sepa0",
        record_path: str | os.PathLike | None = None,
        clock=time.monotonic,
    ):
        self.params = params
        ep = params.emulator
        self.node_id = params.node_id
        self.interface, self.channel = interface, channel
        self.sim = sim
        self._clock = clock
        self._bit_s = 1.0 / params.bitrate_bit_s
        self._n_ai, self._n_ao = ep.analog_inputs, ep.analog_outputs
        self.od = build_object_dictionary(
            self.node_id,
            self._n_ai,
            self._n_ao,
            ep.vendor_id,
            omit=ep.omit_objects,
            fixed_mapping=ep.fixed_mapping,
            node_guarding=ep.node_guarding,
        )
        self._life = _Consumer()  # node guarding: the master's guard requests
        self._guard_toggle = 0
        self._ai_v = [0.0] * self._n_ai
        self._lockstep = getattr(getattr(sim, "params", None), "time_base", "realtime") == "lockstep"
        self._record_path = record_path
        self.record: JsonlRecord | None = None
        self.state = c.STATE_BOOTUP
        self.comm_error = False
        self._consumers = [_Consumer() for _ in range(4)]
        self._hb_next = 0.0
        self._tpdo_count = [0, 0, 0, 0]
        self._tpdo_last: list[bytes | None] = [None] * 4
        self._tpdo_event_next = [0.0] * 4
        self._plant_next = 0.0  # realtime sim: next bounded plant step (off the bus path)
        self._held_volts: list[float] | None = None  # lockstep: inputs sampled by SDO, reused by the next SYNC
        self._rpdo_pending: list[tuple[int, bytes]] = []
        self._outputs_pending = False
        self._sim_units: list[float] = []
        self._sim_enable = False
        self._last_out: tuple | None = None
        self._out_record_due = 0.0
        self._out_record_pending: str | None = None
        self._bus_free = 0.0
        # faults
        self._hb_stopped = False
        self._drop_tpdo: int | None = 0  # None: drop all; n > 0: drop the next n
        self._err_burst: list[float] = []  # send times of pending error frames
        self._err_count = 0
        self._bus_off = False
        # counters
        self.counters = {
            "frames_rx": 0,
            "frames_tx": 0,
            "syncs": 0,
            "tpdo_tx": 0,
            "tpdo_dropped": 0,
            "rpdo_rx": 0,
            "rpdo_ignored": 0,
            "sdo": 0,
            "heartbeats_tx": 0,
            "error_frames_tx": 0,
            "bus_bits": 0,
        }
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.RLock()
        self._t0 = clock()
        self.stopped_reason: str | None = None
        self._started_once = False

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self) -> "BridgeEmulator":
        """Join the bus, boot (boot-up frame, pre-operational) and serve on a thread."""
        if self._thread is not None:
            return self
        if not self._started_once:
            self._t0 = self._clock()
        if self._record_path is not None:  # a restart appends to the same record
            self.record = JsonlRecord(self._record_path, self._t0, append=self._started_once)
        self._started_once = True
        if self.interface == INTERFACE_NAME:
            self._bus = SocketBus(self.channel)
        else:
            self._bus = can.Bus(interface=self.interface, channel=self.channel, ignore_config=True)
        if self.sim is not None:
            self.sim.open()
        self._stop.clear()
        with self._lock:
            self._boot(self._clock(), "power-on")
        self._thread = threading.Thread(target=self._run, name=f"canbridge emulator node {self.node_id}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving, leave the bus, put the sim in its safe state and close the record (idempotent)."""
        if self._thread is None and self._bus is None:
            return
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        self._thread = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
        if self.sim is not None:
            try:
                self.sim.close()
            except Exception:  # noqa: BLE001 - stopping must finish
                pass
        if self.record is not None:
            self.record.put(self._clock(), "stop", flush=True)
            self.record.close()
            self.record = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> "BridgeEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- public API (thread safe) --------------------------------------------------------------
    def inject(self, kind: str, **fields: Any) -> None:
        """Inject a fault now. Raises ValueError naming a bad kind or field.

        ``stop_heartbeat``: the heartbeat producer (and node-guarding answers) fall silent (until cleared).
        ``drop_tpdo``, ``count`` (int ≥ 1, or None/omitted = every TPDO until cleared): TPDOs not sent.
        ``error_frames``, ``count`` (default 40), ``interval_s`` (default 0.0005): a burst of
        protocol-violation error frames with rising error counters (controller error passive at 128).
        ``bus_off``: a bus-off error frame, then no frame in or out until cleared.
        """
        if kind not in FAULT_KINDS:
            raise ValueError(f"fault kind {kind!r} is not one of {', '.join(FAULT_KINDS)}")
        allowed = {
            "stop_heartbeat": set(),
            "drop_tpdo": {"count"},
            "error_frames": {"count", "interval_s"},
            "bus_off": set(),
        }[kind]
        extra = set(fields) - allowed
        if extra:
            raise ValueError(f"fault {kind!r} takes {sorted(allowed) or 'no fields'}, not {sorted(extra)}")
        count = fields.get("count")
        if count is not None and (not isinstance(count, int) or isinstance(count, bool) or count < 1):
            raise ValueError(f"fault {kind!r}: count must be an integer ≥ 1, got {count!r}")
        interval = fields.get("interval_s", 0.0005)
        if not isinstance(interval, (int, float)) or isinstance(interval, bool) or not 0.0 <= interval <= 1.0:
            raise ValueError(f"fault {kind!r}: interval_s must be within 0…1 s, got {interval!r}")
        self._commands.put(("inject", kind, dict(fields)))

    def clear_faults(self) -> None:
        """Remove every injected fault (a bus-off node rejoins the bus)."""
        self._commands.put(("clear", None, {}))

    def set_analog_inputs(self, volts) -> None:
        """Inputs of a module without a sim behind it (volts per 6401h entry)."""
        with self._lock:
            for i, v in enumerate(list(volts)[: self._n_ai]):
                self._ai_v[i] = float(v)

    def od_value(self, index: int, sub: int) -> int:
        """Current value of an object-dictionary entry. Raises KeyError if absent."""
        with self._lock:
            return self.od[(index, sub)]

    def snapshot(self) -> dict:
        """State for tests and the control channel: NMT state, outputs, latch, counters."""
        with self._lock:
            counts = [self.od[(c.OD_ANALOG_OUTPUT_16, s)] for s in range(1, self._n_ao + 1)]
            return {
                "node_id": self.node_id,
                "nmt_state": c.state_name(self.state),
                "comm_error": self.comm_error,
                "ao_counts": counts,
                "ao_v": [n / self.params.output_counts_per_v for n in counts],
                "digital_out": self.od[(c.OD_DIGITAL_OUTPUT_8, 1)],
                "drive_enable": self._drive_enable(),
                "consumers": [
                    {"node": k.node, "timeout_s": k.timeout_s, "armed": k.armed, "lost": k.lost}
                    for k in self._consumers
                    if k.node
                ],
                "faults": {
                    "stop_heartbeat": self._hb_stopped,
                    "drop_tpdo": self._drop_tpdo,
                    "bus_off": self._bus_off,
                    "error_frames_pending": len(self._err_burst),
                },
                "counters": dict(self.counters),
            }

    # --- the loop ------------------------------------------------------------------------------
    def _run(self) -> None:
        bus = self._bus
        try:
            while not self._stop.is_set():
                now = self._clock()
                wait = min(max(self._next_due(now) - now, 0.0), 0.01)
                try:
                    msg = bus.recv(wait)
                except can.CanError as exc:
                    self.stopped_reason = f"bus failed: {exc}"
                    if self.record is not None:
                        self.record.put(self._clock(), "bus_failed", flush=True, reason=str(exc))
                    return
                with self._lock:
                    self._do_commands(self._clock())
                    drained = msg is None
                    if msg is not None:
                        self._on_frame(msg)
                        for _ in range(64):  # what is queued was on the wire already
                            try:
                                msg = bus.recv(0.0)
                            except can.CanError:
                                break
                            if msg is None:
                                drained = True
                                break
                            self._on_frame(msg)
                    self._timers(self._clock(), drained)
        except Exception as exc:  # noqa: BLE001 - an emulator bug must be visible, not a silent hang
            self.stopped_reason = f"emulator failed: {exc!r}"
            if self.record is not None:
                self.record.put(self._clock(), "emulator_failed", flush=True, reason=repr(exc))
            raise

    def _next_due(self, now: float) -> float:
        due = now + 0.01
        if self._hb_period_s() > 0.0 and not self._hb_stopped:
            due = min(due, self._hb_next)
        for k in self._consumers + [self._life]:
            if k.armed and not k.lost:
                due = min(due, k.last_s + k.timeout_s)
        if self._err_burst:
            due = min(due, self._err_burst[0])
        if self._out_record_pending is not None:
            due = min(due, self._out_record_due)
        if self.sim is not None and not self._lockstep:
            due = min(due, self._plant_next)
        if self.state == c.STATE_OPERATIONAL:
            for n in range(4):
                if self._event_timer_active(n):
                    due = min(due, self._tpdo_event_next[n])
        return due

    def _timers(self, now: float, drained: bool = True) -> None:
        if self.sim is not None and not self._lockstep and now >= self._plant_next:
            # the realtime plant integrates up to now in steps of at most ~plant_step_s, busy or
            # idle: an SDO, NMT or SYNC after a long silence never waits for the whole gap
            self._plant_next = now + self.params.emulator.plant_step_s
            self._sample_inputs()
        period = self._hb_period_s()
        if period > 0.0 and not self._hb_stopped and now >= self._hb_next:
            self._send(c.HEARTBEAT_BASE + self.node_id, c.heartbeat(self.state), now)
            self.counters["heartbeats_tx"] += 1
            self._hb_next = max(self._hb_next + period, now + 0.5 * period)
        for k in self._consumers + [self._life]:
            # judged with the receive queue empty (a queued heartbeat is not a lost one), but
            # never postponed beyond twice the consumer time by a flood of frames
            silent = now - k.last_s
            if k.armed and not k.lost and silent > k.timeout_s and (drained or silent > 2.0 * k.timeout_s):
                self._heartbeat_lost(k, now)
        while self._err_burst and now >= self._err_burst[0]:
            self._err_burst.pop(0)
            self._send_error_frame(now)
        if self.state == c.STATE_OPERATIONAL:
            for n in range(4):
                self._tpdo_event_timer(n, now)
        if self._out_record_pending is not None and now >= self._out_record_due:
            self._record_outputs(self._out_record_pending, now, force=True)

    # --- frames ----------------------------------------------------------------------------------
    def _sleep_until(self, t: float) -> None:
        d = t - self._clock()
        if d > 0.0:
            time.sleep(d)

    def _wire(self, bits: int, start: float) -> float:
        """Occupy the bus for ``bits`` from ``start`` (or when it frees); the end time."""
        t = max(start, self._bus_free)
        self._bus_free = t + bits * self._bit_s
        self.counters["bus_bits"] += bits
        return self._bus_free

    def _on_frame(self, msg: can.Message) -> None:
        self.counters["frames_rx"] += 1
        if self._bus_off:
            return
        now = self._clock()
        if self.params.emulator.bus_timing:
            # the frame went on the wire when it was sent and completes its bits later (or after
            # the frames ahead of it): the node acts at that end time. No sleep here: the next
            # transmission waits for the bus (one sleep per frame sent, not per frame seen).
            age = max(0.0, time.time() - msg.timestamp) if msg.timestamp else 0.0
            bits = (
                ERROR_FRAME_BITS
                if msg.is_error_frame
                else frame_bits(
                    msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame, self.params.emulator.stuffing
                )
            )
            now = max(now, self._wire(bits, now - min(age, 0.05)))
        if msg.is_remote_frame and not msg.is_extended_id and msg.arbitration_id == c.HEARTBEAT_BASE + self.node_id:
            self._on_guard_request(now)
            return
        if msg.is_error_frame or msg.is_extended_id or msg.is_remote_frame:
            return
        aid = msg.arbitration_id
        data = bytes(msg.data)
        if aid == c.NMT_COB_ID:
            self._on_nmt(data, now)
            return
        if aid == (self.od[(c.OD_COB_ID_SYNC, 0)] & 0x7FF):
            if self.state == c.STATE_OPERATIONAL:
                self._on_sync(now)
            return
        if aid == c.SDO_SERVER_RX_BASE + self.node_id:
            if self.state in (c.STATE_PRE_OPERATIONAL, c.STATE_OPERATIONAL):
                self._on_sdo(data, now)
            return
        if c.HEARTBEAT_BASE < aid <= c.HEARTBEAT_BASE + 127 and len(data) == 1:
            self._on_heartbeat(aid - c.HEARTBEAT_BASE, now)
            return
        for n in range(4):
            cob = self.od[(c.OD_RPDO_COMM + n, 1)]
            if not cob & c.PDO_COB_INVALID and (cob & 0x7FF) == aid:
                self._on_rpdo(n, data, now)
                return

    def _send(self, aid: int, data: bytes, now: float) -> bool:
        """Transmit from ``now`` on: delivered when its last bit would be on the wire (after the
        frames ahead of it). False when the node cannot (bus-off, no bus)."""
        if self._bus_off or self._bus is None:
            return False
        if self.params.emulator.bus_timing:
            self._sleep_until(self._wire(frame_bits(aid, data, stuffing=self.params.emulator.stuffing), now))
        elif now > self._clock():
            self._sleep_until(now)
        try:
            self._bus.send(can.Message(arbitration_id=aid, data=data, is_extended_id=False), timeout=0.1)
        except can.CanError:
            return False
        self.counters["frames_tx"] += 1
        return True

    def _send_error_frame(self, now: float) -> None:
        if self._bus is None:
            return
        self._err_count += 1
        errors = min(8 * self._err_count, 255)
        if errors >= 128 and (errors - 8) < 128:
            ec, data = c.error_frame_controller(c.CAN_ERR_CRTL_RX_PASSIVE, 0, errors)
        else:
            ec, data = c.error_frame_protocol(0, errors)
        self._raw_error_frame(ec, data, now)

    def _raw_error_frame(self, error_class: int, data: bytes, now: float) -> None:
        if self.params.emulator.bus_timing:
            self._sleep_until(self._wire(ERROR_FRAME_BITS, now))
        try:
            self._bus.send(
                can.Message(arbitration_id=error_class, data=data, is_error_frame=True, is_extended_id=False),
                timeout=0.1,
            )
            self.counters["error_frames_tx"] += 1
        except can.CanError:
            pass

    # --- NMT -----------------------------------------------------------------------------------
    def _set_state(self, new: int, now: float, cause: str) -> None:
        old = self.state
        if new == old:
            return
        self.state = new
        if new == c.STATE_OPERATIONAL:
            self._restart_event_timers(now)
        if self.record is not None:
            self.record.put(
                now, "nmt", flush=True, **{"from": c.state_name(old), "to": c.state_name(new), "cause": cause}
            )
        if old == c.STATE_OPERATIONAL:
            self._apply_error_values(now, f"left operational ({cause})")
        if new != c.STATE_BOOTUP and self._hb_period_s() > 0.0 and not self._hb_stopped:
            self._send(c.HEARTBEAT_BASE + self.node_id, c.heartbeat(new), now)
            self.counters["heartbeats_tx"] += 1
            self._hb_next = now + self._hb_period_s()

    def _boot(self, now: float, cause: str) -> None:
        self.state = c.STATE_BOOTUP
        for k in self._consumers + [self._life]:
            k.node, k.timeout_s, k.armed, k.lost = 0, 0.0, False, False
        self._guard_toggle = 0
        self._tpdo_count = [0, 0, 0, 0]
        self._tpdo_last = [None] * 4
        self._rpdo_pending.clear()
        if self.comm_error:
            self.comm_error = False
            self.od[(c.OD_ERROR_REGISTER, 0)] = 0
        self._send(c.HEARTBEAT_BASE + self.node_id, c.heartbeat(c.STATE_BOOTUP), now)  # boot-up message
        if self.record is not None:
            self.record.put(now, "boot", flush=True, cause=cause)
        self._hb_next = now + self._hb_period_s()
        self._set_state(c.STATE_PRE_OPERATIONAL, now, cause)
        self._drive_outputs(now, cause)

    def _on_nmt(self, data: bytes, now: float) -> None:
        try:
            cmd, node = c.parse_nmt(data)
        except c.FrameError:
            return
        if node not in (0, self.node_id) or cmd not in c.NMT_COMMANDS:
            return
        name = f"NMT {c.NMT_COMMANDS[cmd]}"
        if cmd == c.NMT_START:
            if self.comm_error:
                self.comm_error = False
                self.od[(c.OD_ERROR_REGISTER, 0)] = 0
                self._emcy(c.EMCY_NO_ERROR, now)
                for k in self._consumers + [self._life]:
                    k.lost, k.armed = False, False
            self._set_state(c.STATE_OPERATIONAL, now, name)
        elif cmd == c.NMT_STOP:
            self._set_state(c.STATE_STOPPED, now, name)
        elif cmd == c.NMT_ENTER_PRE_OPERATIONAL:
            self._set_state(c.STATE_PRE_OPERATIONAL, now, name)
        elif cmd == c.NMT_RESET_NODE:
            if self.state == c.STATE_OPERATIONAL:
                self._apply_error_values(now, name)
            self.od.reset(communication_only=False)
            self._boot(now, name)
        elif cmd == c.NMT_RESET_COMMUNICATION:
            if self.state == c.STATE_OPERATIONAL:
                self._apply_error_values(now, name)
            self.od.reset(communication_only=True)
            self._boot(now, name)

    # --- heartbeat -------------------------------------------------------------------------------
    def _hb_period_s(self) -> float:
        return self.od[(c.OD_PRODUCER_HEARTBEAT, 0)] / 1000.0

    def _load_consumer(self, sub: int) -> None:
        node, ms = c.parse_consumer_heartbeat_entry(self.od[(c.OD_CONSUMER_HEARTBEAT, sub)])
        k = self._consumers[sub - 1]
        k.node, k.timeout_s, k.armed, k.lost = (
            (node, ms / 1000.0, False, False) if node and ms else (0, 0.0, False, False)
        )

    def _on_heartbeat(self, node: int, now: float) -> None:
        for k in self._consumers:
            if k.node == node and k.timeout_s > 0.0:
                k.last_s = now
                if not k.armed and not k.lost:
                    k.armed = True
                    if self.record is not None:
                        self.record.put(now, "heartbeat_armed", flush=True, node=node, timeout_s=k.timeout_s)

    def _on_guard_request(self, now: float) -> None:
        """Node guarding: answer the state with the toggle bit; the first request arms life
        guarding (guard time 100Ch × life time factor 100Dh, when both are non-zero)."""
        if c.OD_GUARD_TIME not in self.od.indices or self.state == c.STATE_BOOTUP:
            return
        if not self._hb_stopped:  # stop_heartbeat: the node's answers fall silent
            self._send(c.HEARTBEAT_BASE + self.node_id, bytes([(self._guard_toggle << 7) | self.state]), now)
            self._guard_toggle ^= 1
        life_s = self.od[(c.OD_GUARD_TIME, 0)] * self.od[(c.OD_LIFE_TIME_FACTOR, 0)] / 1000.0
        k = self._life
        k.timeout_s, k.last_s = life_s, now
        if life_s > 0.0 and not k.armed and not k.lost:
            k.armed, k.node = True, 0
            if self.record is not None:
                self.record.put(now, "life_guarding_armed", flush=True, life_time_s=life_s)
        elif life_s == 0.0:
            k.armed = False

    def _heartbeat_lost(self, k: _Consumer, now: float) -> None:
        k.lost, k.armed = True, False
        self.comm_error = True
        self.od[(c.OD_ERROR_REGISTER, 0)] = c.ERROR_REGISTER_GENERIC | c.ERROR_REGISTER_COMMUNICATION
        if self.record is not None:
            self.record.put(
                now,
                "life_guarding_lost" if k is self._life else "heartbeat_lost",
                flush=True,
                node=k.node,
                timeout_s=k.timeout_s,
                last_heartbeat_t_s=round(k.last_s - self._t0, 6),
                silent_s=round(now - k.last_s, 6),
            )
        self._emcy(c.EMCY_HEARTBEAT, now)
        behavior = self.od.get(c.OD_ERROR_BEHAVIOR, 1, c.ERROR_BEHAVIOR_PRE_OPERATIONAL)  # built in without 1029h
        what = "life guarding: no guard request" if k is self._life else f"heartbeat of node {k.node}"
        self._apply_error_values(now, f"{what} lost")
        if behavior == c.ERROR_BEHAVIOR_PRE_OPERATIONAL and self.state == c.STATE_OPERATIONAL:
            self._set_state(c.STATE_PRE_OPERATIONAL, now, f"{what} lost")
        elif behavior == c.ERROR_BEHAVIOR_STOPPED:
            self._set_state(c.STATE_STOPPED, now, f"{what} lost")

    def _emcy(self, code: int, now: float) -> None:
        if self.state == c.STATE_STOPPED:
            return
        cob = self.od[(c.OD_COB_ID_EMCY, 0)]
        if cob & c.PDO_COB_INVALID:
            return
        self._send(cob & 0x7FF, c.emcy(code, self.od[(c.OD_ERROR_REGISTER, 0)]), now)
        if self.record is not None:
            self.record.put(now, "emcy", code=f"0x{code:04X}", description=c.emcy_description(code))

    # --- outputs -------------------------------------------------------------------------------
    def _drive_enable(self) -> bool:
        return bool(self.od[(c.OD_DIGITAL_OUTPUT_8, 1)] & (1 << self.params.drive_enable_bit))

    def _apply_error_values(self, now: float, cause: str) -> None:
        # without 6443h/6444h or 6206h/6207h the module's built-in behaviour: every output 0 / low
        for s in range(1, self._n_ao + 1):
            if self.od.get(c.OD_AO_ERROR_MODE, s, 1):
                v = self.od.get(c.OD_AO_ERROR_VALUE, s, 0)
                self.od[(c.OD_ANALOG_OUTPUT_16, s)] = max(c.INT16_MIN, min(c.INT16_MAX, v))
        mode = self.od.get(c.OD_DO_ERROR_MODE_8, 1, 0xFF)
        value = self.od.get(c.OD_DO_ERROR_VALUE_8, 1, 0)
        out = self.od[(c.OD_DIGITAL_OUTPUT_8, 1)]
        self.od[(c.OD_DIGITAL_OUTPUT_8, 1)] = (out & ~mode & 0xFF) | (value & mode)
        self._rpdo_pending.clear()
        self._drive_outputs(now, f"error values: {cause}")

    def _drive_outputs(self, now: float, cause: str) -> None:
        """Push the output objects to the card behind the bridge and record them."""
        if self.sim is not None:
            n = self.sim.n_analog_outputs
            units = [0.0] * n
            for i in range(min(n, self._n_ao)):
                units[i] = self.od[(c.OD_ANALOG_OUTPUT_16, i + 1)] / self.params.output_counts_per_v / 10.0
            enable = self._drive_enable()
            if self._lockstep:
                # one write per SYNC cycle (each advances the plant a period); a change to the
                # safe state that no RPDO brought reaches the card at once (safe() holds time)
                self._sim_units, self._sim_enable = units, enable
                if cause == "RPDO" or enable or any(units):
                    self._outputs_pending = True
                else:
                    self.sim.safe()
            else:
                try:
                    self.sim.write(units, enable, 0.0)
                except Exception:  # noqa: BLE001 - a sim fault must not kill the node
                    self.sim.safe()
        self._record_outputs(cause, now)

    def _record_outputs(self, cause: str, now: float, force: bool = False) -> None:
        if self.record is None:
            return
        counts = tuple(self.od[(c.OD_ANALOG_OUTPUT_16, s)] for s in range(1, self._n_ao + 1))
        enable = self._drive_enable()
        key = (counts, enable)
        if key == self._last_out and not force:
            return
        interval = self.params.emulator.record_interval_s
        enable_changed = self._last_out is None or enable != self._last_out[1]
        if not force and not enable_changed and cause == "RPDO" and now < self._out_record_due:
            self._out_record_pending = cause  # record the latest value when the interval ends
            return
        if force and key == self._last_out:
            self._out_record_pending = None
            return
        self._last_out = key
        self._out_record_pending = None
        self._out_record_due = now + interval
        self.record.put(
            now,
            "outputs",
            flush=cause != "RPDO",
            cause=cause,
            ao_counts=list(counts),
            ao_v=[round(n / self.params.output_counts_per_v, 6) for n in counts],
            drive_enable=enable,
            nmt_state=c.state_name(self.state),
        )

    # --- PDOs --------------------------------------------------------------------------------------
    def _mapping(self, map_index: int) -> list[tuple[int, int, int]]:
        n = self.od[(map_index, 0)]
        return [c.parse_map_entry(self.od[(map_index, s)]) for s in range(1, n + 1)]

    def _on_rpdo(self, n: int, data: bytes, now: float) -> None:
        self.counters["rpdo_rx"] += 1
        if self.state != c.STATE_OPERATIONAL or self.comm_error:
            self.counters["rpdo_ignored"] += 1
            return
        mapping = self._mapping(c.OD_RPDO_MAP + n)
        need = sum(bits for _, _, bits in mapping) // 8
        if len(data) < need:
            self._emcy(c.EMCY_PDO_LENGTH, now)
            return
        tt = self.od[(c.OD_RPDO_COMM + n, 2)]
        if tt <= c.TT_SYNC_MAX:
            self._rpdo_pending.append((n, data))
            return
        self._store_rpdo(mapping, data)
        self._drive_outputs(now, "RPDO")

    def _store_rpdo(self, mapping, data: bytes) -> None:
        pos = 0
        for index, sub, bits in mapping:
            size = bits // 8
            e = self.od.entries[(index, sub)]
            e.value = int.from_bytes(data[pos : pos + size], "little", signed=e.signed)
            pos += size

    def _pack_tpdo(self, n: int) -> bytes:
        out = bytearray()
        for index, sub, bits in self._mapping(c.OD_TPDO_MAP + n):
            e = self.od.entries[(index, sub)]
            out += e.value.to_bytes(bits // 8, "little", signed=e.signed)
        return bytes(out)

    def _sample_inputs(self) -> bool:
        """Read the card behind the bridge into 6401h. False if the card did not answer."""
        volts = self._ai_v
        if self.sim is not None and self._held_volts is not None and not self._outputs_pending:
            volts = self._held_volts  # lockstep: this cycle's sample, taken by an SDO read
        elif self.sim is not None:
            if self._lockstep and self._outputs_pending:
                try:
                    self.sim.write(self._sim_units, self._sim_enable, 0.0)
                except Exception:  # noqa: BLE001
                    self.sim.safe()
                self._outputs_pending = False
            try:
                volts = self.sim.read(0.0).volts.tolist()
            except Exception:  # noqa: BLE001 - a card fault: no sample, no TPDO
                return False
        self._held_volts = None
        k = self.params.input_counts_per_v
        for s in range(1, min(self._n_ai, len(volts)) + 1):
            self.od[(c.OD_ANALOG_INPUT_16, s)] = c.volts_to_counts(volts[s - 1], k)
        return True

    def _sample_for_sdo(self) -> None:
        """6401h read by SDO, in pre-operational or operational: the inputs as they are now. In
        lockstep the sample is this cycle's and the next SYNC reuses it (simulated time only
        advances with the cycle's write)."""
        if self.sim is None or self._held_volts is not None:
            return
        if self._lockstep:
            if self._outputs_pending:
                return  # the next SYNC applies the outputs first; keep 6401h as sampled
            try:
                volts = self.sim.read(0.0).volts.tolist()
            except Exception:  # noqa: BLE001 - a card fault: 6401h keeps its last value
                return
            self._sample_inputs_from(volts)
            self._held_volts = volts
            return
        self._sample_inputs()

    def _sample_inputs_from(self, volts: list[float]) -> None:
        k = self.params.input_counts_per_v
        for s in range(1, min(self._n_ai, len(volts)) + 1):
            self.od[(c.OD_ANALOG_INPUT_16, s)] = c.volts_to_counts(volts[s - 1], k)

    def _transmit_tpdo(self, n: int, now: float) -> None:
        cob = self.od[(c.OD_TPDO_COMM + n, 1)]
        data = self._pack_tpdo(n)
        if self._drop_tpdo is None or self._drop_tpdo > 0:
            if self._drop_tpdo:
                self._drop_tpdo -= 1
            self.counters["tpdo_dropped"] += 1
            return
        if self._send(cob & 0x7FF, data, now):
            self.counters["tpdo_tx"] += 1
            self._tpdo_last[n] = data

    def _on_sync(self, now: float) -> None:
        self.counters["syncs"] += 1
        for n, data in self._rpdo_pending:
            self._store_rpdo(self._mapping(c.OD_RPDO_MAP + n), data)
        if self._rpdo_pending:
            self._rpdo_pending.clear()
            self._drive_outputs(now, "RPDO")
        due = []
        for n in range(4):
            cob = self.od[(c.OD_TPDO_COMM + n, 1)]
            tt = self.od[(c.OD_TPDO_COMM + n, 2)]
            if cob & c.PDO_COB_INVALID or tt > c.TT_SYNC_MAX:
                continue
            self._tpdo_count[n] += 1
            if tt == c.TT_SYNC_ACYCLIC or self._tpdo_count[n] >= tt:
                self._tpdo_count[n] = 0
                due.append((n, tt))
        if not due:
            return
        if not self._sample_inputs():
            return
        start = now + self.params.emulator.processing_delay_s  # firmware: SYNC seen → TPDO queued
        for n, tt in due:
            if tt == c.TT_SYNC_ACYCLIC and self._pack_tpdo(n) == self._tpdo_last[n]:
                continue
            self._transmit_tpdo(n, start)

    def _event_timer_active(self, n: int) -> bool:
        """An asynchronous TPDO (254/255) with an event timer (1800h+n sub 5 ≠ 0)."""
        return (
            not self.od[(c.OD_TPDO_COMM + n, 1)] & c.PDO_COB_INVALID
            and self.od[(c.OD_TPDO_COMM + n, 2)] >= c.TT_EVENT_MANUFACTURER
            and self.od[(c.OD_TPDO_COMM + n, 5)] != 0
        )

    def _restart_event_timers(self, now: float) -> None:
        for n in range(4):
            self._tpdo_event_next[n] = now + self.od[(c.OD_TPDO_COMM + n, 5)] / 1000.0

    def _tpdo_event_timer(self, n: int, now: float) -> None:
        if not self._event_timer_active(n) or now < self._tpdo_event_next[n]:
            return
        period = self.od[(c.OD_TPDO_COMM + n, 5)] / 1000.0
        # on a fixed grid (no drift from late wake-ups); a timer more than a period behind restarts
        nxt = self._tpdo_event_next[n] + period
        self._tpdo_event_next[n] = nxt if nxt > now else now + period
        if self._sample_inputs():
            self._transmit_tpdo(n, now)

    # --- SDO server ------------------------------------------------------------------------------
    def _on_sdo(self, data: bytes, now: float) -> None:
        self.counters["sdo"] += 1
        rsp = c.SDO_SERVER_TX_BASE + self.node_id
        index = data[1] | (data[2] << 8) if len(data) >= 4 else 0
        sub = data[3] if len(data) >= 4 else 0
        try:
            req = c.parse_sdo_request(data)
        except c.FrameError:
            self._send(rsp, c.sdo_abort(index, sub, c.ABORT_COMMAND), now)
            return
        if req.kind == "abort":
            return
        entry = self.od.entries.get((req.index, req.sub))
        if entry is None:
            code = c.ABORT_NO_SUBINDEX if req.index in self.od.indices else c.ABORT_NO_OBJECT
            self._send(rsp, c.sdo_abort(req.index, req.sub, code), now)
            return
        if req.kind == "upload":
            if req.index == c.OD_ANALOG_INPUT_16 and req.sub >= 1:
                self._sample_for_sdo()
            raw = entry.value.to_bytes(entry.size, "little", signed=entry.signed)
            self._send(rsp, c.sdo_upload_response(req.index, req.sub, raw), now)
            return
        if entry.access != "rw":
            self._send(rsp, c.sdo_abort(req.index, req.sub, c.ABORT_READ_ONLY), now)
            return
        assert req.data is not None
        if len(req.data) != entry.size:
            self._send(rsp, c.sdo_abort(req.index, req.sub, c.ABORT_TYPE_LENGTH), now)
            return
        value = int.from_bytes(req.data, "little", signed=entry.signed)
        code = self._check_write(req.index, req.sub, value)
        if code:
            self._send(rsp, c.sdo_abort(req.index, req.sub, code), now)
            return
        entry.value = value
        if self.record is not None:
            self.record.put(now, "sdo_download", index=f"{req.index:04X}h", sub=req.sub, value=value)
        self._after_write(req.index, req.sub, now)
        self._send(rsp, c.sdo_download_response(req.index, req.sub), now)

    def _check_write(self, index: int, sub: int, value: int) -> int:
        """Abort code refusing the write, or 0."""
        od = self.od
        if index == c.OD_COB_ID_SYNC:
            return c.ABORT_VALUE_RANGE if value & 0x4000_0000 or value & 0x1FFF_F800 else 0
        if index == c.OD_CONSUMER_HEARTBEAT:
            node, ms = c.parse_consumer_heartbeat_entry(value)
            if value >> 24:
                return c.ABORT_VALUE_RANGE
            for s in range(1, 5):
                if s != sub and node and ms:
                    other_node, other_ms = c.parse_consumer_heartbeat_entry(od[(index, s)])
                    if other_node == node and other_ms:
                        return c.ABORT_INCOMPATIBLE
            return 0
        if index == c.OD_ERROR_BEHAVIOR:
            return 0 if value in (0, 1, 2) else c.ABORT_VALUE_RANGE
        if index == c.OD_AO_ERROR_MODE:
            return 0 if value in (0, 1) else c.ABORT_VALUE_RANGE
        is_rpdo = c.OD_RPDO_COMM <= index < c.OD_RPDO_COMM + 4 or c.OD_RPDO_MAP <= index < c.OD_RPDO_MAP + 4
        is_tpdo = c.OD_TPDO_COMM <= index < c.OD_TPDO_COMM + 4 or c.OD_TPDO_MAP <= index < c.OD_TPDO_MAP + 4
        if not (is_rpdo or is_tpdo):
            return 0
        n = index & 0x3
        comm = (c.OD_RPDO_COMM if is_rpdo else c.OD_TPDO_COMM) + n
        cob_now = od[(comm, 1)]
        if index == comm and sub == 1:
            if value & 0x3FFF_F800:
                return c.ABORT_VALUE_RANGE  # 29-bit ids are not supported
            new_valid = not value & c.PDO_COB_INVALID
            if (
                new_valid
                and c.is_restricted_can_id(value & 0x7FF)
                and (value & 0x7FF) != ((c.RPDO_BASE if is_rpdo else c.TPDO_BASE)[n] + self.node_id)
            ):
                return c.ABORT_VALUE_RANGE
            if new_valid and not cob_now & c.PDO_COB_INVALID and (value & 0x7FF) != (cob_now & 0x7FF):
                return c.ABORT_VALUE_RANGE  # the id of a valid PDO cannot change
            return 0
        if index == comm and sub == 2:
            ok = value <= c.TT_SYNC_MAX or value in (c.TT_EVENT_MANUFACTURER, c.TT_EVENT_PROFILE)
            return 0 if ok else c.ABORT_VALUE_RANGE
        if index == comm:
            return 0
        # mapping parameter
        if not cob_now & c.PDO_COB_INVALID:
            return c.ABORT_UNSUPPORTED_ACCESS  # destroy the PDO (COB-ID bit 31) before remapping
        allowed = _RX_OBJECTS if is_rpdo else _TX_OBJECTS
        if sub == 0:
            if value > 8:
                return c.ABORT_VALUE_RANGE
            total = 0
            for s in range(1, value + 1):
                code = self._check_map_entry(od[(index, s)], allowed)
                if code:
                    return code
                total += od[(index, s)] & 0xFF
            return c.ABORT_PDO_LENGTH if total > 64 else 0
        if od[(index, 0)] != 0:
            return c.ABORT_UNSUPPORTED_ACCESS  # set sub 0 to 0 before changing the entries
        return self._check_map_entry(value, allowed) if value else 0

    def _check_map_entry(self, value: int, allowed: tuple[int, ...]) -> int:
        index, sub, bits = c.parse_map_entry(value)
        entry = self.od.entries.get((index, sub))
        if index not in allowed or entry is None or sub == 0:
            return c.ABORT_NOT_MAPPABLE
        return 0 if bits == 8 * entry.size else c.ABORT_INCOMPATIBLE

    def _after_write(self, index: int, sub: int, now: float) -> None:
        if index == c.OD_PRODUCER_HEARTBEAT:
            self._hb_next = now + self._hb_period_s()
        elif index == c.OD_CONSUMER_HEARTBEAT:
            self._load_consumer(sub)
        elif index in (c.OD_GUARD_TIME, c.OD_LIFE_TIME_FACTOR) and value_is_zero(self.od, index):
            self._life.armed = False
        elif c.OD_TPDO_COMM <= index < c.OD_TPDO_COMM + 4:
            self._tpdo_count[index & 3] = 0
            self._tpdo_last[index & 3] = None
            self._tpdo_event_next[index & 3] = now + self.od[(index, 5)] / 1000.0
        elif index in (c.OD_ANALOG_OUTPUT_16, c.OD_DIGITAL_OUTPUT_8):
            self._drive_outputs(now, "SDO")

    # --- faults ------------------------------------------------------------------------------------
    def _do_commands(self, now: float) -> None:
        while True:
            try:
                op, kind, fields = self._commands.get_nowait()
            except queue.Empty:
                return
            if self.record is not None:
                self.record.put(now, "fault", flush=True, op=op, kind=kind, **fields)
            if op == "clear":
                self._hb_stopped = False
                self._drop_tpdo = 0
                self._err_burst.clear()
                self._err_count = 0
                if self._bus_off:
                    self._bus_off = False
                    self._raw_error_frame(c.CAN_ERR_RESTARTED, bytes(8), now)
                    self._emcy(c.EMCY_BUS_OFF_RECOVERED, now)
            elif kind == "stop_heartbeat":
                self._hb_stopped = True
            elif kind == "drop_tpdo":
                self._drop_tpdo = fields.get("count")
            elif kind == "error_frames":
                count = fields.get("count") or 40
                interval = float(fields.get("interval_s", 0.0005))
                self._err_burst = [now + i * interval for i in range(count)]
            elif kind == "bus_off":
                ec, data = c.error_frame_bus_off()
                self._raw_error_frame(ec, data, now)
                self._bus_off = True


class ControlServer:
    """JSON-lines control of an emulator over a Unix stream socket (one request → one reply line).

    Requests: ``{"cmd": "inject", "kind": "drop_tpdo", "count": 3}``, ``{"cmd": "clear"}``,
    ``{"cmd": "status"}``, ``{"cmd": "od", "index": 6145, "sub": 2}``, ``{"cmd": "shutdown"}``.
    Replies: ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``.
    """

    def __init__(self, emulator: BridgeEmulator, path: str | os.PathLike, on_shutdown=None):
        self.emulator = emulator
        self.path = str(path)
        self._on_shutdown = on_shutdown
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.bind(self.path)
        self._sock.listen(4)
        self._sock.settimeout(0.2)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="canbridge emulator control", daemon=True)

    def start(self) -> "ControlServer":
        self._thread.start()
        return self

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except (TimeoutError, socket.timeout):
                continue
            except OSError:
                return
            threading.Thread(target=self._client, args=(conn,), daemon=True).start()

    def _client(self, conn: socket.socket) -> None:
        with conn, conn.makefile("rw", encoding="utf-8") as f:
            for line in f:
                line = line.strip()
                if not line:
                    continue
                reply = self.handle(line)
                f.write(json.dumps(reply) + "\n")
                f.flush()

    def handle(self, line: str) -> dict:
        """One request line → the reply object."""
        try:
            req = json.loads(line)
        except json.JSONDecodeError as exc:
            return {"ok": False, "error": f"not JSON: {exc}"}
        if not isinstance(req, dict) or "cmd" not in req:
            return {"ok": False, "error": "expected an object with a 'cmd' key"}
        cmd = req.pop("cmd")
        try:
            if cmd == "inject":
                kind = req.pop("kind", None)
                self.emulator.inject(kind, **req)
                return {"ok": True}
            if cmd == "clear":
                self.emulator.clear_faults()
                return {"ok": True}
            if cmd == "status":
                return {"ok": True, **self.emulator.snapshot()}
            if cmd == "od":
                return {"ok": True, "value": self.emulator.od_value(int(req["index"]), int(req["sub"]))}
            if cmd == "shutdown":
                if self._on_shutdown is not None:
                    self._on_shutdown()
                return {"ok": True}
        except KeyError as exc:
            return {"ok": False, "error": f"no such entry or missing field: {exc}"}
        except (ValueError, TypeError) as exc:
            return {"ok": False, "error": str(exc)}
        return {"ok": False, "error": f"unknown cmd {cmd!r}: expected inject, clear, status, od, shutdown"}

    def stop(self) -> None:
        self._stop.set()
        try:
            self._sock.close()
        finally:
            try:
                os.unlink(self.path)
            except OSError:
                pass


def control_request(path: str | os.PathLike, request: dict, timeout_s: float = 5.0) -> dict:
    """Send one request to a :class:`ControlServer` and return its reply (client helper)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(path))
        s.sendall((json.dumps(request) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)
