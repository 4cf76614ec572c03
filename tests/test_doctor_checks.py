"""sepa.doctor.checks against fake /proc, /sys and /dev trees: every item in each of its states."""

from __future__ import annotations

import json
import math
import os
import struct
from dataclasses import replace
from pathlib import Path

import pytest

from sepa.doctor import checks as ck
from sepa.doctor.checks import NA, OK, PROBLEM, STATUSES, WARNING, LoopNeeds, ProcessLimits, UnitLimits

NEEDS = LoopNeeds(rate_hz=1000.0, fifo_priority=80, lock_memory=True, cpus=None, backend="sim")
PROC_CAPLESS = ProcessLimits(
    rtprio=(0.0, 0.0), memlock=(8 * 2**20, 8 * 2**20), cap_sys_nice=False, cap_ipc_lock=False, vm_size_bytes=200 * 2**20
)
SERVICE = UnitLimits(
    path="/etc/systemd/system/sepa.service", installed=True, rtprio=90.0, memlock=math.inf, user="sepa"
)


def tree(root: Path, files: dict[str, str | bytes]) -> Path:
    """Write ``files`` (path relative to root → content) below root; returns root."""
    for rel, content in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            p.write_bytes(content)
        else:
            p.write_text(content)
    return root


def cpus(n: int = 4, **extra) -> dict[str, str]:
    files = {f"sys/devices/system/cpu/cpu{i}/uevent": "" for i in range(n)}
    files["sys/devices/system/cpu/online"] = f"0-{n - 1}\n"
    files.update(extra)
    return files


def assert_finding(f: ck.Finding, status: str, *words: str) -> None:
    assert f.status == status, f
    assert f.status in STATUSES
    for w in words:
        assert w in f.value, (w, f.value)
    if status in (WARNING, PROBLEM):
        assert f.fix and "\n" not in f.fix, f  # a fix, in one line
    if status == OK:
        assert f.fix == ""


# --- helpers -------------------------------------------------------------------------------------


def test_cpulist_round_trip():
    assert ck.parse_cpulist("0-3,6,8-9\n") == [0, 1, 2, 3, 6, 8, 9]
    assert ck.parse_cpulist("") == [] and ck.parse_cpulist(None) == []
    assert ck.format_cpulist([9, 0, 1, 2, 3, 6, 8]) == "0-3,6,8-9"
    with pytest.raises(ValueError):
        ck.parse_cpulist("zero")


def test_systemd_limit_values():
    assert ck.parse_systemd_size("infinity") == math.inf
    assert ck.parse_systemd_size("90") == 90
    assert ck.parse_systemd_size("64M") == 64 * 2**20
    assert ck.parse_systemd_size("8K:16K") == 8192
    with pytest.raises(ValueError):
        ck.parse_systemd_size("lots")


# --- kernel --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "files, status, word",
    [
        ({"proc/version": "Linux version 6.1.0-rt-amd64 (x) #1 SMP PREEMPT_RT Debian"}, OK, "PREEMPT_RT"),
        (
            {"proc/version": "Linux version 6.12.0 (x) #1 SMP PREEMPT_DYNAMIC", "sys/kernel/realtime": "1"},
            OK,
            "PREEMPT_RT",
        ),
        ({"proc/version": "Linux version 4.19.0-rt (x) #1 SMP PREEMPT RT"}, OK, "PREEMPT_RT"),
        ({"proc/version": "Linux version 6.8.0 (x) #1 SMP PREEMPT_DYNAMIC Mon"}, WARNING, "mode unknown"),
        (
            {
                "proc/version": "Linux version 6.8.0 (x) #1 SMP PREEMPT_DYNAMIC",
                "sys/kernel/debug/sched/preempt": "none voluntary (full)",
            },
            WARNING,
            "preempt=full",
        ),
        (
            {
                "proc/version": "Linux version 6.8.0 (x) #1 SMP PREEMPT_DYNAMIC",
                "sys/kernel/debug/sched/preempt": "none (voluntary) full",
            },
            PROBLEM,
            "preempt=voluntary",
        ),
        ({"proc/version": "Linux version 5.10.0 (x) #1 SMP PREEMPT Tue"}, WARNING, "low-latency"),
        ({"proc/version": "Linux version 5.10.0-amd64 (x) #1 SMP Debian"}, PROBLEM, "no kernel preemption"),
    ],
)
def test_kernel(tmp_path, files, status, word):
    f = ck.check_kernel(tree(tmp_path, files))
    assert_finding(f, status, word)


# --- governor, SMT ---------------------------------------------------------------------------


def test_governor_no_cpufreq_is_ok(tmp_path):
    assert_finding(ck.check_governor(tree(tmp_path, cpus(2))), OK, "no cpufreq")


def test_governor_performance_everywhere_is_ok(tmp_path):
    files = cpus(2, **{f"sys/devices/system/cpu/cpu{i}/cpufreq/scaling_governor": "performance\n" for i in range(2)})
    assert_finding(ck.check_governor(tree(tmp_path, files)), OK, "performance on all 2 CPUs")


def test_governor_powersave_is_a_warning_naming_the_cpu(tmp_path):
    files = cpus(
        2,
        **{
            "sys/devices/system/cpu/cpu0/cpufreq/scaling_governor": "performance",
            "sys/devices/system/cpu/cpu1/cpufreq/scaling_governor": "powersave",
        },
    )
    f = ck.check_governor(tree(tmp_path, files))
    assert_finding(f, WARNING, "cpu1 powersave")
    assert "cpu0" not in f.value and "performance" in f.fix


@pytest.mark.parametrize("control, status", [("on", WARNING), ("off", OK), ("forceoff", OK), ("notsupported", OK)])
def test_smt(tmp_path, control, status):
    f = ck.check_smt(tree(tmp_path, {"sys/devices/system/cpu/smt/control": control + "\n"}))
    assert_finding(f, status, control)
    if status == WARNING:
        assert "nosmt" in f.fix


def test_smt_not_reported_is_ok(tmp_path):
    assert_finding(ck.check_smt(tmp_path), OK, "not reported")


# --- isolation and IRQ affinity ------------------------------------------------------------------


def test_isolation_none(tmp_path):
    f = ck.check_isolation(tree(tmp_path, cpus(4, **{"sys/devices/system/cpu/isolated": "\n"})), NEEDS)
    assert_finding(f, WARNING, "isolated: none")
    assert "isolcpus=3" in f.fix and "loop.realtime.cpus = [3]" in f.fix


def test_isolation_on_one_cpu_cannot_isolate(tmp_path):
    f = ck.check_isolation(tree(tmp_path, cpus(1)), NEEDS)
    assert_finding(f, WARNING, "one CPU online")
    assert "isolcpus" not in f.fix


def test_isolation_isolated_but_loop_not_pinned(tmp_path):
    root = tree(tmp_path, cpus(4, **{"sys/devices/system/cpu/isolated": "2-3"}))
    f = ck.check_isolation(root, NEEDS)
    assert_finding(f, WARNING, "isolated: 2-3", "not pinned")
    assert "loop.realtime.cpus = [3]" in f.fix


def test_isolation_pinned_to_an_isolated_cpu(tmp_path):
    root = tree(tmp_path, cpus(4, **{"sys/devices/system/cpu/isolated": "3", "sys/devices/system/cpu/nohz_full": "3"}))
    assert_finding(ck.check_isolation(root, replace(NEEDS, cpus=(3,))), OK, "isolated: 3", "nohz_full: 3", "[3]")


def test_isolation_pinned_to_a_cpu_that_is_not_isolated(tmp_path):
    root = tree(tmp_path, cpus(4, **{"sys/devices/system/cpu/isolated": "3"}))
    assert_finding(ck.check_isolation(root, replace(NEEDS, cpus=(1,))), WARNING, "CPU 1 is not isolated")


def test_isolation_pinned_to_an_offline_cpu_is_a_problem(tmp_path):
    root = tree(tmp_path, cpus(2, **{"sys/devices/system/cpu/isolated": "1"}))
    f = ck.check_isolation(root, replace(NEEDS, cpus=(5,)))
    assert_finding(f, PROBLEM, "CPU 5 is not online", "online: 0-1")


def irq(n: int, affinity: str, handler: str | None = "eth0", effective: str | None = None) -> dict[str, str]:
    files = {f"proc/irq/{n}/smp_affinity_list": affinity}
    if effective is not None:
        files[f"proc/irq/{n}/effective_affinity_list"] = effective
    if handler:
        files[f"proc/irq/{n}/{handler}/.keep"] = ""
    return files


def test_irq_affinity_without_an_isolated_or_pinned_cpu_is_na(tmp_path):
    root = tree(tmp_path, cpus(4, **irq(24, "0-3")))
    assert_finding(ck.check_irq_affinity(root, NEEDS), NA)


def test_irq_affinity_an_interrupt_on_the_isolated_cpu_is_a_warning(tmp_path):
    root = tree(
        tmp_path,
        cpus(
            4,
            **{"sys/devices/system/cpu/isolated": "3"},
            **irq(24, "0-3", "eth0"),
            **irq(25, "0-3", "xhci_hcd", effective="0"),
        ),
    )
    f = ck.check_irq_affinity(root, NEEDS)
    assert_finding(f, WARNING, "1 device interrupt", "24 (eth0)")
    assert "25" not in f.value  # its effective affinity is CPU 0
    assert "echo 0-2 > /proc/irq/N/smp_affinity_list" in f.fix


def test_irq_affinity_moved_off_the_pinned_cpu_is_ok(tmp_path):
    root = tree(tmp_path, cpus(4, **irq(24, "0-1"), **irq(30, "2", handler=None)))  # 30: no handler, never fires
    assert_finding(ck.check_irq_affinity(root, replace(NEEDS, cpus=(2,))), OK, "no device interrupt on CPU 2")


# --- cpu_dma_latency -------------------------------------------------------------------------


def idle_states(latencies_us: list[int], disabled: tuple[int, ...] = (), n: int = 2) -> dict[str, str]:
    files = {}
    for c in range(n):
        for i, lat in enumerate(latencies_us):
            base = f"sys/devices/system/cpu/cpu{c}/cpuidle/state{i}"
            files.update(
                {f"{base}/name": f"C{i}", f"{base}/latency": str(lat), f"{base}/disable": "1" if i in disabled else "0"}
            )
    return files


def qos(us: int) -> dict[str, bytes]:
    return {"dev/cpu_dma_latency": struct.pack("<i", us)}


def test_cpu_dma_latency_shallow_states_only_is_ok(tmp_path):
    root = tree(tmp_path, {**cpus(2), **idle_states([0, 1]), **qos(ck.DMA_LATENCY_DEFAULT_US)})
    assert_finding(ck.check_cpu_dma_latency(root, NEEDS), OK, "not held", "C1 (1 µs")


def test_cpu_dma_latency_held_at_zero_keeps_deep_states_out(tmp_path):
    root = tree(tmp_path, {**cpus(2), **idle_states([0, 2, 80, 600]), **qos(0)})
    assert_finding(ck.check_cpu_dma_latency(root, NEEDS), OK, "held at 0 µs", "C0 (0 µs")


def test_cpu_dma_latency_a_disabled_deep_state_does_not_count(tmp_path):
    root = tree(tmp_path, {**cpus(2), **idle_states([0, 2, 600], disabled=(2,)), **qos(ck.DMA_LATENCY_DEFAULT_US)})
    assert_finding(ck.check_cpu_dma_latency(root, NEEDS), OK, "C1 (2 µs")


def test_cpu_dma_latency_moderate_c_state_is_a_warning(tmp_path):
    root = tree(tmp_path, {**cpus(2), **idle_states([0, 2, 50]), **qos(ck.DMA_LATENCY_DEFAULT_US)})
    assert_finding(ck.check_cpu_dma_latency(root, NEEDS), WARNING, "C2 (50 µs")


def test_cpu_dma_latency_deep_c_state_against_the_period_is_a_problem(tmp_path):
    root = tree(tmp_path, {**cpus(2), **idle_states([0, 2, 50, 200]), **qos(ck.DMA_LATENCY_DEFAULT_US)})
    f = ck.check_cpu_dma_latency(root, NEEDS)
    assert_finding(f, PROBLEM, "C3 (200 µs", "tenth of the 1000 µs period")
    # the same states at 100 Hz (10 ms period): 200 µs is not a tenth of it
    assert ck.check_cpu_dma_latency(root, replace(NEEDS, rate_hz=100.0)).status == WARNING
    # held at 60 µs: C3 is out, C2 (50 µs) the deepest left
    tree(tmp_path, qos(60))
    assert_finding(ck.check_cpu_dma_latency(root, NEEDS), WARNING, "held at 60 µs", "C2 (50 µs")


# --- RT throttling ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "runtime, status, word",
    [
        ("-1", OK, "off"),
        ("950000", OK, "95%"),
        ("600000", WARNING, "60%"),
        ("0", PROBLEM, "0%"),
        ("garbage", WARNING, "unreadable"),
    ],
)
def test_rt_throttling(tmp_path, runtime, status, word):
    root = tree(
        tmp_path, {"proc/sys/kernel/sched_rt_runtime_us": runtime, "proc/sys/kernel/sched_rt_period_us": "1000000"}
    )
    assert_finding(ck.check_rt_throttling(root), status, word)


# --- the systemd unit and the limits -------------------------------------------------------------

UNIT = "[Unit]\nDescription=x\n[Service]\nUser=sepa\nLimitRTPRIO=90\nLimitMEMLOCK=infinity\n# LimitRTPRIO=1\n"


def test_find_unit_prefers_the_installed_unit_and_applies_drop_ins(tmp_path):
    shipped = tree(tmp_path / "src", {"systemd/sepa.service": UNIT}) / "systemd/sepa.service"
    root = tmp_path / "root"
    root.mkdir()
    u = ck.find_unit(root, shipped)
    assert u == UnitLimits(str(shipped), False, 90.0, math.inf, False, "sepa")
    assert ck.find_unit(root, None) is None
    tree(
        root,
        {
            "etc/systemd/system/sepa.service": UNIT,
            "etc/systemd/system/sepa.service.d/10-limits.conf": "[Service]\nLimitRTPRIO=50\nLimitMEMLOCK=64M\n",
            "etc/systemd/system/sepa.service.d/20-rt.conf": "[Service]\nRestrictRealtime=yes\n",
        },
    )
    u = ck.find_unit(root, shipped)
    assert (u.path, u.installed, u.rtprio, u.memlock, u.restrict_realtime) == (
        "/etc/systemd/system/sepa.service",
        True,
        50.0,
        64 * 2**20,
        True,
    )


def test_systemd_default_limits_apply_where_the_unit_sets_none(tmp_path):
    root = tree(
        tmp_path,
        {
            "etc/systemd/system.conf": "[Manager]\n#DefaultLimitRTPRIO=\nDefaultLimitRTPRIO=20\n",
            "etc/systemd/system.conf.d/mem.conf": "[Manager]\nDefaultLimitMEMLOCK=16M\n",
            "usr/lib/systemd/system/sepa.service": "[Service]\nUser=sepa\nLimitRTPRIO=95\n",
        },
    )
    u = ck.find_unit(root)
    assert (u.path, u.rtprio, u.memlock) == ("/usr/lib/systemd/system/sepa.service", 95.0, 16 * 2**20)


def test_a_bad_unit_value_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"x\.service: not a systemd limit value: 'lots'"):
        ck.parse_unit(["[Service]\nLimitRTPRIO=lots\n"], "x.service", True)


def test_process_limits_read_capabilities_and_size_from_proc_self_status(tmp_path):
    caps = 1 << ck.CAP_SYS_NICE
    root = tree(tmp_path, {"proc/self/status": f"Name:\tpython\nVmSize:\t  2048 kB\nCapEff:\t{caps:016x}\n"})
    p = ProcessLimits.current(root)
    assert (p.cap_sys_nice, p.cap_ipc_lock, p.vm_size_bytes) == (True, False, 2048 * 1024)
    assert len(p.rtprio) == 2 and len(p.memlock) == 2


def test_rtprio_states():
    assert_finding(ck.check_rtprio(replace(NEEDS, fifo_priority=None), PROC_CAPLESS, SERVICE), NA)
    f = ck.check_rtprio(NEEDS, PROC_CAPLESS, SERVICE)
    assert_finding(f, OK, "LimitRTPRIO=90", "this process: RLIMIT_RTPRIO soft 0")
    assert f.source.startswith("/etc/systemd/system/sepa.service")  # says which limit it reports
    f = ck.check_rtprio(NEEDS, PROC_CAPLESS, replace(SERVICE, rtprio=50.0))
    assert_finding(f, PROBLEM, "LimitRTPRIO=50", "SCHED_OTHER")
    assert "LimitRTPRIO=90" in f.fix
    assert_finding(ck.check_rtprio(NEEDS, PROC_CAPLESS, replace(SERVICE, rtprio=None)), PROBLEM, "LimitRTPRIO=unset")
    assert_finding(
        ck.check_rtprio(NEEDS, PROC_CAPLESS, replace(SERVICE, restrict_realtime=True)), PROBLEM, "RestrictRealtime"
    )
    assert_finding(ck.check_rtprio(NEEDS, PROC_CAPLESS, replace(SERVICE, rtprio=None, user="root")), OK, "root")
    shipped = replace(SERVICE, path="/src/systemd/sepa.service", installed=False)
    assert_finding(ck.check_rtprio(NEEDS, PROC_CAPLESS, shipped), OK, "shipped unit", "not installed")
    # no unit at all: this process's limit
    f = ck.check_rtprio(NEEDS, PROC_CAPLESS, None)
    assert_finding(f, PROBLEM, "RLIMIT_RTPRIO soft 0", "refused")
    assert f.source.startswith("this process")
    assert_finding(ck.check_rtprio(NEEDS, replace(PROC_CAPLESS, rtprio=(99.0, 99.0)), None), OK, "permitted")
    assert_finding(ck.check_rtprio(NEEDS, replace(PROC_CAPLESS, cap_sys_nice=True), None), OK, "CAP_SYS_NICE yes")


def test_memlock_states():
    assert_finding(ck.check_memlock(replace(NEEDS, lock_memory=False), PROC_CAPLESS, SERVICE), NA)
    assert_finding(ck.check_memlock(NEEDS, PROC_CAPLESS, SERVICE), OK, "LimitMEMLOCK=infinity", "200.0 MiB")
    f = ck.check_memlock(NEEDS, PROC_CAPLESS, replace(SERVICE, memlock=float(512 * 2**20)))
    assert_finding(f, WARNING, "512.0 MiB", "once the daemon maps more")
    assert "LimitMEMLOCK=infinity" in f.fix
    assert_finding(
        ck.check_memlock(NEEDS, PROC_CAPLESS, replace(SERVICE, memlock=float(64 * 2**20))), PROBLEM, "mlockall fails"
    )
    assert_finding(ck.check_memlock(NEEDS, PROC_CAPLESS, replace(SERVICE, memlock=None)), PROBLEM, "unset")
    assert_finding(ck.check_memlock(NEEDS, PROC_CAPLESS, None), PROBLEM, "RLIMIT_MEMLOCK soft 8.0 MiB")
    assert_finding(ck.check_memlock(NEEDS, replace(PROC_CAPLESS, cap_ipc_lock=True), None), OK, "CAP_IPC_LOCK yes")
    assert_finding(ck.check_memlock(NEEDS, replace(PROC_CAPLESS, memlock=(math.inf, math.inf)), None), OK, "infinity")


# --- swap ----------------------------------------------------------------------------------------

SWAPS_HEAD = "Filename\t\t\t\tType\t\tSize\t\tUsed\t\tPriority\n"


def test_swap_states(tmp_path):
    root = tree(tmp_path, {"proc/swaps": SWAPS_HEAD, "proc/sys/vm/swappiness": "60"})
    assert_finding(ck.check_swap(root, NEEDS), OK, "no swap")
    tree(root, {"proc/swaps": SWAPS_HEAD + "/dev/sda3  partition\t8388604\t0\t-2\n"})
    assert_finding(ck.check_swap(root, NEEDS), WARNING, "/dev/sda3", "swappiness 60", "memory is locked")
    f = ck.check_swap(root, replace(NEEDS, lock_memory=False))
    assert_finding(f, PROBLEM, "lock_memory = false")
    assert "swapoff -a" in f.fix


# --- serial latency timer ------------------------------------------------------------------------

AD512 = replace(NEEDS, backend="ad512", serial_port="/dev/ttyUSB0", rate_hz=500.0)


def test_serial_not_used_is_na(tmp_path):
    assert_finding(ck.check_serial_latency_timer(tmp_path, NEEDS), NA, "no serial link")


def test_serial_port_unset_or_missing_is_a_problem(tmp_path):
    assert_finding(ck.check_serial_latency_timer(tmp_path, replace(AD512, serial_port=None)), PROBLEM, "unset")
    assert_finding(ck.check_serial_latency_timer(tmp_path, AD512), PROBLEM, "/dev/ttyUSB0 does not exist")


def test_serial_without_a_latency_timer_is_ok(tmp_path):
    root = tree(tmp_path, {"dev/pts/3": ""})
    (root / "tmp").mkdir()
    os.symlink("/dev/pts/3", root / "tmp/sepa-ad512")  # the emulator's pty link
    f = ck.check_serial_latency_timer(root, replace(AD512, serial_port="/tmp/sepa-ad512"))
    assert_finding(f, OK, "→ /dev/pts/3", "no latency timer")


@pytest.mark.parametrize(
    "timer_ms, rate_hz, status",
    [("1", 500.0, OK), ("16", 500.0, PROBLEM), ("2", 500.0, PROBLEM), ("16", 50.0, WARNING), ("4", 100.0, WARNING)],
)
def test_serial_latency_timer(tmp_path, timer_ms, rate_hz, status):
    root = tree(tmp_path, {"dev/ttyUSB0": "", "sys/bus/usb-serial/devices/ttyUSB0/latency_timer": timer_ms + "\n"})
    (root / "dev/serial/by-id").mkdir(parents=True)
    os.symlink("../../ttyUSB0", root / "dev/serial/by-id/usb-FTDI_FT232R-if00-port0")  # udev's relative link
    needs = replace(AD512, serial_port="/dev/serial/by-id/usb-FTDI_FT232R-if00-port0", rate_hz=rate_hz)
    f = ck.check_serial_latency_timer(root, needs)
    assert_finding(f, status, "→ /dev/ttyUSB0", f"latency timer {timer_ms} ms")
    if status != OK:
        assert "echo 1 > /sys/bus/usb-serial/devices/ttyUSB0/latency_timer" in f.fix and "udev" in f.fix


# --- CAN -----------------------------------------------------------------------------------------

CAN = replace(
    NEEDS,
    backend="canbridge",
    can_interface="socketcan",
    can_channel="can0",
    can_bitrate_bit_s=1_000_000,
    rate_hz=500.0,
)


def ip_details(state="ERROR-ACTIVE", bitrate=1_000_000, kind="can", flags=("NOARP", "UP", "LOWER_UP")) -> dict:
    """What `ip -details -json link show can0` prints for a SocketCAN adapter (first element)."""
    text = json.dumps(
        [
            {
                "ifindex": 5,
                "ifname": "can0",
                "flags": list(flags),
                "mtu": 16,
                "operstate": "UP",
                "link_type": "can",
                "linkinfo": {
                    "info_kind": kind,
                    "info_data": {
                        "ctrlmode": [],
                        "state": state,
                        "berr_counter": {"tx": 0, "rx": 0},
                        "restart_ms": 100,
                        "bittiming": {"bitrate": bitrate, "sample_point": "0.875", "tq": 25},
                    },
                },
            }
        ]
    )
    return json.loads(text)[0]


def can_root(tmp_path, oper="up"):
    return tree(tmp_path, {"sys/class/net/can0/operstate": oper + "\n", "sys/class/net/can0/type": "280\n"})


def test_can_not_used_is_na(tmp_path):
    assert_finding(ck.check_can(tmp_path, NEEDS, None), NA, "no CAN link")
    assert_finding(ck.check_can(tmp_path, replace(CAN, can_interface="virtual"), None), NA, "'virtual'")


def test_can_missing_interface_is_a_problem(tmp_path):
    assert_finding(ck.check_can(tmp_path, CAN, None), PROBLEM, "no network interface can0")


def test_can_up_active_at_the_configured_bitrate_is_ok(tmp_path):
    assert_finding(ck.check_can(can_root(tmp_path), CAN, ip_details()), OK, "ERROR-ACTIVE", "bitrate 1000000")


def test_can_down_is_a_problem_with_the_command_to_bring_it_up(tmp_path):
    f = ck.check_can(can_root(tmp_path, "down"), CAN, ip_details(state="STOPPED", flags=("NOARP",)))
    assert_finding(f, PROBLEM, "down")
    assert "ip link set can0 up type can bitrate 1000000" in f.fix


def test_can_bus_off_and_wrong_bitrate_are_problems(tmp_path):
    root = can_root(tmp_path)
    assert_finding(ck.check_can(root, CAN, ip_details(state="BUS-OFF")), PROBLEM, "BUS-OFF")
    f = ck.check_can(root, CAN, ip_details(bitrate=500_000))
    assert_finding(f, PROBLEM, "bitrate 500000", "configured 1000000")
    assert "bitrate_bit_s = 500000" in f.fix


def test_can_error_passive_vcan_and_no_ip_are_warnings(tmp_path):
    root = can_root(tmp_path)
    assert_finding(ck.check_can(root, CAN, ip_details(state="ERROR-PASSIVE")), WARNING, "ERROR-PASSIVE")
    vcan = ip_details(kind="vcan")
    del vcan["linkinfo"]["info_data"]
    assert_finding(ck.check_can(root, CAN, vcan), WARNING, "vcan")
    assert_finding(ck.check_can(root, CAN, None), WARNING, "unknown")
    assert_finding(ck.check_can(root, CAN, ip_details(state="SLEEPING")), WARNING, "unknown controller state")


def test_serial_unreadable_latency_timer_is_a_warning(tmp_path):
    root = tree(tmp_path, {"dev/ttyUSB0": "", "sys/bus/usb-serial/devices/ttyUSB0/latency_timer": "?"})
    assert_finding(ck.check_serial_latency_timer(root, AD512), WARNING, "unreadable")


# --- all of them ---------------------------------------------------------------------------------


def test_run_checks_reports_every_item_once(tmp_path):
    found = ck.run_checks(tmp_path, NEEDS, PROC_CAPLESS, SERVICE)
    names = [f.item for f in found]
    assert names == [
        "kernel",
        "governor",
        "smt",
        "isolation",
        "irq_affinity",
        "cpu_dma_latency",
        "rt_throttling",
        "rlimit_rtprio",
        "rlimit_memlock",
        "swap",
        "serial_latency_timer",
        "can",
    ]
    assert all(f.status in STATUSES for f in found)


def test_needs_from_the_shipped_configurations():
    from sepa.config import load_config

    repo = Path(__file__).resolve().parent.parent
    n = LoopNeeds.from_config(load_config(repo / "config/rig-ad512.toml").config)
    assert (n.backend, n.serial_port, n.rate_hz, n.can_channel) == ("ad512", "/tmp/sepa-ad512", 500.0, None)
    n = LoopNeeds.from_config(
        load_config(repo / "config/rig-canbridge.toml", ["daq.interface=socketcan", "daq.channel=can0"]).config
    )
    assert (n.can_interface, n.can_channel, n.can_bitrate_bit_s, n.serial_port) == (
        "socketcan",
        "can0",
        1_000_000,
        None,
    )
    n = LoopNeeds.from_config(load_config(None, ["loop.realtime.cpus=[1]", "loop.realtime.fifo_priority=0"]).config)
    assert (n.cpus, n.fifo_priority, n.period_us) == ((1,), None, 1000.0)
