"""The control socket: a Unix-domain stream socket served by a process of its own.

Why another process: CPython threads share one interpreter lock, and a thread that parses JSON,
validates a trajectory (tens of milliseconds for a sine's period) or builds a controller can hold
up the control thread for milliseconds. This process does all of that and hands the loop small,
finished commands through :mod:`sepa.service.link`; the loop's cost per cycle is one
``poll(0)`` and two ``struct.pack_into`` calls (bench/service_bench.py measures the wake-up
latency with and without a client hammering the socket).

Serving (single-threaded ``selectors`` loop; planner threads for motions and controllers, so a
long validation never delays an ``estop`` or a ``status``; docs/service.md "Commands answer or die"
and "The e-stop is always reachable" give the rules):

* accept → ``SO_PEERCRED`` → :class:`AccessPolicy` (the daemon's own user, root if allowed, the
  configured users, and members of the configured groups, supplementary groups from the user
  database counting); a refused client gets one ``unauthorized`` response and is closed;
* beyond ``max_clients`` a connection gets a reserved slot (``reserved_clients``; the newest
  displaces the oldest) on which only ``estop`` and ``status`` are served, one request each;
  a connection with no whole request line ``client_idle_timeout_s`` after it connected or was last
  answered is closed;
* newline-delimited JSON requests of at most ``request_max_bytes``; one response line each, in
  order; one request at a time per connection; malformed, oversized, unknown or invalid requests
  get an error response and the server carries on (an oversized line also closes the connection);
* ``status`` is answered here from the shared status block (and the tracking-error window and trend
  this process samples from it, :mod:`sepa.service.tracking`); ``goto``/``track``/``switch`` are
  planned and validated in a planner thread within ``plan_timeout_s`` (later: ``timeout``, never
  executed; a hold, estop, disarm, stop or reset cancels them); every command is then forwarded to
  the loop with its deadline, one frame in flight at a time (``estop`` jumps the queue), and
  answered when the loop has taken it (or ``timeout`` after ``loop_reply_timeout_s``: the loop
  refuses a frame taken after its deadline);
* requests refused here are recorded in the log too (rate-limited: ``rejected_events_per_s``).

The server ends when the daemon closes its end of the link.

Run as ``python -m sepa.service.control_socket`` by the daemon (bootstrap JSON on stdin).
"""

from __future__ import annotations

import collections
import errno
import grp
import json
import os
import pwd
import select
import selectors
import signal
import socket
import struct
import sys
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from sepa.errors import SepaError, UsageError
from sepa.service.client import SocketUnavailable, request  # noqa: F401 - the one client, re-exported
from sepa.service.params import LOOP_GRACE_S
from sepa.service.protocol import RequestError, Response, parse_request, why_not
from sepa.service.tracking import SAMPLE_PERIOD_S, TrackingMonitor, joint_error
from sepa.states import STATE_CODES

_CRED = struct.Struct("3i")  # struct ucred: pid, uid, gid
#: planner threads (motions and controllers are planned in parallel; each has service.plan_timeout_s)
PLANNER_WORKERS = 4
#: the server process's GIL switch interval, s (see serve_boot)
SWITCH_INTERVAL_S = 0.0005
#: a moving start is predicted at least this far ahead of the snapshot, s (and 3 × the average
#: planning time + the margin, the way to the loop, when that is longer)
PLAN_LEAD_MIN_S = 0.15
PLAN_LEAD_MARGIN_S = 0.05
#: requests planned in the planner threads
MOTION_OPS = frozenset({"goto", "track", "switch"})
#: the only requests served on a reserved connection (one beyond service.max_clients)
RESERVED_OPS = frozenset({"estop", "status"})
#: these cancel every goto, track and switch still being planned (commands act in the order received)
CANCELS_PLANS = frozenset({"hold", "estop", "disarm", "stop", "reset"})


def peer_credentials(sock: socket.socket) -> tuple[int, int, int]:
    """(pid, uid, gid) of the process that connected ``sock`` (SO_PEERCRED, taken at connect())."""
    return _CRED.unpack(sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _CRED.size))


def user_name(uid: int) -> str | None:
    try:
        return pwd.getpwuid(uid).pw_name
    except KeyError:
        return None


class AccessPolicy:
    """Who may use the socket (``[service]`` allowed_users, allowed_groups, allow_root)."""

    def __init__(self, params, daemon_uid: int | None = None):
        self.daemon_uid = os.geteuid() if daemon_uid is None else int(daemon_uid)
        self.allow_root = bool(params.allow_root)
        self.uids: set[int] = set()
        self.gids: set[int] = set()
        for u in params.allowed_users:
            if isinstance(u, int):
                self.uids.add(u)
            else:
                try:
                    self.uids.add(pwd.getpwnam(u).pw_uid)
                except KeyError:
                    raise UsageError(f"service.allowed_users: there is no user {u!r}") from None
        for g in params.allowed_groups:
            if isinstance(g, int):
                self.gids.add(g)
            else:
                try:
                    self.gids.add(grp.getgrnam(g).gr_gid)
                except KeyError:
                    raise UsageError(f"service.allowed_groups: there is no group {g!r}") from None

    def describe(self) -> str:
        users = sorted({self.daemon_uid, *self.uids} | ({0} if self.allow_root else set()))
        return f"uids {users}" + (f", gids {sorted(self.gids)}" if self.gids else "")

    def check(self, uid: int, gid: int) -> tuple[bool, str]:
        """(allowed, why) for a peer with ``uid`` and (effective) ``gid``. Its groups: ``gid``, and per
        the user database its primary group and supplementary groups (``os.getgrouplist``)."""
        try:
            entry = pwd.getpwuid(uid)
            name, db_gid = entry.pw_name, entry.pw_gid
        except KeyError:
            name, db_gid = None, None
        if uid == self.daemon_uid:
            return True, "the daemon's own user"
        if uid == 0 and self.allow_root:
            return True, "root"
        if uid in self.uids:
            return True, "service.allowed_users"
        groups = {gid}
        if name is not None:
            try:
                groups.update(os.getgrouplist(name, db_gid))
            except OSError:
                groups.add(db_gid)
        if groups & self.gids:
            return True, "service.allowed_groups"
        return False, (
            f"user {name or '?'} (uid {uid}, gid {gid}) is not allowed on this socket (allowed: {self.describe()})"
        )


# ================================================================================================
# client side
# ================================================================================================


# ================================================================================================
# server side
# ================================================================================================
def client_gone(c) -> bool:
    """True when the peer has closed its socket (POLLHUP: both directions shut; a peer that only
    shut its sending side still reads its answer), or ours is closed."""
    fd = c.sock.fileno()
    if fd < 0:
        return True
    p = select.poll()
    p.register(fd, select.POLLHUP)
    return any(ev & (select.POLLHUP | select.POLLERR | select.POLLNVAL) for _, ev in p.poll(0))


@dataclass(eq=False)
class Client:
    sock: socket.socket
    who: dict
    inbuf: bytearray = field(default_factory=bytearray)
    out: bytearray = field(default_factory=bytearray)
    busy: bool = False  # a request is being served (planner or loop)
    eof: bool = False  # the peer will send no more
    closing: bool = False  # close once ``out`` is flushed
    #: when it connected or was last answered, monotonic s: a whole request line must arrive within
    #: service.client_idle_timeout_s of it (bytes trickling in do not extend it)
    last_active: float = 0.0
    #: beyond max_clients: only estop and status, one request, its line within reserved_request_timeout_s
    reserved: bool = False
    registered: int = -1
    drain_until: float = 0.0  # refused: last response sent, input read and dropped until EOF or then
    shut: bool = False


@dataclass
class Pending:
    """A request waiting for the loop (or the planner)."""

    client: Client | None
    op: str
    rid: object
    deadline: float
    frame: dict | None = None
    seq: int = 0
    #: order of receipt (a later hold or motion cancels this one while it is being planned)
    order: int = 0
    cancelled: bool = False


class TokenBucket:
    def __init__(self, rate_per_s: float, burst: float | None = None):
        self.rate = rate_per_s
        self.capacity = burst if burst is not None else max(1.0, 2 * rate_per_s)
        self.tokens = self.capacity
        self.t = time.monotonic()
        self.suppressed = 0

    def take(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.capacity, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        self.suppressed += 1
        return False


class ControlServer:
    """Serves the listening socket ``listen`` until the daemon closes the link."""

    def __init__(self, boot: dict, listen: socket.socket, cmd_fd: int, reply_fd: int):
        from sepa.config import SepaConfig
        from sepa.service.instance import StateFile
        from sepa.service.link import FrameReader, FrameWriter, StatusReader
        from sepa.service.planner import Planner

        self.boot = boot
        self.cfg = SepaConfig.model_validate(json.loads(boot["config_json"]))
        self.params = self.cfg.service
        self.policy = AccessPolicy(self.params, boot.get("daemon_uid"))
        self.planner = Planner(self.cfg, boot.get("config_source"))
        self.status_reader = StatusReader(boot["shm_path"])
        # the tracking error's window and trend, sampled from the status block (the loop does nothing more)
        self.tracking = TrackingMonitor()
        self._next_sample = 0.0
        self.listen = listen
        listen.setblocking(False)
        os.set_blocking(cmd_fd, False)
        os.set_blocking(reply_fd, False)
        self.to_loop = FrameWriter(cmd_fd)
        self.from_loop = FrameReader(reply_fd)
        self.sel = selectors.DefaultSelector()
        self.sel.register(listen, selectors.EVENT_READ, "listen")
        self.sel.register(reply_fd, selectors.EVENT_READ, "loop")
        self._wake_r, self._wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self.sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._cmd_registered = False
        self.clients: dict[int, Client] = {}
        self._resume: set[Client] = set()
        self.info: dict = {
            "state": "starting",
            "disarming": False,
            "phase": None,
            "controller": "",
            "trajectory": "",
            "trips": [],
            "ref_t0_s": None,
        }
        self.queue: collections.deque[Pending] = collections.deque()
        self.in_flight: Pending | None = None
        self.seq = 0
        self.planning: list[tuple[object, Pending, object]] = []
        # several workers: a plan that overruns its deadline (it cannot be killed, only ignored) leaves
        # the others to plan the next commands; hold, estop, disarm, stop and status never wait for them
        self.executor = ThreadPoolExecutor(max_workers=PLANNER_WORKERS, thread_name_prefix="sepa-planner")
        self.overrun: list[object] = []  # futures of plans answered 'timeout' that still run
        # the motions of the last goto/track the loop accepted, by reference name (approach, reference,
        # move): what the loop follows, for predicting where a new motion starts
        self.segments: dict[str, object] = {}
        self.plan_ema_s = 0.1  # how long a plan takes, s (exponential average)
        self.received = 0
        self.rejects = TokenBucket(self.params.rejected_events_per_s)
        self.counts = collections.Counter()
        self.state_file = StateFile(Path(boot["state_file"])) if boot.get("state_file") else None
        self.started = time.time()
        self.running = True

    # --- main loop -----------------------------------------------------------------------------
    def serve(self) -> None:
        self.to_loop.send({"op": "hello", "pid": os.getpid()})
        while self.running:
            self._update_cmd_interest()
            wait_s = min(0.1, max(0.0, self._next_sample - time.monotonic()))
            for key, events in self.sel.select(timeout=wait_s):
                tag = key.data
                try:
                    if tag == "listen":
                        self._accept()
                    elif tag == "loop":
                        self._from_loop()
                    elif tag == "cmd":
                        self.to_loop.flush()
                    elif tag == "wake":
                        self._planner_done()
                    else:
                        self._client_event(tag, events)
                except Exception:  # noqa: BLE001 - a bug must cost one connection, not the service
                    traceback.print_exc()
                    self.counts["internal"] += 1
                    if isinstance(tag, Client) and tag.sock.fileno() >= 0:
                        self._close(tag)
                if not self.running:
                    break
            try:
                self._timers()
                self._sample_tracking()
                self._resume_clients()
            except Exception:  # noqa: BLE001
                traceback.print_exc()
                self.counts["internal"] += 1
                self._resume.clear()
        self._shutdown()

    def _update_cmd_interest(self) -> None:
        want = bool(self.to_loop.out)
        if want != self._cmd_registered:
            if want:
                self.sel.register(self.to_loop.fd, selectors.EVENT_WRITE, "cmd")
            else:
                self.sel.unregister(self.to_loop.fd)
            self._cmd_registered = want

    def _shutdown(self) -> None:
        for c in list(self.clients.values()):
            if c.busy:
                self._respond(
                    c,
                    Response(
                        ok=False,
                        error="unavailable",
                        state=self.info["state"],
                        message="the daemon ended before the command was taken",
                    ),
                )
            self._flush(c)
            self._close(c)
        self.executor.shutdown(wait=False, cancel_futures=True)
        try:
            self.listen.close()
        except OSError:
            pass

    # --- clients -------------------------------------------------------------------------------
    def _accept(self) -> None:
        for _ in range(16):
            try:
                sock, _ = self.listen.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    time.sleep(0.01)
                return
            sock.setblocking(False)
            try:
                pid, uid, gid = peer_credentials(sock)
            except OSError:
                sock.close()
                continue
            who = {"uid": uid, "gid": gid, "pid": pid, "user": user_name(uid)}
            client = Client(sock, who, last_active=time.monotonic())
            allowed, why = self.policy.check(uid, gid)
            self.counts["connections"] += 1
            self.clients[sock.fileno()] = client
            if not allowed:
                self.counts["unauthorized"] += 1
                self._reject_record(who, "unauthorized", why, None)
                self._last_word(client, Response(ok=False, error="unauthorized", message=why))
            elif (
                sum(1 for c in self.clients.values() if not c.drain_until and not c.reserved) > self.params.max_clients
            ):
                self._admit_reserved(client)
            else:
                self._interest(client)

    def _admit_reserved(self, client: Client) -> None:
        """All max_clients slots are taken: serve ``client`` on a reserved slot (estop and status only).
        When the reserved slots are full too, the oldest one not waiting for an answer is displaced, so
        the newest connection (the operator's estop) always gets in."""
        client.reserved = True
        reserved = [c for c in self.clients.values() if c.reserved and not c.drain_until and c is not client]
        if len(reserved) >= self.params.reserved_clients:
            idle = [c for c in reserved if not c.busy]
            if not idle:
                self.counts["busy"] += 1
                self._last_word(
                    client,
                    Response(
                        ok=False,
                        error="busy",
                        message=(
                            f"too many connections (service.max_clients = {self.params.max_clients}, and the "
                            f"{self.params.reserved_clients} reserved for estop and status are all answering): try again"
                        ),
                    ),
                )
                return
            oldest = min(idle, key=lambda c: c.last_active)
            self.counts["displaced"] += 1
            self._close(oldest)  # at once, unanswered (it sent no whole request): a storm holds no descriptors
        self.counts["reserved"] += 1
        self._interest(client)

    def _last_word(self, c: Client, resp: Response) -> None:
        """Send a final response and end the connection without losing it: our side is shut down
        once it is sent, and what the client still sends is read and dropped until it closes (or
        2 s pass), so the close never resets the connection under the response."""
        c.out += resp.line()
        c.inbuf.clear()
        c.busy = False
        c.drain_until = time.monotonic() + 2.0
        self._flush(c)
        self._finish_or_wait(c)

    def _interest(self, c: Client) -> None:
        ev = 0
        if (not c.busy and not c.closing and not c.eof) or (c.drain_until and not c.eof):
            ev |= selectors.EVENT_READ
        if c.out:
            ev |= selectors.EVENT_WRITE
        if ev == c.registered:
            return
        fd = c.sock.fileno()
        if c.registered > 0:
            if ev:
                self.sel.modify(fd, ev, c)
            else:
                self.sel.unregister(fd)
        elif ev:
            self.sel.register(fd, ev, c)
        c.registered = ev

    def _client_event(self, c: Client, events: int) -> None:
        if events & selectors.EVENT_WRITE:
            self._flush(c)
        if events & selectors.EVENT_READ and (not c.busy or c.drain_until):
            try:
                data = c.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                data = None
            except OSError:
                data = b""
            if data == b"":
                c.eof = True
            elif data and not c.drain_until:
                c.inbuf += data
            if not c.drain_until:
                self._next_line(c)
        if c.sock.fileno() >= 0:
            self._finish_or_wait(c)
            self._resume.discard(c)

    def _finish_or_wait(self, c: Client) -> None:
        if c.drain_until:
            if not c.out and not c.shut:
                c.shut = True
                try:
                    c.sock.shutdown(socket.SHUT_WR)
                except OSError:
                    c.eof = True
            if c.eof or c.closing:
                self._close(c)
            else:
                self._interest(c)
            return
        if (c.closing or (c.eof and not c.busy)) and not c.out:
            self._close(c)
        else:
            self._interest(c)

    def _next_line(self, c: Client) -> None:
        limit = self.params.request_max_bytes
        while not c.busy and not c.closing and not c.drain_until:
            i = c.inbuf.find(b"\n")
            if i < 0:
                if len(c.inbuf) > limit:
                    self.counts["too_large"] += 1
                    msg = f"request exceeds the limit of {limit} bytes (no newline within it): connection closed"
                    self._reject_record(c.who, "too_large", msg, bytes(c.inbuf[:80]))
                    self._last_word(c, Response(ok=False, error="too_large", message=msg))
                return
            line = bytes(c.inbuf[:i]).rstrip(b"\r")
            del c.inbuf[: i + 1]
            if not line.strip():
                continue
            self._request(c, line)

    def _flush(self, c: Client) -> None:
        while c.out:
            try:
                k = c.sock.send(c.out)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                c.out.clear()
                c.closing = True
                break
            del c.out[:k]
        if len(c.out) > 1 << 20:  # a client that sends but never reads
            c.out.clear()
            c.closing = True

    def _close(self, c: Client) -> None:
        fd = c.sock.fileno()
        if c.registered > 0:
            try:
                self.sel.unregister(fd)
            except (KeyError, ValueError):
                pass
        c.registered = -1
        self.clients.pop(fd, None)
        c.sock.close()

    def _respond(self, c: Client | None, resp: Response) -> None:
        """Queue one response line; the client's next request is read after this event round."""
        if c is None or c.sock.fileno() < 0:
            return
        if c.reserved:  # one request per reserved connection: answered, then closed
            self._last_word(c, resp)
            return
        c.out += resp.line()
        c.busy = False
        c.last_active = time.monotonic()
        self._flush(c)
        self._resume.add(c)

    def _resume_clients(self) -> None:
        while self._resume:
            c = self._resume.pop()
            if c.sock.fileno() < 0:
                continue
            self._next_line(c)
            if c.sock.fileno() >= 0:
                self._finish_or_wait(c)

    # --- requests ------------------------------------------------------------------------------
    def _request(self, c: Client, line: bytes) -> None:
        self.counts["requests"] += 1
        try:
            req = parse_request(line, self.params.request_max_bytes)
        except RequestError as exc:
            self.counts[exc.code] += 1
            self._reject_record(c.who, exc.code, exc.message, line[:80], exc.op)
            resp = Response(
                ok=False,
                op=exc.op,
                id=exc.request_id,
                error=exc.code,
                state=self.info["state"],
                message=exc.message + (": connection closed" if exc.code == "too_large" else ""),
            )
            if exc.code == "too_large" or c.reserved:  # as the protocol says: an oversized line ends it
                self._last_word(c, resp)
            else:
                self._respond(c, resp)
            return
        c.busy = True
        op, rid = req.op, req.id
        if c.reserved and op not in RESERVED_OPS:
            self.counts["busy"] += 1
            self._last_word(
                c,
                Response(
                    ok=False,
                    op=op,
                    id=rid,
                    error="busy",
                    state=self.info["state"],
                    message=(
                        f"{op}: too many connections (service.max_clients = {self.params.max_clients}); on this reserved "
                        "connection only estop and status are served: try again"
                    ),
                ),
            )
            return
        self.received += 1
        if op == "status":
            self._respond(
                c,
                Response(
                    ok=True, op=op, id=rid, state=self.info["state"], message=self.info["state"], data=self.status()
                ),
            )
            return
        if self.info["state"] == "starting":  # no info frame yet: the state the loop last published
            from sepa.states import STATE_NAMES

            self.info["state"] = STATE_NAMES.get(self.status_reader.snapshot().state_code, "starting")
        if op == "stop" and self.info["state"] in ("stopping", "stopped", "completed"):
            self._respond(
                c,
                Response(
                    ok=True,
                    op=op,
                    id=rid,
                    state=self.info["state"],
                    data={"pid": self.boot.get("daemon_pid")},
                    message=f"already {self.info['state']}",
                ),
            )
            return
        reason = why_not(op, self.info["state"], self.info.get("disarming", False))
        if reason is not None:
            self._refuse(c, op, rid, reason, req)
            return
        args = req.model_dump(exclude={"op", "id"}, exclude_none=True)
        now = time.monotonic()
        pending = Pending(c, op, rid, now + self.params.loop_reply_timeout_s, order=self.received)
        if op in ("goto", "track", "switch"):
            self.overrun = [f for f in self.overrun if not f.done()]
            if len(self.overrun) >= PLANNER_WORKERS:
                self._refuse(
                    c,
                    op,
                    rid,
                    (
                        f"{op}: the planner is still busy with {len(self.overrun)} plans that overran "
                        f"service.plan_timeout_s = {self.params.plan_timeout_s:g} s: try again later"
                    ),
                    req,
                    "busy",
                )
                return
            pending.deadline = now + self.params.plan_timeout_s
            snap = self.status_reader.snapshot()
            ref = None
            name, ref_t0 = self.info.get("trajectory"), self.info.get("ref_t0_s")
            if self.info.get("state") == "tracking" and name in self.segments and ref_t0 is not None:
                ref = (self.segments[name], float(ref_t0), name)
            future = self.executor.submit(self._plan, req, snap, ref)
            future.add_done_callback(lambda _f: self._wake())
            self.planning.append((future, pending, req))
            return
        if op in CANCELS_PLANS:
            self._cancel_plans(lambda p: True, f"a {op} was received while it was being planned")
        self._forward(pending, {"op": op, "args": args, "who": c.who})

    def _cancel_plans(self, which, why: str) -> None:
        """Answer the plans ``which(pending)`` selects as cancelled: they will never be executed."""
        for future, p, req in self.planning:
            if not p.cancelled and which(p):
                p.cancelled = True
                self.counts["cancelled"] += 1
                if not future.done():
                    self.overrun.append(future)
                if p.client is not None and p.client.busy:
                    self._refuse(p.client, p.op, p.rid, f"{p.op} cancelled: {why}: not executed", req, "cancelled")
        self.planning = [e for e in self.planning if not e[1].cancelled]

    def _refuse(self, c, op, rid, reason, req=None, code: str = "refused") -> None:
        self.counts[code] += 1
        args = req.model_dump(exclude={"op", "id"}, exclude_none=True) if req is not None else {}
        self._record({**c.who, "op": op, "args": args, "result": "refused", "error": code, "message": reason})
        self._respond(c, Response(ok=False, op=op, id=rid, error=code, state=self.info["state"], message=reason))

    def plan_lead_s(self) -> float:
        """How far ahead of the snapshot a moving start is predicted, s: well beyond what planning
        takes (three times its running average) plus the way to the loop."""
        return min(max(PLAN_LEAD_MIN_S, 3.0 * self.plan_ema_s + PLAN_LEAD_MARGIN_S), self.params.plan_timeout_s)

    def _plan(self, req, snap, ref=None):
        """Runs in the planner thread: a Plan or a controller object (exceptions propagate). Moves
        start from the snapshot's measured state; while tracking, from the state the reference the
        loop follows (``ref``: segment, its loop t0, its name) predicts for a cycle ``plan_lead_s``
        ahead (the loop hands over there), or, when that cannot be predicted, from the measured
        angles and speeds of the snapshot's cycle."""
        t_begin = time.monotonic()
        try:
            if req.op == "switch":
                return self.planner.controller(req.controller, list(req.set))
            tracking = snap.state_code == STATE_CODES["tracking"]
            q_now, moving = snap.q_rad, ((snap.qd_rad_s, snap.t_s) if tracking else None)
            pred = None
            if tracking and ref is not None and not (req.op == "track" and req.from_here):
                pred = self.planner.predicted_start(ref[0], ref[1], snap.t_s, self.plan_lead_s())
            if pred is not None:
                q_now, moving = pred[0], (pred[1], pred[2])
            if req.op == "goto":
                plan = self.planner.goto(q_now, req.q_rad, req.tip_m, req.time_s, moving)
            else:
                plan = self.planner.track(q_now, list(req.set), req.from_here, moving)
            if pred is not None and plan.t0_s is not None:
                plan = self.planner.hand_over(plan, ref[0], ref[1], ref[2])
            self._fits_the_link(plan)
            return plan
        finally:
            self.plan_ema_s += 0.3 * ((time.monotonic() - t_begin) - self.plan_ema_s)

    @staticmethod
    def _fits_the_link(plan) -> None:
        """Refuse a plan too big to hand to the loop in one frame (a long table), here in the
        planner thread rather than as an internal error in the serving thread."""
        import pickle

        from sepa.service.link import MAX_FRAME_BYTES
        from sepa.service.planner import PlanRefused

        size = len(pickle.dumps(plan, protocol=pickle.HIGHEST_PROTOCOL))
        if size > MAX_FRAME_BYTES - 65536:
            raise PlanRefused(
                f"{plan.op} refused: the planned motion takes {size / 2**20:.1f} MiB to hand to the "
                f"loop, more than the link's {MAX_FRAME_BYTES / 2**20:.0f} MiB: use a shorter table"
            )

    def _remember(self, plan) -> None:
        """The motions of a goto/track the loop accepted, by the names the loop gives them."""
        from sepa.service.planner import Handover

        def inner(t):
            return t.after if isinstance(t, Handover) else t

        if plan.approach is not None:
            self.segments = {f"approach to {plan.name}": inner(plan.approach), plan.name: inner(plan.trajectory)}
        else:
            self.segments = {plan.name: inner(plan.trajectory)}

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def _planner_done(self) -> None:
        from sepa.service.planner import PlanInvalid, PlanRefused

        try:
            while os.read(self._wake_r, 4096):
                pass
        except BlockingIOError:
            pass
        done = sorted((e for e in self.planning if e[0].done()), key=lambda e: e[1].order)
        for future, pending, req in done:
            if pending.cancelled:
                continue
            self.planning.remove((future, pending, req))
            c = pending.client
            if time.monotonic() > pending.deadline:  # answered 'timeout' by now, or about to be: never executed
                self._plan_timeout(pending, req)
                continue
            if client_gone(c):  # its answer cannot be sent: never executed
                self.counts["client_gone"] += 1
                continue
            try:
                result = future.result()
            except PlanInvalid as exc:
                self._refuse(c, req.op, req.id, str(exc), req, "invalid")
                continue
            except (PlanRefused, SepaError) as exc:
                self._refuse(c, req.op, req.id, str(exc), req, "refused")
                continue
            except Exception as exc:  # noqa: BLE001 - report, never die
                self._refuse(
                    c, req.op, req.id, f"{req.op}: internal error: {type(exc).__name__}: {exc}", req, "internal"
                )
                continue
            frame = {"op": req.op, "args": req.model_dump(exclude={"op", "id"}, exclude_none=True), "who": c.who}
            frame["controller" if req.op == "switch" else "plan"] = result
            pending.deadline = time.monotonic() + self.params.loop_reply_timeout_s
            if req.op in ("goto", "track"):  # motions act in the order received: an older one still planning is void
                self._cancel_plans(
                    lambda p, o=pending.order: p.op in ("goto", "track") and p.order < o,
                    f"a later {req.op} was planned first",
                )
            self._forward(pending, frame)

    def _plan_timeout(self, pending: Pending, req) -> None:
        pending.cancelled = True
        self.counts["plan_timeout"] += 1
        if pending.client is not None and pending.client.busy:
            self._refuse(
                pending.client,
                pending.op,
                pending.rid,
                (
                    f"{pending.op}: planning took longer than service.plan_timeout_s = "
                    f"{self.params.plan_timeout_s:g} s: not executed"
                ),
                req,
                "timeout",
            )

    def _forward(self, pending: Pending, frame: dict) -> None:
        waiting = len(self.queue) + (self.in_flight is not None) + len(self.planning)
        if pending.client is not None and frame["op"] != "estop" and waiting > self.params.max_queued_commands:
            self._refuse(
                pending.client,
                pending.op,
                pending.rid,
                (
                    f"{pending.op}: {waiting} commands are waiting for the loop "
                    f"(service.max_queued_commands = {self.params.max_queued_commands}): try again"
                ),
                None,
                "busy",
            )
            return
        pending.frame = frame
        if pending.client is not None and frame["op"] != "estop":
            # the loop refuses the command if it takes it after this (CLOCK_MONOTONIC, shared by both
            # processes): nothing is executed after its client was told 'timeout'
            frame["expires_ns"] = int(pending.deadline * 1e9)
        if frame["op"] == "estop":
            self.queue.appendleft(pending)
        else:
            self.queue.append(pending)
        self._pump()

    def _record(self, event: dict) -> None:
        """Log a request refused here (rate-limited; the count of those left out goes with the next)."""
        if len(self.queue) > 4 * self.params.max_queued_commands or not self.rejects.take():
            return
        if self.rejects.suppressed:
            event = {**event, "suppressed_before": self.rejects.suppressed}
            self.rejects.suppressed = 0
        self._forward(Pending(None, "record", None, time.monotonic() + 3600), {"op": "record", "event": event})

    def _reject_record(self, who, code, message, excerpt, op=None) -> None:
        ev = {**who, "op": op, "result": "refused", "error": code, "message": message}
        if excerpt is not None:
            ev["excerpt"] = excerpt.decode("utf-8", "replace")
        self._record(ev)

    def _pump(self) -> None:
        """Send the next frame when none is in flight."""
        while self.in_flight is None and self.queue:
            # hold, estop, disarm, stop, reset are carried out even if their client has gone; a motion or a
            # switch only while its client can still be answered (it is never executed unanswered)
            p = self.queue.popleft()
            if p.op in MOTION_OPS and p.client is not None and client_gone(p.client):
                self.counts["client_gone"] += 1
                continue
            self.seq += 1
            p.seq = self.seq
            p.frame["seq"] = self.seq
            try:
                sent = self.to_loop.send(p.frame)
            except ValueError as exc:  # too big for one frame (refused in the planner already; a last line)
                if p.client is not None and p.client.busy:
                    self._refuse(p.client, p.op, p.rid, f"{p.op} refused: {exc}", None, "refused")
                continue
            if not sent:
                self.running = False
                return
            self.in_flight = p

    def _from_loop(self) -> None:
        self.from_loop.fill()
        while True:
            msg = self.from_loop.next()
            if msg is None:
                break
            kind = msg.get("op")
            if kind == "info":
                self._on_info(msg)
            elif kind == "reply":
                p = self.in_flight
                if p is not None and msg.get("seq") == p.seq:
                    self.in_flight = None
                    if p.op in ("goto", "track") and msg.get("ok") and p.frame and p.frame.get("plan") is not None:
                        self._remember(p.frame["plan"])
                    if p.client is not None and p.client.busy:
                        data = msg.get("data") or None
                        if p.op == "stop":
                            data = {**(data or {}), "pid": self.boot.get("daemon_pid")}
                        self._respond(
                            p.client,
                            Response(
                                ok=bool(msg.get("ok")),
                                op=p.op,
                                id=p.rid,
                                state=msg.get("state"),
                                error=msg.get("error"),
                                message=msg.get("message", ""),
                                data=data,
                            ),
                        )
                self._pump()
        if self.from_loop.eof:
            self.running = False

    def _on_info(self, msg: dict) -> None:
        old = self.info.get("state")
        self.info = {
            k: msg.get(k)
            for k in ("state", "disarming", "phase", "controller", "trajectory", "trips", "t_s", "ref_t0_s")
        }
        if self.state_file is not None and (msg.get("state") != old or msg.get("trips")):
            try:
                self.state_file.update(
                    state=msg.get("state"),
                    state_t_s=msg.get("t_s"),
                    controller=msg.get("controller"),
                    trips=msg.get("trips"),
                )
            except OSError:
                pass

    def _answer_timeout(self, pending: Pending, message: str) -> None:
        """Answer ``timeout`` for a command the loop has not answered; its client gets no other answer."""
        assert pending.client is not None
        self._respond(
            pending.client,
            Response(
                ok=False, op=pending.op, id=pending.rid, error="timeout", state=self.info["state"], message=message
            ),
        )
        pending.client = None

    def _timers(self) -> None:
        now = time.monotonic()
        p = self.in_flight
        # the loop answers a frame it took in time (applied) or late (refused as expired); only when it
        # does not answer at all does the server answer for it
        wait = f"{self.params.loop_reply_timeout_s:g} s"
        if p is not None and now > p.deadline + LOOP_GRACE_S and p.client is not None and p.client.busy:
            self._answer_timeout(
                p,
                f"the control loop did not answer {p.op} within {wait} (it may be stuck or stopping); "
                "it refuses the command if it takes it after that",
            )
        for q in list(self.queue):
            if q.client is not None and now > q.deadline and q.client.busy:
                if q.op == "estop":  # an e-stop stays queued for the loop, however late
                    self._answer_timeout(q, f"the control loop did not take the estop within {wait}; it stays queued")
                    continue
                self.queue.remove(q)
                self._answer_timeout(q, f"{q.op} waited {wait} for the control loop: not applied")
        for future, pending, req in list(self.planning):
            if now > pending.deadline and not pending.cancelled:
                self.planning.remove((future, pending, req))
                if not future.done():
                    self.overrun.append(future)
                self._plan_timeout(pending, req)
        idle = self.params.client_idle_timeout_s
        for c in list(self.clients.values()):
            if c.drain_until:
                if now > c.drain_until:
                    self._close(c)
            elif not c.busy and now - c.last_active > (
                min(idle, self.params.reserved_request_timeout_s) if c.reserved else idle
            ):
                self.counts["idle_closed"] += 1
                self._close(c)

    # --- status --------------------------------------------------------------------------------
    def _sample_tracking(self) -> None:
        """Every SAMPLE_PERIOD_S: one status-block snapshot into the tracking-error window and trend."""
        now = time.monotonic()
        if now >= self._next_sample:
            self._next_sample = now + SAMPLE_PERIOD_S
            self.tracking.add(self.status_reader.snapshot())

    def tracking_figures(self, snap) -> dict:
        """The status's tracking-error fields; the error figures are null unless the loop tracks
        (idle, disarmed, faulted, … have no tracking error to show: no misleading number)."""
        fig = self.tracking.figures(snap.t_s)
        tracking = self.info["state"] == "tracking" and snap.state_code == STATE_CODES["tracking"]
        if not tracking:
            fig["rms_error_rad"] = fig["max_abs_error_rad"] = None
        return {"error_rad": list(joint_error(snap)) if tracking else None, **fig}

    def status(self) -> dict:
        import numpy as np

        from sepa.summary import loop_timing

        snap = self.status_reader.snapshot()
        rows = self.status_reader.timings(snap.cycles)
        cyc = np.zeros(
            len(rows), dtype=[("period_s", "f8"), ("latency_s", "f8"), ("compute_s", "f8"), ("missed_deadlines", "f8")]
        )
        if len(rows):
            cyc["period_s"], cyc["latency_s"], cyc["compute_s"], cyc["missed_deadlines"] = rows.T
        info = self.info
        b = self.boot
        return {
            "state": info["state"],
            "disarming": bool(info.get("disarming")),
            "phase": info.get("phase"),
            "pid": b.get("daemon_pid"),
            "controller": info.get("controller"),
            "trajectory": info.get("trajectory"),
            "cycles": snap.cycles,
            "t_s": snap.t_s,
            "trips": info.get("trips") or [],
            "loop": loop_timing(cyc) if len(rows) else loop_timing(np.zeros(0, dtype=cyc.dtype)),
            "loop_window_cycles": int(len(rows)),
            "late_cycles_total": snap.late_cycles,
            "missed_deadlines_total": snap.missed_deadlines,
            "max_latency_us_total": snap.max_latency_s * 1e6,
            "heartbeat_age_s": max(0.0, (time.monotonic_ns() - snap.heartbeat_ns) / 1e9) if snap.heartbeat_ns else None,
            "q_rad": list(snap.q_rad),
            "q_ref_rad": list(snap.q_ref_rad),
            **self.tracking_figures(snap),
            "qd_rad_s": list(snap.qd_rad_s),
            "tau_nm": list(snap.tau_nm),
            "drive_enable": snap.drive_enable,
            "guard_mask": snap.guard_mask,
            "log": b.get("log"),
            "socket": b.get("socket"),
            "config": b.get("config_source"),
            "rate_hz": self.cfg.loop.rate_hz,
            "started_utc": b.get("started_utc"),
            "uptime_s": time.time() - self.started,
            "last_crash": b.get("crash"),
            "server": {
                "pid": os.getpid(),
                "clients": len(self.clients),
                "planning": len(self.planning),
                "plans_overrunning": sum(1 for f in self.overrun if not f.done()),
                "plan_avg_s": self.plan_ema_s,
                "plan_lead_s": self.plan_lead_s(),
                **dict(self.counts),
            },
        }


# ================================================================================================
# process
# ================================================================================================
def start_server_process(listen: socket.socket, cmd_w: int, reply_r: int, boot: dict, params):
    """Start ``python -m sepa.service.control_socket`` with the listening socket and the link's
    server ends; ``boot`` goes on its stdin as JSON. Returns the Popen."""
    import subprocess

    boot = {**boot, "listen_fd": listen.fileno(), "cmd_fd": cmd_w, "reply_fd": reply_r}
    env = dict(os.environ)
    pkg_root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sepa.service.control_socket"],
        pass_fds=(listen.fileno(), cmd_w, reply_r),
        stdin=subprocess.PIPE,
        env=env,
        close_fds=True,
    )
    try:
        proc.stdin.write(json.dumps(boot).encode())
        proc.stdin.close()
    except BrokenPipeError:
        pass
    return proc


def _lower_priority(params) -> None:
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    try:
        if params.server_nice:
            os.nice(params.server_nice)
    except OSError:
        pass
    if params.server_cpus:
        try:
            os.sched_setaffinity(0, set(params.server_cpus))
        except (OSError, ValueError):
            pass


def main() -> int:
    serve_boot(json.loads(sys.stdin.buffer.read()))
    return 0


def serve_boot(boot: dict) -> None:
    """Serve until the daemon closes the link: the server process's work, given its ``boot`` (also
    run by a server the daemon forked, :func:`sepa.service.daemon_main.fork_server`)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the daemon decides when serving ends (pipe EOF)
    listen = socket.socket(fileno=boot["listen_fd"])
    server = ControlServer(boot, listen, boot["cmd_fd"], boot["reply_fd"])
    _lower_priority(server.params)
    threading.current_thread().name = "sepa-control-socket"
    # The planner threads share this process's GIL with the thread that serves the socket, e-stop
    # included. At CPython's default 5 ms switch interval, four big-table plans at once delayed a
    # status answer by up to 0.77 s in one measurement, at 0.5 ms by up to 0.23 s; bench/frames_bench.py
    # measures it in every `make bench`.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    server.serve()


if __name__ == "__main__":
    sys.exit(main())
