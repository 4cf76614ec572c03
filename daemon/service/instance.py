"""One daemon per robot: path resolution, single-instance locks, and the crash-detecting state file.

**Locks.** A running daemon holds ``flock`` locks (kernel-released when it dies, however it dies)
on one file per key in the lock directory: always ``socket:<socket path>``, and for hardware that
two daemons must not share, ``ad512:<serial device>`` or ``can:<interface>:<channel>``. The lock
file holds the holder's pid, socket and configuration (JSON), so a refused start says who runs.

**State file.** ``<state directory>/<instance>.json`` says ``"status": "running"`` while a daemon
runs and ``"stopped"`` after a clean exit. Finding ``running`` at start means the previous daemon
died without cleaning up (SIGKILL, watchdog, power loss): the new one records a ``crash_detected``
event with what the file knew (its pid, start, last state, log) and still comes up disarmed.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import re
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from sepa.errors import SepaError, UsageError
from sepa.recorder.mcap_format import MCAP_MAGIC

SOCKET_NAME = "sepa.sock"
#: longest path an AF_UNIX socket address holds (sun_path is 108 bytes with its NUL)
MAX_SOCKET_PATH = 107


class InstanceRunning(SepaError):
    """Another daemon holds a lock this one needs (the message names it)."""


def _first_dir(env_value: str | None) -> Path | None:
    if not env_value:
        return None
    first = env_value.split(":")[0]
    return Path(first) if first else None


def default_socket_path(environ=None) -> Path:
    env = os.environ if environ is None else environ
    runtime = _first_dir(env.get("RUNTIME_DIRECTORY"))
    if runtime is not None:
        return runtime / SOCKET_NAME
    if os.geteuid() == 0:
        return Path("/run/sepa") / SOCKET_NAME
    xdg = env.get("XDG_RUNTIME_DIR")
    if xdg:
        return Path(xdg) / "sepa" / SOCKET_NAME
    return Path(f"/tmp/sepa-{os.geteuid()}") / SOCKET_NAME


def default_state_directory(environ=None) -> Path:
    env = os.environ if environ is None else environ
    state = _first_dir(env.get("STATE_DIRECTORY"))
    if state is not None:
        return state
    if os.geteuid() == 0:
        return Path("/var/lib/sepa")
    xdg = env.get("XDG_STATE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".local" / "state"
    return base / "sepa"


def resolve_socket_path(service) -> Path:
    """The control socket of a configuration's ``[service]`` (absolute; UsageError if too long)."""
    path = Path(service.socket_path) if service.socket_path else default_socket_path()
    path = path.absolute()
    if len(os.fsencode(str(path))) > MAX_SOCKET_PATH:
        raise UsageError(
            f"service.socket_path: {path} is longer than the {MAX_SOCKET_PATH} bytes an AF_UNIX "
            "socket address holds: choose a shorter path"
        )
    return path


def hardware_key(cfg) -> str | None:
    """The key of the hardware a configuration drives, or None when it is process-private (sim)."""
    daq = cfg.daq
    if daq.backend == "ad512" and daq.port:
        return f"ad512:{os.path.realpath(daq.port)}"
    if daq.backend == "canbridge" and daq.interface != "virtual":
        return f"can:{daq.interface}:{daq.channel}"
    return None


def _key_file_name(key: str) -> str:
    readable = re.sub(r"[^A-Za-z0-9_.-]+", "_", key).strip("_")[:60]
    digest = hashlib.sha1(key.encode()).hexdigest()[:10]
    return f"sepa-{readable}-{digest}"


@dataclass
class InstancePaths:
    """Where one daemon's files are (absolute)."""

    socket: Path
    lock_directory: Path
    state_directory: Path
    keys: list[str]  #: lock keys: the socket's, then the hardware's (if any)
    instance: str  #: file-name stem of this instance (from its main key)

    @property
    def state_file(self) -> Path:
        return self.state_directory / f"{self.instance}.json"

    @property
    def output_file(self) -> Path:
        """Where a background daemon's stdout/stderr go."""
        return self.state_directory / f"{self.instance}.out"

    def lock_file(self, key: str) -> Path:
        return self.lock_directory / f"{_key_file_name(key)}.lock"


def instance_paths(cfg) -> InstancePaths:
    svc = cfg.service
    sock = resolve_socket_path(svc)
    lock_dir = Path(svc.lock_directory).absolute() if svc.lock_directory else sock.parent
    state_dir = Path(svc.state_directory).absolute() if svc.state_directory else default_state_directory().absolute()
    keys = [f"socket:{sock}"]
    hw = hardware_key(cfg)
    if hw is not None:
        keys.append(hw)
    return InstancePaths(sock, lock_dir, state_dir, keys, _key_file_name(hw or keys[0]))


def ensure_directory(path: Path, mode: int = 0o750, what: str = "directory") -> None:
    try:
        path.mkdir(mode=mode, parents=True, exist_ok=True)
    except OSError as exc:
        raise SepaError(f"cannot create the {what} {path}: {exc.strerror}") from None


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


# --- locks ---------------------------------------------------------------------------------------
def read_lock_info(path: Path) -> dict | None:
    try:
        text = path.read_text()
    except OSError:
        return None
    try:
        info = json.loads(text)
    except ValueError:
        return None
    return info if isinstance(info, dict) else None


def lock_is_held(path: Path) -> bool:
    """True when some process holds the flock on ``path`` (a quick try-lock, released at once)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError as exc:
        return exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN)
    finally:
        os.close(fd)
    return False


@dataclass
class InstanceLock:
    """The flock locks of one daemon; :meth:`acquire` refuses when another daemon holds any."""

    paths: InstancePaths
    _fds: list[int] = field(default_factory=list)

    def acquire(self, info: dict) -> None:
        ensure_directory(self.paths.lock_directory, what="lock directory")
        try:
            for key in self.paths.keys:
                self._take(key, info)
        except BaseException:
            self.release()
            raise

    def _take(self, key: str, info: dict) -> None:
        path = self.paths.lock_file(key)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise SepaError(f"cannot open the lock file {path}: {exc.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise SepaError(f"cannot lock {path}: {exc.strerror}") from None
            holder = read_lock_info(path) or {}
            who = f"pid {holder.get('pid', '?')}"
            if holder.get("socket"):
                who += f", socket {holder['socket']}"
            if holder.get("config"):
                who += f", config {holder['config']}"
            raise InstanceRunning(
                f"another sepa daemon already runs on {key} ({who}; lock {path}): stop it first (sepa stop)"
            ) from None
        os.ftruncate(fd, 0)
        os.write(fd, (json.dumps({**info, "key": key}) + "\n").encode())
        self._fds.append(fd)

    def release(self) -> None:
        for fd in self._fds:
            try:
                os.close(fd)
            except OSError:
                pass
        self._fds.clear()


def paths_for_socket(socket_path: str | Path) -> InstancePaths:
    """The paths of the daemon serving ``socket_path`` as far as they follow from it (lock in its directory)."""
    sock = Path(socket_path).absolute()
    key = f"socket:{sock}"
    return InstancePaths(sock, sock.parent, default_state_directory().absolute(), [key], _key_file_name(key))


def running_daemon(paths: InstancePaths) -> dict | None:
    """The lock info of the daemon on ``paths.socket`` if one holds its lock, else None."""
    path = paths.lock_file(paths.keys[0])
    if not lock_is_held(path):
        return None
    return read_lock_info(path) or {}


# --- state file ------------------------------------------------------------------------------
class StateFile:
    """The JSON state file: ``running`` while a daemon runs, ``stopped`` after it ended cleanly."""

    def __init__(self, path: Path):
        self.path = path

    def read(self) -> dict | None:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return None
        return data if isinstance(data, dict) else None

    def crash_info(self) -> dict | None:
        """What is known about a previous daemon that did not end cleanly (its file still says
        ``running``, or ``failed`` with the error), or None."""
        prev = self.read()
        if not prev or prev.get("status") not in ("running", "failed"):
            return None
        info = {
            k: prev.get(k)
            for k in ("pid", "started_utc", "updated_utc", "state", "log", "config", "socket", "error", "shm")
            if prev.get(k) is not None
        }
        info["previous_status"] = prev["status"]
        info["state_file"] = str(self.path)
        log = prev.get("log")
        if log:
            info["log_complete"] = log_is_complete(Path(log))
            if info["log_complete"] is False:
                info["hint"] = f"the previous log is truncated: sepa log salvage {log}"
        return info

    def start(self, **fields) -> None:
        """Replace the file with ``fields`` (a new run)."""
        self._write(dict(fields))

    def update(self, **fields) -> None:
        """Merge ``fields`` into the file as it is now (the daemon and its server both update it)."""
        data = self.read() or {}
        data.update(fields)
        self._write(data)

    def _write(self, data: dict) -> None:
        data["updated_utc"] = utc_now()
        ensure_directory(self.path.parent, what="state directory")
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data, indent=1, default=str) + "\n")
        os.replace(tmp, self.path)


def log_is_complete(path: Path) -> bool | None:
    """True when the MCAP file ends with its closing magic, False when cut short, None if missing."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            if size < 8:
                return False
            f.seek(size - 8)
            return f.read(8) == MCAP_MAGIC
    except OSError:
        return None


def wait_for_exit(pid: int, timeout_s: float) -> bool:
    """Wait until process ``pid`` has exited (zombies count as exited). True if it did in time."""
    try:
        pidfd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    except (OSError, AttributeError):
        pidfd = None
    if pidfd is not None:
        import select

        try:
            return bool(select.select([pidfd], [], [], max(0.0, timeout_s))[0])
        finally:
            os.close(pidfd)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not _alive(pid):
            return True
        time.sleep(0.05)
    return not _alive(pid)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False
