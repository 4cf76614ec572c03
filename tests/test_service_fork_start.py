"""`sepa start` forks its daemon (and the daemon its control-socket server) instead of exec'ing fresh
interpreters: the forked processes must be what exec'd ones were. Real daemons (the simulated rig
in real time at 500 Hz, never SCHED_FIFO, everything under tmp_path), launched by the real CLI.

- a forked daemon has a session and process group of its own, only the descriptors it needs (none
  of the CLI's: its stdout/stderr pipes, its ready pipe, an unrelated one it inherited), its writer
  and socket server as its children (neither holding its locks), and `sepa stop` ends it all with
  a complete log;
- a start that fails after the fork reports the daemon's reason, exit 1, nothing left running;
- the start timeout kills the forked daemon's whole process group;
- a CLI that holds a thread does not fork: it execs ``python -m sepa.service.daemon_main``;
- a CLI started with stdin and stderr closed starts its daemon either way (forked or exec'd);
- :func:`sepa.service.forking.fork_child` itself (in a subprocess, which holds no thread).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from test_service_daemon import REPO, SEPA, Daemon, never_fifo, reap, sepa, subreaper  # noqa: F401 - subreaper: fixture

from sepa.recorder import read_log
from sepa.service.instance import log_is_complete, wait_for_exit


def children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(p) for p in (task / "children").read_text().split()]
        except OSError:
            continue
    return out


def cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")


def fd_targets(pid: int) -> dict[int, str]:
    out = {}
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            out[int(fd)] = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
    return out


def live_in_group(pgid: int) -> list[int]:
    """Processes of process group ``pgid`` that have not exited (zombies count as exited)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            found.append(int(entry.name))
    return found


def live_children_of_this_process() -> set[int]:
    """Our live children: with the subreaper fixture, also whatever a daemon left orphaned."""
    reap()
    return {p for p in children(os.getpid()) if not wait_for_exit(p, 0.0)}


def start_args(d: Daemon) -> list[str]:
    args = ["start", "--config", str(d.config)]
    for s in d.sets:
        args += ["--set", s]
    return args


# ==================================================================================================
def test_a_forked_daemon_is_its_own_session_with_only_its_descriptors_and_its_own_children(tmp_path):
    d = Daemon(tmp_path)
    sentinel = tmp_path / "sentinel"
    sentinel_fd = os.open(sentinel, os.O_CREAT | os.O_RDWR, 0o600)  # inherited by the CLI: not by the daemon
    try:
        proc = subprocess.Popen(
            SEPA + start_args(d),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            pass_fds=(sentinel_fd,),
            preexec_fn=never_fifo,
            cwd=REPO,
            text=True,
        )
        cli_pipes = {f"pipe:[{os.fstat(f.fileno()).st_ino}]" for f in (proc.stdout, proc.stderr)}
        out, err = proc.communicate(timeout=60)  # returns only once nothing holds the CLI's pipes
    finally:
        os.close(sentinel_fd)
    assert proc.returncode == 0, (out, err)
    d.pid = pid = int(out.split("pid ")[1].split(",")[0])
    try:
        log_path = Path(re.search(r"^  log (.+)$", out, re.M).group(1))
        out_file = re.search(r"^  output (.+)$", out, re.M).group(1)
        assert "sepa.service.daemon_main" not in cmdline(pid)  # forked, not exec'd
        assert os.getsid(pid) == pid != os.getsid(0) and os.getpgid(pid) == pid

        fds = fd_targets(pid)
        assert fds[0] == "/dev/null" and fds[1] == fds[2] == out_file
        locks = {t for t in fds.values() if t.endswith(".lock")}
        assert locks  # the instance lock, held by the daemon alone
        foreign = {str(sentinel), *cli_pipes}
        assert not foreign & set(fds.values()), fds

        kids = {k: cmdline(k) for k in children(pid)}
        writers = [k for k, c in kids.items() if "sepa.recorder.writer" in c]
        servers = [k for k in kids if any(t.startswith("socket:") for t in fd_targets(k).values())]
        assert len(writers) == 1 and len(servers) == 1, kids
        for k in kids:
            assert os.getsid(k) == pid
            held = set(fd_targets(k).values())
            assert not held & (foreign | locks), (kids[k], held)  # a child holding the lock would outlive a crash
        server_fds = fd_targets(servers[0])
        assert server_fds[0] == "/dev/null" and server_fds[1] == out_file

        r = sepa("stop", "--socket", d.sock)
        assert r.returncode == 0 and f"sepa daemon pid {pid} stopped" in r.stdout, r.stderr
        assert wait_for_exit(pid, 10.0)
        assert all(wait_for_exit(k, 10.0) for k in kids)
        assert log_is_complete(log_path) is True
        log = read_log(log_path)
        assert len(log.cycles) > 0 and not log.truncated
        header = Path(out_file).read_text().splitlines()[0]
        assert header.startswith("--- sepa start ") and "python -m sepa.service.daemon_main" not in header
    finally:
        d.kill()


def test_a_start_that_fails_after_the_fork_reports_why_and_leaves_nothing_running(tmp_path):
    d = Daemon(tmp_path, "daq.backend=ad512", f"daq.port={tmp_path}/no-such-device")
    before = live_children_of_this_process()
    r = d.start(expect_rc=1)
    assert "sepa start: daq.backend 'ad512' could not start" in r.stderr and "no-such-device" in r.stderr, r.stderr
    assert "recorder is closed" not in r.stderr  # the driver's reason, not a second failure that hid it
    assert live_children_of_this_process() - before == set()  # no writer or server orphaned
    st = sepa("status", "--config", d.config)
    assert st.returncode == 1 and "no sepa daemon" in st.stderr, st.stderr
    ok = Daemon(tmp_path)  # the same socket and state: free for the next daemon
    try:
        ok.start()
    finally:
        ok.kill()


def test_the_start_timeout_kills_the_forked_daemon_and_its_process_group(tmp_path):
    d = Daemon(tmp_path, "service.start_timeout_s=0.01")  # no daemon is up 10 ms after its fork
    before = live_children_of_this_process()
    r = d.start(expect_rc=1)
    m = re.search(
        r"the daemon \(pid (\d+)\) did not start its loop within service.start_timeout_s = 0.01 s: killed", r.stderr
    )
    assert m, r.stderr
    pid = int(m.group(1))
    assert wait_for_exit(pid, 0.0)  # reaped by the CLI before it returned
    assert live_in_group(pid) == []  # its writer and server went with it
    assert live_children_of_this_process() - before == set()


#: the CLI, holding a thread of its own when it starts the daemon
WITH_THREAD = [
    sys.executable,
    "-c",
    "import sys, threading, sepa.cli as c\n"
    "threading.Thread(target=threading.Event().wait, daemon=True).start()\n"
    "sys.exit(c.main())",
]


def test_a_cli_holding_a_thread_execs_the_daemon_instead(tmp_path):
    d = Daemon(tmp_path)
    r = subprocess.run(
        WITH_THREAD + start_args(d), capture_output=True, text=True, timeout=60, preexec_fn=never_fifo, cwd=REPO
    )
    assert r.returncode == 0, r.stderr
    d.pid = pid = int(r.stdout.split("pid ")[1].split(",")[0])
    try:
        assert "sepa.service.daemon_main" in cmdline(pid)
        assert os.getsid(pid) == pid
        out_file = re.search(r"^  output (.+)$", r.stdout, re.M).group(1)
        header = Path(out_file).read_text().splitlines()[0]
        assert re.search(r"\(python -m sepa.service.daemon_main: 2 threads in process \d+\)$", header), header
        stop = sepa("stop", "--socket", d.sock)
        assert stop.returncode == 0 and f"sepa daemon pid {pid} stopped" in stop.stdout, stop.stderr
    finally:
        d.kill()


# --- fork_child itself ----------------------------------------------------------------------------
FORK_PROBE = textwrap.dedent(
    """
    import atexit, json, os, sys, threading
    from sepa.service.forking import fork_blocker, fork_child

    assert fork_blocker() is None, fork_blocker()
    r, w = os.pipe()
    stray = os.open(os.devnull, os.O_RDONLY)  # a descriptor the child is not given
    out = os.open(sys.argv[1], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
    atexit.register(lambda: os.write(out, b"parent's atexit ran\\n"))
    sys.stdout.write("buffered in the parent ")  # flushed before the fork: written once

    def body(fds):
        atexit.register(lambda: print("child's atexit ran"))
        fd_list = {}
        for f in os.listdir("/proc/self/fd"):
            try:
                fd_list[int(f)] = os.readlink(f"/proc/self/fd/{f}")
            except OSError:  # listdir's own descriptor, closed by now
                pass
        os.write(fds[0], json.dumps({"fds": fds, "open": fd_list, "sid": os.getsid(0), "pid": os.getpid()}).encode())
        os.close(fds[0])
        if sys.argv[2] == "raise":
            raise RuntimeError("body failed")
        return 7

    child = fork_child(body, [w], stdout_fd=out, new_session=True)
    os.close(w)
    report = json.loads(os.read(r, 65536))
    status = child.wait(10)
    print(json.dumps({"report": report, "status": status, "stray": stray, "w": w, "parent_sid": os.getsid(0),
                      "threads_blocker": (threading.Thread(target=threading.Event().wait, daemon=True).start(),
                                          fork_blocker())[1]}))
    """
)


def _probe(tmp_path, mode: str) -> tuple[dict, str]:
    out = tmp_path / f"child-{mode}.out"
    r = subprocess.run(
        [sys.executable, "-c", FORK_PROBE, str(out), mode], capture_output=True, text=True, timeout=60, cwd=REPO
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("buffered in the parent ") and r.stdout.count("buffered") == 1
    return json.loads(r.stdout.split("buffered in the parent ", 1)[1]), out.read_text()


def test_fork_child_gives_the_child_only_its_descriptors_its_own_session_and_atexit(tmp_path):
    res, child_out = _probe(tmp_path, "ok")
    rep = res["report"]
    assert res["status"] == 7  # the body's return value is the exit status
    assert rep["fds"] == [3]  # moved to the first free number from 3
    # stdin /dev/null, stdout/stderr on the given file, its pipe: nothing else (not the stray one)
    opened = {int(k): v for k, v in rep["open"].items()}
    assert opened[0] == "/dev/null" and opened[1] == opened[2] == str(tmp_path / "child-ok.out")
    assert opened[3].startswith("pipe:") and set(opened) == {0, 1, 2, 3}
    assert rep["sid"] == rep["pid"] != res["parent_sid"]
    assert "child's atexit ran" in child_out and "parent's atexit ran" not in child_out.split("child's")[0]
    assert child_out.count("parent's atexit ran") == 1  # once, by the parent at its exit
    assert res["threads_blocker"] and "2 threads" in res["threads_blocker"]


def test_fork_child_reports_a_failing_body_as_status_1_with_its_traceback(tmp_path):
    res, child_out = _probe(tmp_path, "raise")
    assert res["status"] == 1
    assert "RuntimeError: body failed" in child_out and "Traceback" in child_out


@pytest.mark.parametrize("how", ["fork", "exec"])
def test_a_cli_started_with_stdin_and_stderr_closed_still_starts_the_daemon(tmp_path, how):
    """The CLI's pipe would then take descriptors 0 and 2, where the child's stdio goes (and the CLI
    has no sys.stderr to flush before it forks). ``exec``: a CLI holding a thread."""
    d = Daemon(tmp_path)

    def closed_stdio() -> None:
        never_fifo()
        os.close(0)
        os.close(2)

    cli = SEPA if how == "fork" else WITH_THREAD
    r = subprocess.run(
        cli + start_args(d), stdout=subprocess.PIPE, text=True, timeout=60, preexec_fn=closed_stdio, cwd=REPO
    )
    assert r.returncode == 0 and "sepa daemon started" in r.stdout, r.stdout
    d.pid = pid = int(r.stdout.split("pid ")[1].split(",")[0])
    try:
        assert ("sepa.service.daemon_main" in cmdline(pid)) == (how == "exec")
        out_file = re.search(r"^  output (.+)$", r.stdout, re.M).group(1)
        fds = fd_targets(pid)
        assert fds[0] == "/dev/null" and fds[1] == fds[2] == out_file
        stop = sepa("stop", "--socket", d.sock)
        assert stop.returncode == 0, stop.stderr
        assert wait_for_exit(pid, 10.0)
    finally:
        d.kill()
