"""AD512 card emulator on a pseudo-terminal: the protocol, the link's timing, the simulated rig, faults.

``Ad512Emulator(link_path, params, ...)`` opens a pty (``os.openpty``, slave in raw mode) and makes
``link_path`` a symlink to its slave device, so the host driver opens it like a serial port.
Behind it: the firmware model (sepa.drivers.emulators.ad512_device) and, by default, the simulated rig
(``sepa.drivers.sim.SimDriver`` in real time, robot ``sepa.robots.rig()``) wired to the card:

    D/A codes → volts → card units → SimDriver.write(units, drive_enable)   (DO bit drive_enable_bit)
    SimDriver.read().volts (AI0…AI7) → A/D fields of each channel's range

A pty has no baud rate, so every request is processed when its last byte would have arrived
and every reply is written when its last byte would have been delivered, per the configured
link (sepa.drivers.ad512.link_model): rates a real link could not sustain are not flattered. The
emulator's own processing time (the simulation step) adds to the modelled turnaround, never
replaces it.

Faults (``inject(kind, **fields)`` from Python — thread-safe, applied before it returns — or JSON
lines on the ``fault_socket`` control channel, see FAULT_HELP) and what the emulator saw go to a
JSON-lines record (``record_path``): one object per line with ``t_s`` (time.monotonic(), the
clock the host driver uses too) and ``event``. Events: ``start``, ``outputs`` (every change of
the latched D/A codes / DO port: ``ao``, ``do``, ``drive_enable``, ``cause``), ``watchdog``
(``deadline_s``, ``last_request_t_s``, ``timeout_ms``), ``estop``, ``armed``, ``configured``,
``duplicate``, ``nak``, ``crc_error``, ``fault``, ``dropped``, ``disconnect``, ``reconnect``,
``stats`` (every ``stats_every_s`` and at stop: frame counts, CRC errors, watchdog trips, …),
``stop``.
"""

from __future__ import annotations

import heapq
import json
import math
import os
import random
import select
import socket
import threading
import time
import tty
from collections import deque
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter

from sepa.drivers.ad512.codes import RANGE_NAMES, dac_code_to_units
from sepa.drivers.ad512.link_model import LinkModel
from sepa.drivers.ad512.params import CARD_N_AO, Ad512Params
from sepa.drivers.ad512.protocol import ESTOP_DI_BIT, FRAME_GAP_S, FrameDecoder, frame_length, request_plausible
from sepa.drivers.emulators.ad512_device import Ad512Device


# --- fault commands ------------------------------------------------------------------------------
class _Cmd(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class DropCommand(_Cmd):
    """Lose the next ``count`` frames in one direction (a reply lost: the card executed the request)."""

    kind: Literal["drop"]
    direction: Literal["request", "reply"] = "reply"
    count: int = Field(1, ge=1, le=1_000_000)


class CorruptCommand(_Cmd):
    """Flip one bit in the next ``count`` frames in one direction (the receiver sees a CRC error)."""

    kind: Literal["corrupt"]
    direction: Literal["request", "reply"] = "reply"
    count: int = Field(1, ge=1, le=1_000_000)


class DelayCommand(_Cmd):
    """Deliver the next ``count`` replies ``delay_s`` late (count 0: every reply until ``clear``)."""

    kind: Literal["delay"]
    delay_s: float = Field(gt=0, le=600)
    count: int = Field(1, ge=0, le=1_000_000)


class GarbageCommand(_Cmd):
    """Send ``n_bytes`` random bytes (seeded) just before the next reply."""

    kind: Literal["garbage"]
    n_bytes: int = Field(32, ge=1, le=4096)


class StaleCommand(_Cmd):
    """The next ``count`` cycles repeat the previous sample and counter (a firmware fault)."""

    kind: Literal["stale"]
    count: int = Field(1, ge=1, le=1_000_000)


class DisconnectCommand(_Cmd):
    """Unplug: close the pty master and remove the symlink (the host sees EOF/EIO)."""

    kind: Literal["disconnect"]


class ReconnectCommand(_Cmd):
    """Plug in again: a new pty behind the same symlink; ``reset_device`` models a power cycle."""

    kind: Literal["reconnect"]
    reset_device: bool = False


class EstopOpenCommand(_Cmd):
    """Open the emergency-stop chain (DI bit 7 reads 0)."""

    kind: Literal["estop_open"]


class EstopCloseCommand(_Cmd):
    """Close the emergency-stop chain again (the card stays latched until re-armed)."""

    kind: Literal["estop_close"]


class ClearCommand(_Cmd):
    """Cancel pending drop/corrupt/delay/garbage/stale faults."""

    kind: Literal["clear"]


FaultCommand = Annotated[
    Union[
        DropCommand,
        CorruptCommand,
        DelayCommand,
        GarbageCommand,
        StaleCommand,
        DisconnectCommand,
        ReconnectCommand,
        EstopOpenCommand,
        EstopCloseCommand,
        ClearCommand,
    ],
    Field(discriminator="kind"),
]
_FAULT_ADAPTER: TypeAdapter = TypeAdapter(FaultCommand)
FAULT_KINDS = (
    "drop",
    "corrupt",
    "delay",
    "garbage",
    "stale",
    "disconnect",
    "reconnect",
    "estop_open",
    "estop_close",
    "clear",
)
FAULT_HELP = (
    'control channel: one JSON object per line, answered by one line. {"cmd": "inject", "kind": KIND, ...fields} '
    '(kinds: drop/corrupt [direction request|reply, count], delay [delay_s, count; 0 = until clear], '
    'garbage [n_bytes], stale [count], disconnect, reconnect [reset_device], estop_open, estop_close, clear); '
    '{"cmd": "stats"}.'
)


def parse_fault(data: dict):
    """Validate a fault command (``kind`` plus its fields). Raises pydantic.ValidationError."""
    return _FAULT_ADAPTER.validate_python(data)


# --- what is wired to the card -----------------------------------------------------------------------
class SimBackplane:
    """The simulated rig behind the card (sepa.drivers.sim.SimDriver, real-time time base).

    D/A channel i drives the simulator's analog output i; DO bit ``drive_enable_bit`` is the
    amplifiers' enable; the simulator's eight input voltages are AI0…AI7; DI bit 7 is the e-stop
    chain (``set_estop``).
    """

    def __init__(self, sim_params=None, robot=None, drive_enable_bit: int = 0):
        import numpy as np

        from sepa.drivers.sim import SimDriver, SimParams
        from sepa.robots import rig

        params = (sim_params or SimParams()).model_copy(update={"time_base": "realtime"})
        robot = robot if robot is not None else rig()
        self.sim = SimDriver(params, robot, 1000.0, card_watchdog=False)  # the card has its own
        n = self.sim.n_analog_outputs
        if n > CARD_N_AO:
            raise ValueError(f"robot {robot.kind!r} has {n} motors; the AD512 card has {CARD_N_AO} D/A outputs")
        self._n = n
        self._np = np
        self._enable_mask = 1 << drive_enable_bit
        self._estop_open = False
        self.sim.open()

    def apply_outputs(self, ao_codes: list[int], do_port: int) -> None:
        units = self._np.array([dac_code_to_units(c) for c in ao_codes[: self._n]])
        self.sim.write(units, bool(do_port & self._enable_mask), 0.0)

    def sample_volts(self) -> list[float]:
        return self.sim.read(0.0).volts.tolist()

    def digital_inputs(self) -> int:
        return 0 if self._estop_open else 1 << ESTOP_DI_BIT

    def set_estop(self, open_: bool) -> None:
        self._estop_open = bool(open_)

    def idle(self) -> None:
        """Advance the plant to now (keeps each integration interval short while no request comes)."""
        self.sim.read(0.0)


# --- record ------------------------------------------------------------------------------------------------
class RecordWriter:
    """JSON lines, one per event, line-buffered (a reader sees each event as soon as it happens)."""

    def __init__(self, path: str | None):
        self.path = path
        self._f = open(path, "w", buffering=1, encoding="utf-8") if path else None

    def put(self, event: str, t_s: float, **fields) -> None:
        if self._f is not None:
            self._f.write(json.dumps({"t_s": t_s, "event": event, **fields}, separators=(",", ":")) + "\n")

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def read_record(path: str) -> list[dict]:
    """Every complete line of a record file (a line still being written is skipped)."""
    out = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            if line.endswith("\n"):
                out.append(json.loads(line))
    return out


# --- the emulator ----------------------------------------------------------------------------------------------
class Ad512Emulator:
    """Serves the AD512 protocol on a pty at ``link_path``; see the module docstring.

    ``params``: the link timing and wiring (``Ad512Params``; the same section the host uses);
    ``sim_params``/``robot``: the simulated rig (default SimParams(), sepa.robots.rig());
    ``backplane``: anything else wired to the card instead (device.Backplane, plus ``set_estop(open)``
    for the e-stop faults and optionally ``idle()``, called every ``idle_tick_s`` without requests).
    Use ``start()``/``stop()`` (a thread of this process) or ``run()`` (blocking, for a process).
    """

    def __init__(
        self,
        link_path: str,
        params: Ad512Params | None = None,
        *,
        sim_params=None,
        robot=None,
        backplane=None,
        record_path: str | None = None,
        fault_socket: str | None = None,
        seed: int = 0,
        stats_every_s: float = 1.0,
        idle_tick_s: float = 0.01,
    ):
        self.link_path = os.path.abspath(link_path)
        self.params = params or Ad512Params()
        self.link = LinkModel(self.params.link)
        self.backplane = (
            backplane if backplane is not None else SimBackplane(sim_params, robot, self.params.drive_enable_bit)
        )
        self._enable_mask = 1 << self.params.drive_enable_bit
        self.record = RecordWriter(record_path)
        self.outputs_history: deque = deque(maxlen=100_000)  # (t_s, ao, do, cause)
        self.watchdog_events: list[dict] = []
        self.device = Ad512Device(self.backplane, events=self._device_event)
        self._rng = random.Random(seed)
        self._decoder = FrameDecoder(plausible=request_plausible)
        self._heap: list = []
        self._heap_n = 0
        self._stats_every_s = stats_every_s
        self._idle_tick_s = idle_tick_s
        self.counts = {
            "rx_bytes": 0,
            "tx_frames": 0,
            "tx_bytes": 0,
            "tx_overflow_bytes": 0,
            "dropped_requests": 0,
            "dropped_replies": 0,
            "corrupted_requests": 0,
            "corrupted_replies": 0,
            "delayed_replies": 0,
            "garbage_bytes": 0,
            "disconnects": 0,
            "reconnects": 0,
            "faults": 0,
        }
        self._drop = {"request": 0, "reply": 0}
        self._corrupt = {"request": 0, "reply": 0}
        self._delay_s = 0.0
        self._delay_left = 0
        self._garbage = b""
        self._master = -1
        self._slave = -1
        self.pty_name = ""
        self._cmds: deque = deque()
        self._wake_r = self._wake_w = -1
        self._thread: threading.Thread | None = None
        self._loop_thread_id: int | None = None
        self._stop = False
        self._stopped = False
        self._ctl_path = os.path.abspath(fault_socket) if fault_socket else None
        self._ctl: socket.socket | None = None
        self._ctl_clients: dict[socket.socket, bytearray] = {}
        self._crc_seen = 0
        self._last_rx_s = -math.inf
        #: a partial request is abandoned after this much silence (FRAME_GAP_S or 4 byte times), s
        self._gap_s = max(FRAME_GAP_S, 4 * self.link.byte_s)

    # --- lifecycle --------------------------------------------------------------------------------------------
    def start(self) -> "Ad512Emulator":
        """Open the pty (the symlink exists when this returns) and serve from a thread."""
        self._setup()
        self._thread = threading.Thread(target=self._serve, name="ad512-emulator", daemon=True)
        self._thread.start()
        return self

    def run(self, on_ready=None) -> None:
        """Open the pty and serve in this thread until stop() (e.g. from a signal handler).
        ``on_ready()`` is called once the symlink exists."""
        self._setup()
        try:
            if on_ready is not None:
                on_ready()
            self._serve()
        finally:
            self._teardown()

    def stop(self) -> None:
        """Stop serving, remove the symlink, write the final stats. Idempotent."""
        self._stop = True
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
            self._teardown()

    def __enter__(self) -> "Ad512Emulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _setup(self) -> None:
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._open_pty()
        if self._ctl_path:
            self._open_control()
        now = time.monotonic()
        self.record.put(
            "start",
            now,
            link=self.params.link.model_dump(),
            pty=self.pty_name,
            link_path=self.link_path,
            watchdog_default_ms=self.params.watchdog_timeout_ms,
            drive_enable_bit=self.params.drive_enable_bit,
        )

    def _teardown(self) -> None:
        if self._stopped:
            return
        self._stopped = True
        now = time.monotonic()
        self.record.put("stats", now, **self.stats())
        self.record.put("stop", now)
        self._close_pty()
        if self._ctl is not None:
            for c in list(self._ctl_clients):
                c.close()
            self._ctl.close()
            self._ctl = None
            try:
                os.unlink(self._ctl_path)
            except OSError:
                pass
        wake, self._wake_r, self._wake_w = (self._wake_r, self._wake_w), -1, -1
        for fd in wake:
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.record.close()

    def _open_pty(self) -> None:
        if os.path.lexists(self.link_path) and not os.path.islink(self.link_path):
            raise FileExistsError(f"--pty-link {self.link_path} exists and is not a symlink: refusing to replace it")
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing, no CR/LF translation
        os.set_blocking(master, False)
        self._master, self._slave = master, slave  # the emulator keeps a slave open: no EIO between host opens
        self.pty_name = os.ttyname(slave)
        tmp = f"{self.link_path}.{os.getpid()}.tmp"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(self.pty_name, tmp)
        os.replace(tmp, self.link_path)
        self.link.reset()
        self._decoder.reset()

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = -1
        try:
            if os.path.islink(self.link_path) and os.readlink(self.link_path) == self.pty_name:
                os.unlink(self.link_path)
        except OSError:
            pass

    def _open_control(self) -> None:
        path = self._ctl_path
        if os.path.lexists(path):
            import stat

            if not stat.S_ISSOCK(os.lstat(path).st_mode):
                raise FileExistsError(f"--fault-socket {path} exists and is not a socket: refusing to replace it")
            os.unlink(path)
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(path)
        s.listen(4)
        s.setblocking(False)
        self._ctl = s

    # --- public API ---------------------------------------------------------------------------------------------
    def inject(self, kind: str, **fields) -> dict:
        """Inject a fault now (validated; applied before this returns). Returns it as a dict.

        Raises pydantic.ValidationError naming a bad kind or field.
        """
        cmd = parse_fault({"kind": kind, **fields})
        if self._thread is None or threading.get_ident() == self._loop_thread_id:
            self._apply(cmd, time.monotonic())
            return cmd.model_dump()
        done = threading.Event()
        failed: list[BaseException] = []
        self._cmds.append((cmd, done, failed))
        self._wake()
        if not done.wait(10.0):
            raise TimeoutError("the emulator loop did not apply the fault within 10 s")
        if failed:
            raise failed[0]
        return cmd.model_dump()

    def stats(self) -> dict:
        """Counts and state so far (frames, CRC errors, duplicates, watchdog trips, outputs, …)."""
        d, dec = self.device, self._decoder
        out = dict(self.counts)
        out.update(d.counts)
        out.update(
            rx_frames=dec.frames,
            rx_crc_errors=dec.crc_errors,
            rx_resyncs=dec.resyncs,
            rx_discarded_bytes=dec.discarded_bytes,
            ao=list(d.ao),
            do=d.do,
            drive_enable=bool(d.do & self._enable_mask),
            armed=d.armed,
            watchdog_timeout_ms=d.timeout_ms,
            wdog_latched=d.wdog_latched,
            estop_open=d.estop_open,
            estop_latched=d.estop_latched,
            configured=d.configured,
            ranges=[RANGE_NAMES[c] for c in d.ranges],
            config_checksum=d.checksum,
            sample_counter=d.counter,
        )
        return out

    # --- the loop --------------------------------------------------------------------------------------------------
    def _wake(self) -> None:
        if self._wake_w >= 0:
            try:
                os.write(self._wake_w, b"x")
            except OSError:
                pass

    def _push(self, t_s: float, kind: str, data) -> None:
        self._heap_n += 1
        heapq.heappush(self._heap, (t_s, self._heap_n, kind, data))

    def _serve(self) -> None:
        try:
            self._serve_loop()
        except BaseException as exc:
            self.record.put("error", time.monotonic(), error=repr(exc))
            raise

    def _serve_loop(self) -> None:
        self._loop_thread_id = threading.get_ident()
        next_stats = time.monotonic() + self._stats_every_s
        next_idle = time.monotonic() + self._idle_tick_s
        idle = getattr(self.backplane, "idle", None)
        while not self._stop:
            now = time.monotonic()
            t_next = min(
                self._heap[0][0] if self._heap else math.inf,
                self.device.next_deadline_s(),
                next_stats,
                next_idle if idle else math.inf,
            )
            rlist = [self._wake_r]
            if self._master >= 0:
                rlist.append(self._master)
            if self._ctl is not None:
                rlist.append(self._ctl)
                rlist.extend(self._ctl_clients)
            try:
                ready = select.select(rlist, [], [], max(0.0, min(t_next - now, 0.5)))[0]
            except InterruptedError:
                continue
            now = time.monotonic()
            if self._wake_r in ready:
                try:
                    os.read(self._wake_r, 4096)
                except OSError:
                    pass
            while self._cmds:  # faults first: they were injected before any later request
                cmd, done, failed = self._cmds.popleft()
                try:
                    self._apply(cmd, now)
                except Exception as exc:  # noqa: BLE001 - reported to the caller of inject()
                    failed.append(exc)
                done.set()
            if self._ctl is not None:
                self._serve_control(ready, now)
            if self._master >= 0 and self._master in ready:
                self._receive(now)
            handled = self._run_due()
            now = time.monotonic()
            self.device.poll(now)
            if idle is not None:
                if handled:
                    next_idle = now + self._idle_tick_s
                elif now >= next_idle:
                    idle()
                    next_idle = now + self._idle_tick_s
            if now >= next_stats:
                self.record.put("stats", now, **self.stats())
                next_stats = now + self._stats_every_s

    def _run_due(self) -> bool:
        handled = False
        heap = self._heap
        while heap and heap[0][0] <= time.monotonic():
            t_e, _, kind, data = heapq.heappop(heap)
            self.device.poll(t_e)  # a deadline before this event fires first
            if kind == "process":
                self._process(data, t_e)
                handled = True
            else:
                self._deliver(data)
        return handled

    def _receive(self, now: float) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return  # no slave side open right now; nothing was sent
        if not data:
            return
        self.counts["rx_bytes"] += len(data)
        if self._corrupt["request"] > 0:
            self._corrupt["request"] -= 1
            self.counts["corrupted_requests"] += 1
            data = data[:-1] + bytes((data[-1] ^ 0x10,))
            self.record.put("fault", now, applied="corrupt", direction="request")
        dec = self._decoder
        if dec.pending and now - self._last_rx_s > self._gap_s:
            dec.reset()  # a partial frame followed by silence: abandoned (§3.4)
            self.record.put("resync", now, reason="inter-byte gap")
        self._last_rx_s = now
        frames = dec.feed(data)
        if dec.crc_errors != self._crc_seen:
            self.record.put("crc_error", now, direction="request", total=dec.crc_errors)
            self._crc_seen = dec.crc_errors
        for f in frames:
            t_end = self.link.request_received_s(now, frame_length(len(f.payload)))
            if self._drop["request"] > 0:
                self._drop["request"] -= 1
                self.counts["dropped_requests"] += 1
                self.record.put("dropped", now, direction="request", seq=f.seq, type=f.mtype)
                continue
            self._push(t_end, "process", f)

    def _process(self, frame, t_s: float) -> None:
        try:
            reply = self.device.handle(frame, t_s)
        except Exception as exc:  # noqa: BLE001 - a simulator fault: the card does not answer
            self.device.counts["backplane_errors"] += 1
            self.record.put("backplane_error", t_s, error=str(exc))
            return
        t_ready = max(t_s + self.link.turnaround_s, time.monotonic())
        if self._drop["reply"] > 0:
            self._drop["reply"] -= 1
            self.counts["dropped_replies"] += 1
            self.record.put("dropped", t_s, direction="reply", seq=frame.seq, type=frame.mtype)
            return
        if self._corrupt["reply"] > 0:
            self._corrupt["reply"] -= 1
            self.counts["corrupted_replies"] += 1
            i = len(reply) // 2
            reply = reply[:i] + bytes((reply[i] ^ 0x04,)) + reply[i + 1 :]
        if self._garbage:
            reply = self._garbage + reply
            self._garbage = b""
        t_del = self.link.reply_delivered_s(t_ready, len(reply))
        if self._delay_left != 0:
            t_del += self._delay_s
            self.counts["delayed_replies"] += 1
            if self._delay_left > 0:
                self._delay_left -= 1
        self._push(t_del, "deliver", reply)

    def _deliver(self, data: bytes) -> None:
        if self._master < 0:
            return  # unplugged: the bytes go nowhere
        try:
            n = os.write(self._master, data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:
            return
        self.counts["tx_frames"] += 1
        self.counts["tx_bytes"] += n
        if n < len(data):  # the host is not reading: a UART would lose these too
            self.counts["tx_overflow_bytes"] += len(data) - n

    def _device_event(self, name: str, t_s: float, **fields) -> None:
        if name == "outputs":
            fields["drive_enable"] = bool(fields["do"] & self._enable_mask)
            fields["t_real_s"] = time.monotonic()
            self.outputs_history.append((t_s, tuple(fields["ao"]), fields["do"], fields["cause"]))
        elif name == "watchdog":
            fields["t_real_s"] = time.monotonic()
            self.watchdog_events.append({"t_s": t_s, **fields})
        self.record.put(name, t_s, **fields)

    # --- faults ------------------------------------------------------------------------------------------------------
    def _apply(self, cmd, now: float) -> None:
        self.counts["faults"] += 1
        self.record.put("fault", now, **cmd.model_dump())
        k = cmd.kind
        if k in ("drop", "corrupt"):
            (self._drop if k == "drop" else self._corrupt)[cmd.direction] += cmd.count
        elif k == "delay":
            self._delay_s = cmd.delay_s
            self._delay_left = cmd.count if cmd.count > 0 else -1
        elif k == "garbage":
            self._garbage += bytes(self._rng.getrandbits(8) for _ in range(cmd.n_bytes))
            self.counts["garbage_bytes"] += cmd.n_bytes
        elif k == "stale":
            self.device.stale_pending += cmd.count
        elif k == "disconnect":
            if self._master >= 0:
                self.counts["disconnects"] += 1
                self._close_pty()
                self._heap = [e for e in self._heap if e[2] != "deliver"]
                heapq.heapify(self._heap)
                self.record.put("disconnect", now)
        elif k == "reconnect":
            if self._master < 0:
                self.counts["reconnects"] += 1
                if cmd.reset_device:
                    self.device.reset(now)
                self._open_pty()
                self.record.put("reconnect", now, pty=self.pty_name, reset_device=cmd.reset_device)
        elif k in ("estop_open", "estop_close"):
            self.backplane.set_estop(k == "estop_open")
            self.device.poll(now)
        elif k == "clear":
            self._drop = {"request": 0, "reply": 0}
            self._corrupt = {"request": 0, "reply": 0}
            self._delay_left = 0
            self._garbage = b""
            self.device.stale_pending = 0

    def _serve_control(self, ready: list, now: float) -> None:
        if self._ctl in ready:
            try:
                client, _ = self._ctl.accept()
                client.setblocking(False)
                self._ctl_clients[client] = bytearray()
            except (BlockingIOError, InterruptedError):
                pass
        for client in [c for c in self._ctl_clients if c in ready]:
            try:
                data = client.recv(4096)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                data = b""
            if not data:
                del self._ctl_clients[client]
                client.close()
                continue
            buf = self._ctl_clients[client]
            buf += data
            while b"\n" in buf:
                line, _, rest = bytes(buf).partition(b"\n")
                buf[:] = rest
                if line.strip():
                    answer = self._control_command(line, now)
                    try:
                        client.sendall(json.dumps(answer).encode() + b"\n")
                    except OSError:
                        pass

    def _control_command(self, line: bytes, now: float) -> dict:
        try:
            msg = json.loads(line)
            if not isinstance(msg, dict):
                raise ValueError("expected a JSON object")
            cmd = msg.pop("cmd", None)
            if cmd == "inject":
                fault = parse_fault(msg)
                self._apply(fault, now)
                return {"ok": True, "fault": fault.model_dump()}
            if cmd == "stats":
                return {"ok": True, "stats": self.stats()}
            return {"ok": False, "error": f"unknown cmd {cmd!r}: " + FAULT_HELP}
        except Exception as exc:  # noqa: BLE001 - every bad line gets an answer naming the problem
            return {"ok": False, "error": str(exc).replace("\n", "; ")}


def send_control(path: str, message: dict, timeout_s: float = 5.0) -> dict:
    """Send one command to an emulator's control socket and return its answer (a small client)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(path)
        s.sendall(json.dumps(message).encode() + b"\n")
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)
