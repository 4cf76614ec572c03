"""The host's real-time setup, item by item: each check a pure function over a root directory.

Every check reads files below ``root`` (``/`` on the host; a fake ``proc``/``sys``/``dev`` tree in
the tests) plus what it is handed (the configuration's needs, this process's limits, the systemd
unit's limits, the CAN link's details), and returns one :class:`Finding`: its status, what it
found, and the fix in one line. Nothing here changes the host.

Statuses: ``ok``; ``warning`` (the loop runs, with more latency or less margin than it could);
``problem`` (something the configuration asks for will not happen, or the loop will miss
deadlines because of it); ``n/a`` (the configuration does not use it).

Units: latencies and the C-state exit latencies in µs, the latency timer in ms, memory in bytes.
"""

from __future__ import annotations

import json
import math
import os
import re
import resource
import shutil
import struct
import subprocess
from dataclasses import asdict, dataclass
from pathlib import Path

OK, WARNING, PROBLEM, NA = "ok", "warning", "problem", "n/a"
STATUSES = (OK, WARNING, PROBLEM, NA)

#: C-state exit latency below which waking from idle is negligible at any rate sepa runs, µs
IDLE_EXIT_OK_US = 10.0
#: default PM QoS CPU latency (nobody holds /dev/cpu_dma_latency), µs (PM_QOS_CPU_LATENCY_DEFAULT_VALUE)
DMA_LATENCY_DEFAULT_US = 2_000_000_000
#: where systemd looks for an installed unit (first found wins), relative to root; drop-ins beside
UNIT_DIRS = ("etc/systemd/system", "run/systemd/system", "usr/lib/systemd/system", "lib/systemd/system")
UNIT_NAME = "sepa.service"
CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23


@dataclass
class Finding:
    """One item of the host's setup. ``fix`` is one line, empty when nothing is to change."""

    item: str
    status: str
    value: str
    fix: str = ""
    source: str = ""  #: where it was read (file, unit, process)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class LoopNeeds:
    """What the configuration asks of the host."""

    rate_hz: float
    fifo_priority: int | None
    lock_memory: bool
    cpus: tuple[int, ...] | None
    backend: str
    serial_port: str | None = None
    can_interface: str | None = None
    can_channel: str | None = None
    can_bitrate_bit_s: int | None = None

    @property
    def period_us(self) -> float:
        return 1e6 / self.rate_hz

    @classmethod
    def from_config(cls, cfg) -> "LoopNeeds":
        """From a validated :class:`sepa.config.SepaConfig`."""
        rt, daq = cfg.loop.realtime, cfg.daq
        return cls(
            rate_hz=cfg.loop.rate_hz,
            fifo_priority=rt.fifo_priority or None,
            lock_memory=rt.lock_memory,
            cpus=tuple(rt.cpus) if rt.cpus else None,
            backend=daq.backend,
            serial_port=daq.port if daq.backend == "ad512" else None,
            can_interface=daq.interface if daq.backend == "canbridge" else None,
            can_channel=daq.channel if daq.backend == "canbridge" else None,
            can_bitrate_bit_s=daq.canbridge.bitrate_bit_s if daq.backend == "canbridge" else None,
        )


@dataclass(frozen=True)
class ProcessLimits:
    """This process's limits and capabilities (what `sepa run` started from this shell would get).

    Limits as (soft, hard), ``math.inf`` for RLIM_INFINITY; ``vm_size_bytes`` is this process's
    mapped memory after importing the daemon's modules (about what mlockall has to lock).
    """

    rtprio: tuple[float, float]
    memlock: tuple[float, float]
    cap_sys_nice: bool
    cap_ipc_lock: bool
    vm_size_bytes: int | None

    @classmethod
    def current(cls, root: Path = Path("/")) -> "ProcessLimits":
        def lim(which: int) -> tuple[float, float]:
            soft, hard = resource.getrlimit(which)
            inf = resource.RLIM_INFINITY
            return (math.inf if soft == inf else float(soft), math.inf if hard == inf else float(hard))

        status = _read(Path(root) / "proc/self/status") or ""
        caps = re.search(r"^CapEff:\s*([0-9a-fA-F]+)", status, re.M)
        eff = int(caps.group(1), 16) if caps else 0
        vm = re.search(r"^VmSize:\s*(\d+)\s*kB", status, re.M)
        return cls(
            rtprio=lim(resource.RLIMIT_RTPRIO),
            memlock=lim(resource.RLIMIT_MEMLOCK),
            cap_sys_nice=bool(eff >> CAP_SYS_NICE & 1),
            cap_ipc_lock=bool(eff >> CAP_IPC_LOCK & 1),
            vm_size_bytes=int(vm.group(1)) * 1024 if vm else None,
        )


@dataclass(frozen=True)
class UnitLimits:
    """What the systemd unit grants the service (unit file plus drop-ins, the last setting wins)."""

    path: str
    installed: bool  #: found where systemd loads units (else the shipped copy)
    rtprio: float | None  #: LimitRTPRIO soft value; None = not set (systemd's default, 0)
    memlock: float | None  #: LimitMEMLOCK soft value, bytes; math.inf for infinity
    restrict_realtime: bool = False
    user: str | None = None


# --- reading helpers ---------------------------------------------------------------------------


def _read(path: Path) -> str | None:
    try:
        return path.read_text().strip()
    except (OSError, UnicodeDecodeError):
        return None


def parse_cpulist(text: str | None) -> list[int]:
    """Kernel CPU list (``0-3,6``, ``""``) → sorted CPU numbers. Raises ValueError on garbage."""
    cpus: set[int] = set()
    for part in (text or "").strip().split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo, hi = part.split("-", 1)
            cpus.update(range(int(lo), int(hi) + 1))
        else:
            cpus.add(int(part))
    return sorted(cpus)


def format_cpulist(cpus) -> str:
    """Sorted CPU numbers → the kernel's compact form (``0-3,6``)."""
    cpus = sorted(set(cpus))
    runs, start = [], None
    for i, c in enumerate(cpus):
        if start is None:
            start = c
        if i + 1 == len(cpus) or cpus[i + 1] != c + 1:
            runs.append(f"{start}" if start == c else f"{start}-{c}")
            start = None
    return ",".join(runs)


def _cpu_dirs(root: Path) -> list[Path]:
    base = root / "sys/devices/system/cpu"
    try:
        return sorted((p for p in base.iterdir() if re.fullmatch(r"cpu\d+", p.name)), key=lambda p: int(p.name[3:]))
    except OSError:
        return []


def _online(root: Path) -> list[int]:
    text = _read(root / "sys/devices/system/cpu/online")
    if text is not None:
        return parse_cpulist(text)
    return [int(p.name[3:]) for p in _cpu_dirs(root)]


def _isolated(root: Path) -> list[int]:
    return parse_cpulist(_read(root / "sys/devices/system/cpu/isolated"))


def parse_systemd_size(value: str) -> float:
    """A systemd resource limit value (``infinity``, ``90``, ``64M``, ``soft:hard``) → its soft value."""
    value = value.strip().split(":", 1)[0].strip()
    if value == "infinity":
        return math.inf
    m = re.fullmatch(r"(\d+)\s*([KMGTPE]?)i?B?", value, re.I)
    if not m:
        raise ValueError(f"not a systemd limit value: {value!r}")
    return float(int(m.group(1)) * 1024 ** "_KMGTPE".index(m.group(2).upper() or "_"))


def parse_unit(texts: list[str], path: str, installed: bool) -> UnitLimits:
    """The [Service] limits of a unit and its drop-ins, in load order (a later setting wins)."""
    values: dict[str, str] = {}
    for text in texts:
        section = None
        for raw in text.splitlines():
            line = raw.strip()
            if not line or line[0] in "#;":
                continue
            if line.startswith("[") and line.endswith("]"):
                section = line[1:-1]
                continue
            if section == "Service" and "=" in line:
                key, val = line.split("=", 1)
                values[key.strip()] = val.strip()
    try:
        rtprio = parse_systemd_size(values["LimitRTPRIO"]) if values.get("LimitRTPRIO") else None
        memlock = parse_systemd_size(values["LimitMEMLOCK"]) if values.get("LimitMEMLOCK") else None
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return UnitLimits(
        path=path,
        installed=installed,
        rtprio=rtprio,
        memlock=memlock,
        restrict_realtime=values.get("RestrictRealtime", "no").lower() in ("yes", "true", "1", "on"),
        user=values.get("User") or None,
    )


def manager_defaults(root: Path) -> list[str]:
    """systemd's DefaultLimitRTPRIO / DefaultLimitMEMLOCK (``/etc/systemd/system.conf`` and its
    ``system.conf.d``), as [Service] lines that a unit's own settings then override."""
    files = [root / "etc/systemd/system.conf"]
    drop = root / "etc/systemd/system.conf.d"
    if drop.is_dir():
        files += sorted(drop.glob("*.conf"), key=lambda p: p.name)
    lines = ["[Service]"]
    for f in files:
        for raw in (_read(f) or "").splitlines():
            m = re.match(r"^\s*DefaultLimit(RTPRIO|MEMLOCK)\s*=\s*(\S+)", raw)
            if m:
                lines.append(f"Limit{m.group(1)}={m.group(2)}")
    return ["\n".join(lines)] if len(lines) > 1 else []


def find_unit(root: Path, shipped: Path | None = None) -> UnitLimits | None:
    """The installed ``sepa.service`` under ``root`` (with systemd's default limits and the unit's
    ``sepa.service.d/*.conf`` drop-ins), else the ``shipped`` copy (the source tree's
    systemd/sepa.service), else None."""
    defaults = manager_defaults(root)
    for d in UNIT_DIRS:
        unit = root / d / UNIT_NAME
        if unit.is_file():
            texts = defaults + [unit.read_text()]
            for dd in UNIT_DIRS:  # drop-ins from every unit directory, ordered by file name
                drop = root / dd / f"{UNIT_NAME}.d"
                if drop.is_dir():
                    texts += [p.read_text() for p in sorted(drop.glob("*.conf"), key=lambda p: p.name)]
            return parse_unit(texts, "/" + str(unit.relative_to(root)), installed=True)
    if shipped is not None and shipped.is_file():
        return parse_unit(defaults + [shipped.read_text()], str(shipped), installed=False)
    return None


def shipped_unit() -> Path | None:
    """The unit file of the source tree this sepa was installed from (an editable install), if any."""
    here = Path(__file__).resolve().parents[2] / "systemd" / UNIT_NAME
    return here if here.is_file() else None


def read_can_details(channel: str) -> dict | None:
    """``ip -details -json link show CHANNEL`` as a dict (None when ``ip`` is missing or fails)."""
    ip = shutil.which("ip")
    if ip is None:
        return None
    try:
        proc = subprocess.run(
            [ip, "-details", "-json", "link", "show", channel], capture_output=True, text=True, timeout=5
        )
        data = json.loads(proc.stdout) if proc.returncode == 0 else None
    except (OSError, subprocess.SubprocessError, ValueError):
        return None
    return data[0] if isinstance(data, list) and data else None


# --- the checks --------------------------------------------------------------------------------


def check_kernel(root: Path) -> Finding:
    """PREEMPT_RT (ok), a preemptible kernel (warning), or one that does not preempt (problem)."""
    version = _read(root / "proc/version") or ""
    tokens = version.split()
    realtime = _read(root / "sys/kernel/realtime")
    src = "/proc/version, /sys/kernel/realtime"
    release = tokens[2] if len(tokens) > 2 else "unknown"
    fix_rt = "boot a PREEMPT_RT kernel (Debian: apt install linux-image-rt-amd64, then reboot into it)"
    if realtime == "1" or "PREEMPT_RT" in tokens or ("PREEMPT" in tokens and "RT" in tokens):
        return Finding("kernel", OK, f"{release}: PREEMPT_RT", "", src)
    if "PREEMPT_DYNAMIC" in tokens:
        mode_text = _read(root / "sys/kernel/debug/sched/preempt")
        mode = re.search(r"\((\w+)\)", mode_text or "")
        if mode and mode.group(1) in ("none", "voluntary"):
            return Finding(
                "kernel",
                PROBLEM,
                f"{release}: PREEMPT_DYNAMIC running preempt={mode.group(1)}, not real-time",
                "boot with preempt=full at least; better " + fix_rt,
                src + ", /sys/kernel/debug/sched/preempt",
            )
        running = f"running preempt={mode.group(1)}" if mode else "mode unknown (debugfs not readable)"
        return Finding(
            "kernel",
            WARNING,
            f"{release}: PREEMPT_DYNAMIC, {running}, not PREEMPT_RT: wake-ups of hundreds of µs to ms under load",
            fix_rt,
            src,
        )
    if "PREEMPT" in tokens:
        return Finding("kernel", WARNING, f"{release}: PREEMPT (low-latency desktop), not PREEMPT_RT", fix_rt, src)
    return Finding(
        "kernel",
        PROBLEM,
        f"{release}: no kernel preemption (server kernel): wake-ups wait for system calls of other tasks to finish",
        fix_rt,
        src,
    )


def check_governor(root: Path) -> Finding:
    """Every CPU's cpufreq governor ``performance`` (ok), else warning; no cpufreq driver is ok."""
    govs = {p.name: _read(p / "cpufreq/scaling_governor") for p in _cpu_dirs(root)}
    govs = {k: v for k, v in govs.items() if v}
    src = "/sys/devices/system/cpu/cpu*/cpufreq/scaling_governor"
    if not govs:
        return Finding(
            "governor",
            OK,
            "no cpufreq driver: this kernel does not scale the clock (fixed frequency, or a VM whose host decides)",
            "",
            src,
        )
    other = {k: v for k, v in govs.items() if v != "performance"}
    if not other:
        return Finding("governor", OK, f"performance on all {len(govs)} CPUs", "", src)
    listed = ", ".join(f"{k} {v}" for k, v in other.items())
    return Finding(
        "governor",
        WARNING,
        f"{listed}: the clock ramps up only after the load, so cycles run slow and wake-ups from a low clock are late",
        "cpupower frequency-set -g performance (persist: cpufrequtils GOVERNOR=performance, or tuned)",
        src,
    )


def check_smt(root: Path) -> Finding:
    """SMT (hyper-threading) off or absent (ok), on (warning: the sibling's load slows the loop)."""
    ctl = _read(root / "sys/devices/system/cpu/smt/control")
    src = "/sys/devices/system/cpu/smt/control"
    if ctl == "on":
        return Finding(
            "smt",
            WARNING,
            "on: a sibling hardware thread shares the loop's core (its caches and "
            "execution units), stretching compute and wake-up",
            "boot with nosmt (or: echo off > /sys/devices/system/cpu/smt/control)",
            src,
        )
    if ctl in ("off", "forceoff"):
        return Finding("smt", OK, f"{ctl}", "", src)
    return Finding("smt", OK, f"{ctl or 'not reported'}: no SMT on this CPU", "", src)


def check_isolation(root: Path, needs: LoopNeeds) -> Finding:
    """An isolated CPU with the loop pinned to it (ok); none, or not pinned to it (warning);
    pinned to a CPU that is not online (problem: the pinning fails)."""
    online, isolated = _online(root), _isolated(root)
    nohz = parse_cpulist(_read(root / "sys/devices/system/cpu/nohz_full"))
    pins = list(needs.cpus or [])
    src = "/sys/devices/system/cpu/{online,isolated,nohz_full}, loop.realtime.cpus"
    iso = f"isolated: {format_cpulist(isolated) or 'none'}" + (f", nohz_full: {format_cpulist(nohz)}" if nohz else "")
    pinned = f"loop.realtime.cpus = {pins}" if pins else "loop not pinned (loop.realtime.cpus unset)"
    missing = [c for c in pins if c not in online]
    if missing:
        return Finding(
            "isolation",
            PROBLEM,
            f"{pinned} but CPU {format_cpulist(missing)} is not online "
            f"(online: {format_cpulist(online)}): the pinning is refused",
            "set loop.realtime.cpus to an "
            f"online, isolated CPU ({format_cpulist(isolated) or format_cpulist(online[-1:])})",
            src,
        )
    spare = online[-1:] if online else [1]
    if not isolated and len(online) < 2:
        return Finding(
            "isolation",
            WARNING,
            f"{iso}; one CPU online: other tasks share the loop's CPU",
            "use a machine with two or more CPUs, one of them isolated for the loop",
            src,
        )
    if not isolated:
        return Finding(
            "isolation",
            WARNING,
            f"{iso}; {pinned}: other tasks share the loop's CPU",
            f"boot with isolcpus={format_cpulist(spare)} nohz_full={format_cpulist(spare)} "
            f"rcu_nocbs={format_cpulist(spare)} and set loop.realtime.cpus = {spare}",
            src,
        )
    if not pins:
        return Finding(
            "isolation",
            WARNING,
            f"{iso}; {pinned}: the loop does not use the isolated CPU",
            f"set loop.realtime.cpus = [{isolated[-1]}]",
            src,
        )
    outside = [c for c in pins if c not in isolated]
    if outside:
        return Finding(
            "isolation",
            WARNING,
            f"{iso}; {pinned}: CPU {format_cpulist(outside)} is not isolated",
            f"set loop.realtime.cpus = [{isolated[-1]}]",
            src,
        )
    return Finding("isolation", OK, f"{iso}; {pinned}", "", src)


def check_irq_affinity(root: Path, needs: LoopNeeds) -> Finding:
    """No device interrupt may be taken on the loop's CPU (pinned, else the isolated ones)."""
    target = set(needs.cpus or []) or set(_isolated(root))
    src = "/proc/irq/*/effective_affinity_list (else smp_affinity_list)"
    if not target:
        return Finding("irq_affinity", NA, "no isolated or pinned CPU to keep interrupts off", "", src)
    offenders = []
    try:
        irqs = sorted((p for p in (root / "proc/irq").iterdir() if p.name.isdigit()), key=lambda p: int(p.name))
    except OSError:
        irqs = []
    for d in irqs:
        try:
            handlers = [p.name for p in d.iterdir() if p.is_dir()]
        except OSError:
            continue
        if not handlers:
            continue  # allocated, no handler: never fires
        aff = _read(d / "effective_affinity_list")
        if aff is None:
            aff = _read(d / "smp_affinity_list")
        try:
            cpus = set(parse_cpulist(aff))
        except ValueError:
            continue
        if cpus & target:
            offenders.append(f"{d.name} ({','.join(handlers)})")
    cpus_text = format_cpulist(target)
    if offenders:
        shown = ", ".join(offenders[:6]) + (f" and {len(offenders) - 6} more" if len(offenders) > 6 else "")
        keep = format_cpulist(set(_online(root)) - target) or "0"
        return Finding(
            "irq_affinity",
            WARNING,
            f"{len(offenders)} device interrupt(s) can run on CPU {cpus_text}: {shown}",
            f"for each: echo {keep} > /proc/irq/N/smp_affinity_list; irqbalance: IRQBALANCE_BANNED_CPULIST={cpus_text}",
            src,
        )
    return Finding("irq_affinity", OK, f"no device interrupt on CPU {cpus_text}", "", src)


def check_cpu_dma_latency(root: Path, needs: LoopNeeds) -> Finding:
    """The deepest C-state the CPUs may enter, given /dev/cpu_dma_latency: exit latency ≤ 10 µs ok,
    more warning, more than a tenth of the period problem."""
    src = "/dev/cpu_dma_latency, /sys/devices/system/cpu/cpu*/cpuidle/state*/{latency,disable}"
    try:
        raw = (root / "dev/cpu_dma_latency").read_bytes()[:4]
        qos = struct.unpack("<i", raw)[0] if len(raw) == 4 else None
    except OSError:
        qos = None
    worst, worst_name = -1.0, "none"
    for cpu in _cpu_dirs(root):
        for st in sorted((cpu / "cpuidle").glob("state*")):
            lat, dis = _read(st / "latency"), _read(st / "disable")
            if lat is None or not lat.isdigit() or dis == "1":
                continue
            lat_us = float(lat)
            if qos is not None and lat_us > qos:
                continue  # the PM QoS limit keeps the idle governor out of this state
            if lat_us > worst:
                worst, worst_name = lat_us, _read(st / "name") or st.name
    worst = max(worst, 0.0)
    held = "not held (default)" if qos in (None, DMA_LATENCY_DEFAULT_US) else f"held at {qos} µs"
    if qos is None:
        held = "unreadable"
    value = f"cpu_dma_latency {held}; deepest idle state allowed: {worst_name} ({worst:g} µs exit latency)"
    fix = (
        "hold /dev/cpu_dma_latency at 0 while the daemon runs (tuned-adm profile latency-performance), "
        "or boot with intel_idle.max_cstate=1 processor.max_cstate=1"
    )
    if worst <= IDLE_EXIT_OK_US:
        return Finding("cpu_dma_latency", OK, value, "", src)
    if worst > needs.period_us / 10:
        return Finding(
            "cpu_dma_latency", PROBLEM, value + f": over a tenth of the {needs.period_us:g} µs period", fix, src
        )
    return Finding("cpu_dma_latency", WARNING, value, fix, src)


def check_rt_throttling(root: Path) -> Finding:
    """sched_rt_runtime_us: off (-1) or ≥ 90 % of the period ok; 50–90 % warning; less problem."""
    runtime, period = (
        _read(root / "proc/sys/kernel/sched_rt_runtime_us"),
        _read(root / "proc/sys/kernel/sched_rt_period_us"),
    )
    src = "/proc/sys/kernel/sched_rt_{runtime,period}_us"
    try:
        rt, per = int(runtime), int(period or 1_000_000)
    except (TypeError, ValueError):
        return Finding(
            "rt_throttling",
            WARNING,
            f"unreadable (sched_rt_runtime_us {runtime!r})",
            "check /proc/sys/kernel/sched_rt_runtime_us",
            src,
        )
    if rt < 0:
        return Finding(
            "rt_throttling",
            OK,
            "off (sched_rt_runtime_us = -1): a runaway SCHED_FIFO thread is not "
            "stopped by the kernel; the systemd watchdog still restarts a stuck loop",
            "",
            src,
        )
    share = rt / per
    value = f"SCHED_FIFO threads may use {share:.0%} of each {per / 1e6:g} s (sched_rt_runtime_us = {rt})"
    if share >= 0.9:
        return Finding("rt_throttling", OK, value + ": only a runaway loop is throttled", "", src)
    fix = "sysctl -w kernel.sched_rt_runtime_us=950000 (persist in /etc/sysctl.d/)"
    if share >= 0.5:
        return Finding("rt_throttling", WARNING, value + ": a heavy loop may be throttled", fix, src)
    return Finding("rt_throttling", PROBLEM, value + ": the loop is throttled (stopped) once it uses that", fix, src)


def _fmt_limit(v: float | None) -> str:
    if v is None:
        return "unset"
    return "infinity" if math.isinf(v) else f"{v:g}"


def _fmt_bytes(v: float | None) -> str:
    if v is None:
        return "unset"
    if math.isinf(v):
        return "infinity"
    return f"{v / 2**20:.1f} MiB" if v >= 2**20 else f"{v / 1024:.0f} KiB"


def _unit_name(unit: UnitLimits) -> str:
    return f"the service unit {unit.path}" if unit.installed else f"the shipped unit {unit.path} (not installed)"


def check_rtprio(needs: LoopNeeds, process: ProcessLimits, unit: UnitLimits | None) -> Finding:
    """RLIMIT_RTPRIO for the service: the systemd unit's LimitRTPRIO when a unit is found (that is
    what the service user gets), else this process's limit. Below fifo_priority: problem."""
    p = needs.fifo_priority
    here = (
        f"this process: RLIMIT_RTPRIO soft {_fmt_limit(process.rtprio[0])}, "
        f"CAP_SYS_NICE {'yes' if process.cap_sys_nice else 'no'}"
    )
    if not p:
        return Finding(
            "rlimit_rtprio", NA, "loop.realtime.fifo_priority unset: the loop runs SCHED_OTHER", "", "config"
        )
    if unit is not None:
        src = f"{unit.path} LimitRTPRIO" + ("" if unit.installed else " (shipped unit; not installed)")
        granted = unit.rtprio if unit.rtprio is not None else 0
        value = f"{_unit_name(unit)} grants LimitRTPRIO={_fmt_limit(unit.rtprio)} for fifo_priority {p}; {here}"
        if unit.user in (None, "root"):
            return Finding("rlimit_rtprio", OK, value + "; the service runs as root (CAP_SYS_NICE)", "", src)
        if unit.restrict_realtime:
            return Finding(
                "rlimit_rtprio",
                PROBLEM,
                value + "; but RestrictRealtime=yes refuses SCHED_FIFO",
                f"set RestrictRealtime=no in {unit.path}",
                src,
            )
        if granted >= p:
            return Finding("rlimit_rtprio", OK, value, "", src)
        return Finding(
            "rlimit_rtprio",
            PROBLEM,
            value + ": SCHED_FIFO is refused, the loop runs SCHED_OTHER",
            f"set LimitRTPRIO={max(p, 90)} in [Service] of {unit.path} (systemctl daemon-reload)",
            src,
        )
    src = "this process (resource.getrlimit; no sepa.service found)"
    if process.cap_sys_nice or process.rtprio[0] >= p:
        return Finding("rlimit_rtprio", OK, f"{here}: SCHED_FIFO {p} permitted", "", src)
    return Finding(
        "rlimit_rtprio",
        PROBLEM,
        f"{here}: SCHED_FIFO {p} is refused, the loop runs SCHED_OTHER",
        f"install systemd/sepa.service (LimitRTPRIO=90), or for a shell: a line "
        f"'USER - rtprio {max(p, 90)}' in /etc/security/limits.d/sepa.conf",
        src,
    )


def check_memlock(needs: LoopNeeds, process: ProcessLimits, unit: UnitLimits | None) -> Finding:
    """RLIMIT_MEMLOCK for mlockall: infinity ok; finite but above the daemon's size warning (fails as
    it grows); below problem (mlockall fails). The unit's LimitMEMLOCK when found, else this process's."""
    if not needs.lock_memory:
        return Finding("rlimit_memlock", NA, "loop.realtime.lock_memory = false: memory is not locked", "", "config")
    size = process.vm_size_bytes
    need = f"this process maps {_fmt_bytes(size)}" if size else "this process's size unknown"
    if unit is not None:
        src = f"{unit.path} LimitMEMLOCK" + ("" if unit.installed else " (shipped unit; not installed)")
        limit = unit.memlock if unit.memlock is not None else 8 * 2**20  # systemd's default soft limit, 8 MiB
        who = f"{_unit_name(unit)} grants LimitMEMLOCK={_fmt_bytes(unit.memlock)}"
        if unit.user in (None, "root"):
            return Finding("rlimit_memlock", OK, f"{who}; the service runs as root (CAP_IPC_LOCK)", "", src)
        fix = f"set LimitMEMLOCK=infinity in [Service] of {unit.path} (systemctl daemon-reload)"
    else:
        src = "this process (resource.getrlimit; no sepa.service found)"
        limit = process.memlock[0]
        who = f"this process: RLIMIT_MEMLOCK soft {_fmt_bytes(limit)}, CAP_IPC_LOCK {'yes' if process.cap_ipc_lock else 'no'}"
        if process.cap_ipc_lock:
            return Finding("rlimit_memlock", OK, who, "", src)
        fix = "install systemd/sepa.service (LimitMEMLOCK=infinity), or 'USER - memlock unlimited' in /etc/security/limits.d/sepa.conf"
    if math.isinf(limit):
        return Finding("rlimit_memlock", OK, f"{who}; {need}", "", src)
    if size is not None and limit < size:
        return Finding(
            "rlimit_memlock", PROBLEM, f"{who}; {need}: mlockall fails, page faults can stall the loop", fix, src
        )
    return Finding(
        "rlimit_memlock", WARNING, f"{who}; {need}: mlockall(MCL_FUTURE) fails once the daemon maps more", fix, src
    )


def check_swap(root: Path, needs: LoopNeeds) -> Finding:
    """No swap ok; swap with the daemon's memory locked warning; swap without locking problem."""
    text = _read(root / "proc/swaps") or ""
    devices = [line.split()[0] for line in text.splitlines()[1:] if line.strip()]
    swappiness = _read(root / "proc/sys/vm/swappiness")
    src = "/proc/swaps, /proc/sys/vm/swappiness"
    if not devices:
        return Finding("swap", OK, "no swap", "", src)
    value = f"swap on {', '.join(devices)} (swappiness {swappiness or '?'})"
    fix = "swapoff -a and remove the swap lines from /etc/fstab"
    if needs.lock_memory:
        return Finding(
            "swap",
            WARNING,
            value + ": the loop's memory is locked, but its recorder and the rest of the machine can stall on swap-in",
            fix,
            src,
        )
    return Finding(
        "swap",
        PROBLEM,
        value + " and loop.realtime.lock_memory = false: the loop's pages can be swapped out",
        fix + " (or set loop.realtime.lock_memory = true)",
        src,
    )


def _resolve_under(root: Path, path: str, hops: int = 10) -> Path | None:
    """``path`` (absolute, as on the host) inside ``root``, symlinks followed within root; None if missing."""
    p = root / path.lstrip("/")
    for _ in range(hops):
        if p.is_symlink():
            target = os.readlink(p)
            p = Path(os.path.normpath((root / target.lstrip("/")) if target.startswith("/") else (p.parent / target)))
            continue
        return p if p.exists() else None
    return None


def check_serial_latency_timer(root: Path, needs: LoopNeeds) -> Finding:
    """The USB serial adapter's latency timer (16 ms by default) for the AD512 port: ≤ 1 ms ok; more
    warning; a period or more problem (a short reply waits that long in the adapter)."""
    if needs.backend != "ad512":
        return Finding("serial_latency_timer", NA, f"daq.backend = {needs.backend!r}: no serial link", "", "config")
    port = needs.serial_port
    if not port:
        return Finding("serial_latency_timer", PROBLEM, "daq.port unset", "set daq.port (e.g. /dev/ttyUSB0)", "config")
    dev = _resolve_under(root, port)
    if dev is None:
        return Finding(
            "serial_latency_timer",
            PROBLEM,
            f"daq.port {port} does not exist (adapter unplugged, or the emulator not running)",
            "plug in the adapter or point daq.port at it (ls /dev/serial/by-id/)",
            port,
        )
    tty = dev.name
    try:
        shown = "/" + str(dev.relative_to(root))
    except ValueError:
        shown = str(dev)
    lt_path = root / "sys/bus/usb-serial/devices" / tty / "latency_timer"
    src = f"/sys/bus/usb-serial/devices/{tty}/latency_timer"
    text = _read(lt_path)
    if text is None:
        return Finding(
            "serial_latency_timer",
            OK,
            f"{port} → {shown}: no latency timer (not a USB serial adapter: native UART, CDC ACM or pty)",
            "",
            src,
        )
    try:
        ms = int(text)
    except ValueError:
        return Finding(
            "serial_latency_timer",
            WARNING,
            f"{tty}: unreadable latency timer {text!r}",
            f"cat {src} (the adapter's driver, e.g. ftdi_sio, writes it)",
            src,
        )
    period_ms = needs.period_us / 1000
    value = f"{port} → {shown}: latency timer {ms} ms (period {period_ms:g} ms)"
    fix = (
        f"echo 1 > {src}; persist with a udev rule: ACTION==\"add\", SUBSYSTEM==\"usb-serial\", "
        f"DRIVER==\"ftdi_sio\", ATTR{{latency_timer}}=\"1\""
    )
    if ms <= 1:
        return Finding("serial_latency_timer", OK, value, "", src)
    if ms >= period_ms:
        return Finding(
            "serial_latency_timer", PROBLEM, value + ": a short reply waits up to that long in the adapter", fix, src
        )
    return Finding("serial_latency_timer", WARNING, value + ": short replies are delayed", fix, src)


CAN_STATES_OK = ("ERROR-ACTIVE",)
CAN_STATES_WARN = ("ERROR-WARNING", "ERROR-PASSIVE")


def check_can(root: Path, needs: LoopNeeds, details: dict | None) -> Finding:
    """The SocketCAN interface of a canbridge configuration: up, ERROR-ACTIVE and at the configured
    bitrate ok; error-warning/passive or a vcan warning; missing, down, bus-off or another bitrate
    problem. ``details``: the interface's ``ip -details -json link show`` object."""
    if needs.backend != "canbridge":
        return Finding("can", NA, f"daq.backend = {needs.backend!r}: no CAN link", "", "config")
    if needs.can_interface != "socketcan":
        return Finding(
            "can",
            NA,
            f"daq.interface = {needs.can_interface!r}: no CAN interface on this host (emulated or in another process)",
            "",
            "config",
        )
    ch, want = needs.can_channel, needs.can_bitrate_bit_s
    up_fix = f"ip link set {ch} up type can bitrate {want} restart-ms 100"
    src = f"/sys/class/net/{ch}/operstate, ip -details -json link show {ch}"
    net = root / "sys/class/net" / str(ch)
    if not net.exists():
        return Finding(
            "can",
            PROBLEM,
            f"no network interface {ch} (daq.channel)",
            "plug in the CAN adapter / load its driver (ip -br link shows the interfaces)",
            src,
        )
    oper = _read(net / "operstate") or "unknown"
    if details is None:
        return Finding(
            "can",
            WARNING,
            f"{ch}: operstate {oper}; state and bitrate unknown (no `ip` to ask)",
            "install iproute2",
            src,
        )
    info = details.get("linkinfo") or {}
    kind = info.get("info_kind")
    data = info.get("info_data") or {}
    if kind == "vcan":
        return Finding(
            "can",
            WARNING,
            f"{ch} is a virtual CAN interface (vcan): no bus, no bitrate",
            "set daq.channel to the adapter's interface (e.g. can0)",
            src,
        )
    if kind != "can":
        return Finding(
            "can",
            PROBLEM,
            f"{ch} is not a CAN interface (kind {kind!r})",
            "set daq.channel to the CAN adapter's interface",
            src,
        )
    state = data.get("state", "unknown")
    bitrate = (data.get("bittiming") or {}).get("bitrate")
    value = f"{ch}: operstate {oper}, {state}, bitrate {bitrate} bit/s (configured {want})"
    if oper != "up" or "UP" not in details.get("flags", ["UP"]):
        return Finding("can", PROBLEM, value + ": the interface is down", up_fix, src)
    if state in ("BUS-OFF", "STOPPED"):
        return Finding(
            "can", PROBLEM, value, f"check wiring and termination, then: ip link set {ch} down; {up_fix}", src
        )
    if bitrate != want:
        return Finding(
            "can",
            PROBLEM,
            value + ": not the configured bitrate",
            f"ip link set {ch} down; {up_fix} (or set daq.canbridge.bitrate_bit_s = {bitrate})",
            src,
        )
    if state in CAN_STATES_WARN:
        return Finding(
            "can",
            WARNING,
            value + ": bus errors",
            "check wiring, termination (120 Ω at both ends) and the other nodes' bitrate",
            src,
        )
    if state not in CAN_STATES_OK:
        return Finding("can", WARNING, value + ": an unknown controller state", f"ip -details link show {ch}", src)
    return Finding("can", OK, value, "", src)


def run_checks(
    root: Path, needs: LoopNeeds, process: ProcessLimits, unit: UnitLimits | None, can_details: dict | None = None
) -> list[Finding]:
    """Every check, in the order docs/realtime.md prepares a rig PC."""
    root = Path(root)
    return [
        check_kernel(root),
        check_governor(root),
        check_smt(root),
        check_isolation(root, needs),
        check_irq_affinity(root, needs),
        check_cpu_dma_latency(root, needs),
        check_rt_throttling(root),
        check_rtprio(needs, process, unit),
        check_memlock(needs, process, unit),
        check_swap(root, needs),
        check_serial_latency_timer(root, needs),
        check_can(root, needs, can_details),
    ]


def host_checks(needs: LoopNeeds, root: Path = Path("/")) -> list[Finding]:
    """:func:`run_checks` on the live host: this process's limits, the installed (else shipped) unit,
    and ``ip`` asked about the CAN interface when the configuration uses SocketCAN."""
    root = Path(root)
    details = read_can_details(needs.can_channel) if needs.can_interface == "socketcan" and needs.can_channel else None
    return run_checks(root, needs, ProcessLimits.current(root), find_unit(root, shipped_unit()), details)
