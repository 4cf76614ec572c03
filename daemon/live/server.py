"""The live server: the ``foxglove-sdk`` WebSocket server fed by the recorder's writer process.

One :class:`LiveServer` per run, created by :func:`sepa.live.start_for_writer` in the writer
process. The writer calls :meth:`LiveServer.publish_ring` with each batch of cycle records it
drained (before it frees them), :meth:`LiveServer.publish_message` with each event/status message,
:meth:`LiveServer.tick` from its chores and :meth:`LiveServer.close` at the end. None of them
waits for a client: the SDK queues each message per client (``BACKLOG`` messages, the oldest
dropped when a client is slow) and sends from its own threads; a JSON view is built only while
someone is subscribed to it. An exception here is caught, reported in the writer's result
(``errors``) and switches the live view off; the log is never affected.

Read-only: no capability is advertised (no client publish, services, parameters, playback),
so a client's ``advertise`` or message is refused by the SDK and never reaches this process's
code, let alone the control process.
"""

from __future__ import annotations

import threading
import time

import foxglove
from foxglove import Channel, Context, Schema
from foxglove.websocket import ServerListener

from sepa.live import LiveError, channels, url
from sepa.live.arm import scene_update
from sepa.live.decimate import Decimator, Slot
from sepa.live.params import LiveParams
from sepa.record_layout import CYCLE_SCHEMA_NAME, CYCLE_SCHEMA_TEXT
from sepa.recorder import ring
from sepa.recorder.channels import EVENT_JSON_SCHEMA, EVENT_SCHEMA_NAME, STATUS_JSON_SCHEMA, STATUS_SCHEMA_NAME
from sepa.robots import RobotModel, RobotParams
from sepa.states import STATE_NAMES

#: messages queued per client before the oldest is dropped (the SDK's default is 1024)
BACKLOG = 4096
#: how often /sepa/live/info is sent, s (wall clock); also at the next tick after a new subscription
INFO_PERIOD_S = 1.0


class _Subscriptions(ServerListener):
    """Counts subscriptions per client (called from the SDK's threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._by_client: dict[int, set[int]] = {}
        self.new = threading.Event()

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            self._by_client.setdefault(client.id, set()).add(channel.id)
        self.new.set()

    def on_unsubscribe(self, client, channel) -> None:
        with self._lock:
            chans = self._by_client.get(client.id)
            if chans is not None:
                chans.discard(channel.id)
                if not chans:
                    del self._by_client[client.id]

    def clients(self) -> int:
        with self._lock:
            return len(self._by_client)


class LiveServer:
    """Serves one run's live view; see the module docstring for who calls what.

    Args:
        params: the ``[live]`` section.
        model: the robot's model (its kinematics draw the arm).
        loop_rate_hz: the control rate, Hz.
        start_wall_ns: wall-clock time of cycle time 0, ns since the epoch (messages' log times
            are ``start_wall_ns + t_s``).
        run_id, log_path, robot: shown in ``/sepa/live/info``.
    """

    def __init__(
        self,
        params: LiveParams,
        model: RobotModel,
        *,
        loop_rate_hz: float,
        start_wall_ns: int,
        run_id: str = "",
        log_path: str = "",
        robot: str = "",
    ):
        self.params = params
        self.model = model
        self.loop_rate_hz = float(loop_rate_hz)
        self.start_wall_ns = int(start_wall_ns)
        self.run_id, self.log_path, self.robot = run_id, log_path, robot
        self.decimator = Decimator(params.rate_hz)
        self.errors: list[str] = []
        self.failed = False
        self.cycles_seen = 0
        self.slots_published = 0
        self.last_cycle = 0
        self._next_info = 0.0
        self._ctx: Context | None = None
        self._server: foxglove.WebSocketServer | None = None
        self._subs = _Subscriptions()
        self._ch: dict[str, Channel] = {}

    @classmethod
    def from_config(cls, section: dict, config: dict, writer_config: dict) -> "LiveServer":
        """From the ``[live]`` section, the resolved configuration and the writer's configuration."""
        meta = (writer_config.get("metadata") or {}).get("sepa") or {}
        robot = RobotParams(**config.get("robot", {}))
        return cls(
            LiveParams(**section),
            robot.build(),
            loop_rate_hz=float((config.get("loop") or {}).get("rate_hz", 1000.0)),
            start_wall_ns=int(writer_config.get("start_wall_time_ns") or time.time_ns()),
            run_id=str(meta.get("run_id", "")),
            log_path=str(writer_config.get("first_path", "")),
            robot=robot.kind,
        )

    # -- start / stop ------------------------------------------------------------------------------

    @property
    def url(self) -> str:
        return url(self.params.host, self.port)

    @property
    def port(self) -> int:
        return self._server.port if self._server is not None else self.params.port

    def start(self) -> None:
        """Create the channels and bind the server. Raises LiveError naming live.host/live.port."""
        ctx = self._ctx = Context()
        cycle_schema = Schema(name=CYCLE_SCHEMA_NAME, encoding="ros2msg", data=CYCLE_SCHEMA_TEXT.encode())
        self._ch[channels.CYCLE] = Channel(channels.CYCLE, schema=cycle_schema, message_encoding="cdr", context=ctx)
        for topic, name, text in (
            (channels.EVENTS, EVENT_SCHEMA_NAME, EVENT_JSON_SCHEMA),
            (channels.STATUS, STATUS_SCHEMA_NAME, STATUS_JSON_SCHEMA),
        ):
            schema = Schema(name=name, encoding="jsonschema", data=text.encode())
            self._ch[topic] = Channel(topic, schema=schema, message_encoding="json", context=ctx)
        for topic, schema_dict in channels.JSON_SCHEMAS.items():
            self._ch[topic] = Channel(topic, schema=schema_dict, context=ctx)
        try:
            self._server = foxglove.start_server(
                name="sepa",
                host=self.params.host,
                port=self.params.port,
                capabilities=[],  # read-only: no client publish, services, parameters, playback
                server_listener=self._subs,
                context=ctx,
                message_backlog_size=BACKLOG,
            )
        except RuntimeError as exc:
            raise LiveError(
                f"live.port {self.params.port} on live.host {self.params.host}: cannot serve live telemetry "
                f"({_reason(exc)}); choose another port (--set live.port=N) or stop what listens there"
            ) from None

    def close(self) -> list[str]:
        """Publish the last slot, stop the server. Returns the errors met (also in ``errors``)."""
        if not self.failed and self._server is not None:
            self._guard(lambda: self._publish_slots(self.decimator.flush()))
        if self._server is not None:
            try:
                self._server.stop()
            except Exception as exc:  # noqa: BLE001 - the log is finished regardless
                self.errors.append(f"live: stopping the server: {type(exc).__name__}: {exc}")
            self._server = None
        for ch in self._ch.values():
            try:
                ch.close()
            except Exception:  # noqa: BLE001
                pass
        return self.errors

    # -- feeding ----------------------------------------------------------------------------------

    def publish_ring(self, mm, layout: ring.RingLayout, tail: int, n: int) -> None:
        """Cycle records ``tail … tail+n-1`` of the ring (still owned by the writer): decimate, publish."""
        if self.failed or n <= 0:
            return
        self._guard(lambda: self._publish_ring(mm, layout, tail, n))

    def publish_message(self, kind: int, t_s: float, payload: bytes) -> None:
        """One event or status message, passed through as the log has it."""
        if self.failed:
            return
        topic = channels.EVENTS if kind == ring.MSG_KIND_EVENT else channels.STATUS
        self._guard(lambda: self._ch[topic].log(bytes(payload), log_time=self._log_time(t_s)))

    def tick(self, now: float) -> None:
        """From the writer's chores: ``/sepa/live/info`` once a second and after a new subscription."""
        if self.failed:
            return
        if now >= self._next_info or self._subs.new.is_set():
            self._subs.new.clear()
            self._next_info = now + INFO_PERIOD_S
            self._guard(self._publish_info)

    # -- internals --------------------------------------------------------------------------------

    def _guard(self, fn) -> None:
        try:
            fn()
        except Exception as exc:  # noqa: BLE001 - the live view may fail, the log must not
            self.failed = True
            self.errors.append(f"live: {type(exc).__name__}: {exc}; live telemetry switched off for this run")

    def _log_time(self, t_s: float) -> int:
        if 0.0 <= t_s < 1.8e10:
            return self.start_wall_ns + int(t_s * 1e9 + 0.5)
        return self.start_wall_ns

    def _publish_ring(self, mm, layout: ring.RingLayout, tail: int, n: int) -> None:
        cap, size, base = layout.cycle_capacity, layout.record_size, layout.cycle_base
        first = tail % cap
        if first + n <= cap:
            data = mm[base + first * size : base + (first + n) * size]
        else:
            k = cap - first
            data = mm[base + first * size : base + cap * size] + mm[base : base + (n - k) * size]
        self.cycles_seen += n
        self._publish_slots(self.decimator.feed(data))

    def _publish_slots(self, slots: list[Slot]) -> None:
        ch = self._ch
        views = (
            (ch[channels.JOINTS], channels.joints_message),
            (ch[channels.DRIVE], channels.drive_message),
            (ch[channels.STATE], channels.state_message),
            (ch[channels.TIMING], channels.timing_message),
        )
        arm = ch[channels.ARM]
        for s in slots:
            t_ns = self._log_time(float(s.last["t_s"]))
            ch[channels.CYCLE].log(s.raw, log_time=t_ns)
            for channel, build in views:
                if channel.has_sinks():
                    channel.log(channels.dumps(build(s)), log_time=t_ns)
            if arm.has_sinks():
                r = s.last
                label = f"{STATE_NAMES.get(int(r['state']), '?')}  t = {float(r['t_s']):.2f} s"
                scene = scene_update(self.model, r["q_rad"].tolist(), r["q_ref_rad"].tolist(), t_ns, label)
                arm.log(channels.dumps(scene), log_time=t_ns)
            self.slots_published += 1
            self.last_cycle = int(s.last["cycle"])

    def _publish_info(self) -> None:
        info = self._ch[channels.INFO]
        if not info.has_sinks():
            return
        msg = {
            "run_id": self.run_id,
            "log": self.log_path,
            "robot": self.robot,
            "rate_hz": self.params.rate_hz,
            "loop_rate_hz": self.loop_rate_hz,
            "cycles_seen": self.cycles_seen,
            "slots_published": self.slots_published,
            "last_cycle": self.last_cycle,
            "clients": self._subs.clients(),
        }
        info.log(channels.dumps(msg), log_time=time.time_ns())


def _reason(exc: Exception) -> str:
    """The OS's words from the SDK's error ('Failed to bind port: Address already in use (os error 98)')."""
    text = str(exc)
    return text.split("FoxgloveError: ", 1)[-1]
