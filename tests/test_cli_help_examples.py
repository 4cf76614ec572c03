"""Every example command line of every `sepa` verb's ``--help`` runs as written (issue 15, point 5).

The examples are read from the help text itself (each parser's ``format_help()``: the lines under
an ``example:`` / ``examples:`` heading, comment lines and trailing ``# ...`` comments left out), so
an example added to a verb's help is run here without touching this file. They run as a user runs
them: the `sepa` console script in a subprocess, in a working directory this test prepares like a
checkout in use:

- ``config/``: a copy of the repository's configurations (calibrate writes into its file), with
  ``config/rig-ad512.toml`` (and ``rig.toml``, the name the scripted calibrate example uses)
  pointing at the AD512 emulator this test runs;
- ``logs/``: the logs the examples name (``run.mcap``, ``fast-sine.mcap``, ``ct-100hz.mcap``,
  ``ct-1khz.mcap``), recorded here in lockstep, and ``cut.mcap``, a cut copy of ``run.mcap``;
- paths under ``/tmp/`` in an example are moved into the test's own directory (two test runs,
  or another user of the machine, must not share a pty link or socket).

What an example needs beyond that is decided by its verb (:func:`kind_of`): `sepa emulate` runs
until a signal (it is started, used while it runs — the ``socat`` line of its help talks to its
fault socket — and stopped with SIGINT: exit 0); `sepa calibrate` runs against the AD512 emulator
with a simulated hand on the arm that answers its prompts (test_calibrate's ``HandOnTheArm``);
`sepa doctor`'s verdict is the host's (0 ready or 1 problems found, either with its report), never
bad usage; the service verbs' examples (start, status, send, stop) are one session, run in the
order the help gives, against the daemon the first of them starts (runtime and state directories
in the test's directory, as systemd would set them). Every other example must exit 0. Every
example runs with SCHED_FIFO out of reach (a shared host). An example line of a kind this test does
not know fails.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import re
import resource
import select
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from _loop_helpers import REPO

from sepa.cli import build_parser

SEPA = Path(sys.executable).with_name("sepa")
#: One example's budget, s (the longest, `sepa doctor`'s 10 s loop, takes about 25 s on a loaded host).
EXAMPLE_TIMEOUT_S = 240.0


@dataclass(frozen=True)
class Example:
    where: str  #: the parser it was read from, e.g. "sepa run"
    line: str  #: the command line as the help prints it (its trailing comment removed)

    @property
    def argv(self) -> list[str]:
        return shlex.split(self.line, comments=True)


def _parsers(parser: argparse.ArgumentParser, name: str):
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _parsers(sub, f"{name} {sub_name}")


def examples_in(help_text: str) -> list[str]:
    """The example lines of one help text: the indented lines under ``example:``/``examples:``."""
    found, inside = [], False
    for raw in help_text.splitlines():
        text = raw.strip()
        if re.fullmatch(r"examples?( \(.*\))?:", text):
            inside = True
            continue
        if inside:
            if not text or not raw.startswith(" "):
                inside = False
                continue
            if text.startswith("#"):
                continue
            found.append(text)
    return found


def all_examples() -> list[Example]:
    seen, out = set(), []
    for where, parser in _parsers(build_parser(), "sepa"):
        for line in examples_in(parser.format_help()):
            if line not in seen:  # a shared epilog shows the same example under several verbs
                seen.add(line)
                out.append(Example(where, line))
    return out


EXAMPLES = all_examples()


def kind_of(example: Example) -> str:
    argv = example.argv
    if argv[:3] == ["sepa", "emulate", "ad512"] or "socat" in argv:
        return "emulate"
    if argv[:2] == ["sepa", "calibrate"]:
        return "calibrate"
    if argv[:2] == ["sepa", "doctor"]:
        return "doctor"
    if argv[1] in ("start", "stop", "status", "send"):
        return "service"
    if argv[0] == "sepa":
        return "plain"
    return "unknown"


def test_the_help_texts_have_examples_and_each_is_of_a_known_kind():
    verbs = {e.argv[1] for e in EXAMPLES if e.argv[0] == "sepa"}
    assert {"run", "model", "analyze", "identify", "calibrate", "doctor", "emulate", "check-config"} <= verbs, verbs
    unknown = [e.line for e in EXAMPLES if kind_of(e) == "unknown"]
    assert not unknown, f"examples this test cannot run: {unknown}"


def test_the_extraction_reads_comments_and_headings_as_the_help_prints_them():
    text = "usage: x\n\nexamples:\n  # a comment\n  sepa a --b 1   # trailing\n  sepa c\nexit status: 0\n  sepa no\n"
    assert examples_in(text) == ["sepa a --b 1   # trailing", "sepa c"]
    assert Example("x", "sepa a --b 1   # trailing").argv == ["sepa", "a", "--b", "1"]


# --- the working directory -----------------------------------------------------------------------


@dataclass
class Workdir:
    path: Path
    tmp: Path  #: where /tmp/... of an example goes
    emulator_link: str  #: daq.port of config/rig-ad512.toml and rig.toml here

    def localise(self, line: str) -> str:
        return line.replace("/tmp/", f"{self.tmp}/")

    def env(self) -> dict:
        """The examples' environment: this venv's `sepa` first on PATH; the service's runtime and
        state directories (as systemd would set them) in the test's own directory."""
        env = dict(os.environ)
        env["PATH"] = f"{SEPA.parent}{os.pathsep}{env.get('PATH', '')}"
        env.pop("NOTIFY_SOCKET", None)
        env["RUNTIME_DIRECTORY"] = str(self.tmp / "run")
        env["STATE_DIRECTORY"] = str(self.tmp / "state")
        return env


_libc = ctypes.CDLL(None, use_errno=True)
PR_CAPBSET_DROP, CAP_SYS_NICE = 24, 23


def never_fifo() -> None:
    """preexec of every example: it and its children can never take SCHED_FIFO (a shared test host;
    a refused real-time priority is logged as a warning and the loop runs on)."""
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    if os.geteuid() == 0:
        _libc.prctl(PR_CAPBSET_DROP, CAP_SYS_NICE, 0, 0, 0)


def _record(argv: list[str]) -> None:
    from sepa.cli import main

    assert main(argv) == 0, argv


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Workdir:
    root = tmp_path_factory.mktemp("checkout")
    shutil.copytree(REPO / "config", root / "config")
    tmp = root / "tmp"
    tmp.mkdir()
    link = str(tmp / "sepa-ad512-emulated")
    ad512 = root / "config" / "rig-ad512.toml"
    # a loaded test host: the link's timeouts of test_calibrate, more missed cycles allowed
    edits = {
        "read_timeout_s": 0.1,
        "write_timeout_s": 0.1,
        "request_timeout_s": 0.02,
        "watchdog_timeout_ms": 250,
        "max_consecutive_missed": 1000,
    }
    shipped = 'port = "/tmp/sepa-ad512"'
    text = ad512.read_text()
    assert shipped in text
    text = text.replace(shipped, f'port = "{link}"', 1)
    for key, value in edits.items():
        text, n = re.subn(rf"(?m)^{key} = \S+", f"{key} = {value}", text, count=1)
        assert n == 1, key
    ad512.write_text(text)
    (root / "rig.toml").write_text(text)
    logs = root / "logs"
    logs.mkdir()
    base = ["run", "--lockstep", "--json"]
    _record([*base, "--duration", "5", "--log", str(logs / "run.mcap")])
    q0 = "[1.3207963267948966, 2.891592653589793]"  # on the fast sine's start
    fast = ["trajectory.omega_rad_s=5.0", "trajectory.amplitude_rad=0.25", f"sim.initial_q_rad={q0}"]
    _record([*base, "--duration", "6", "--log", str(logs / "fast-sine.mcap"), *[f"--set={s}" for s in fast]])
    _record([*base, "--duration", "2", "--log", str(logs / "ct-1khz.mcap")])
    _record([*base, "--duration", "2", "--log", str(logs / "ct-100hz.mcap"), "--set=loop.rate_hz=100"])
    whole = (logs / "run.mcap").read_bytes()
    (logs / "cut.mcap").write_bytes(whole[: len(whole) * 2 // 3])  # a writer killed mid-run
    for d in ("run", "state"):
        (tmp / d).mkdir()
    return Workdir(root, tmp, link)


def run_example(wd: Workdir, example: Example, **kwargs) -> subprocess.CompletedProcess:
    line = wd.localise(example.line)
    argv = shlex.split(line, comments=True)
    return subprocess.run(
        argv,
        cwd=wd.path,
        env=wd.env(),
        capture_output=True,
        text=True,
        timeout=EXAMPLE_TIMEOUT_S,
        stdin=subprocess.DEVNULL,
        preexec_fn=never_fifo,
        **kwargs,
    )


def _of_kind(kind: str) -> list[Example]:
    return [e for e in EXAMPLES if kind_of(e) == kind]


def _ids(examples: list[Example]) -> list[str]:
    return [e.line for e in examples]


# --- the plain ones: exit 0 -------------------------------------------------------------------------


@pytest.mark.parametrize("example", _of_kind("plain"), ids=_ids(_of_kind("plain")))
def test_example_runs_as_written(workdir, example):
    p = run_example(workdir, example)
    assert p.returncode == 0, f"{example.where}: `{example.line}` exited {p.returncode}:\n{p.stderr}\n{p.stdout}"
    assert "Traceback" not in p.stderr


# --- sepa doctor: the verdict is the host's ------------------------------------------------------------


@pytest.mark.parametrize("example", _of_kind("doctor"), ids=_ids(_of_kind("doctor")))
def test_doctor_example_runs_and_gives_its_verdict(workdir, example):
    p = run_example(workdir, example)
    assert p.returncode in (0, 1), f"`{example.line}` exited {p.returncode}:\n{p.stderr}\n{p.stdout}"
    assert "Traceback" not in p.stderr
    if "--json" in example.argv:
        import json

        report = json.loads(p.stdout)
        assert report["checks"] and report["status"] in ("ok", "warning", "problem"), report["status"]
    else:
        assert "Overall:" in p.stdout, p.stdout
    if "--plot" in example.argv:
        plot = workdir.path / example.argv[example.argv.index("--plot") + 1]
        assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- sepa emulate: started, used while it runs, stopped with a signal ---------------------------------


def _wait_for(path: Path, proc: subprocess.Popen, budget_s: float = 30.0) -> None:
    deadline = time.monotonic() + budget_s
    while not os.path.lexists(path):
        if proc.poll() is not None:
            raise AssertionError(f"the emulator exited {proc.returncode} before {path} appeared: {proc.stderr.read()}")
        assert time.monotonic() < deadline, f"{path} did not appear"
        time.sleep(0.05)


def _socat_stand_in(line: str) -> str:
    """``echo 'JSON' | socat - UNIX-CONNECT:PATH`` without socat installed: the same bytes to the
    same socket, the reply read back, as socat would do."""
    m = re.fullmatch(r"echo (?P<q>['\"])(?P<msg>.*)(?P=q) \| socat - UNIX-CONNECT:(?P<path>\S+)", line)
    assert m, f"a socat line this stand-in does not know: {line}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10.0)
        s.connect(m["path"])
        s.sendall(m["msg"].encode() + b"\n")
        s.shutdown(socket.SHUT_WR)
        reply = b""
        while chunk := s.recv(65536):
            reply += chunk
    return reply.decode()


def test_emulate_examples_run_until_a_signal_and_the_fault_socket_answers(workdir):
    examples = _of_kind("emulate")
    assert examples, "no emulate examples"
    servers = [e for e in examples if e.argv[0] == "sepa"]
    clients = [e for e in examples if e.argv[0] != "sepa"]
    answered = []
    for server in servers:
        line = workdir.localise(server.line)
        argv = shlex.split(line, comments=True)
        link = Path(argv[argv.index("--pty-link") + 1])
        proc = subprocess.Popen(
            argv,
            cwd=workdir.path,
            env=workdir.env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=never_fifo,
        )
        try:
            _wait_for(link, proc)
            assert os.path.realpath(link).startswith("/dev/pts/"), os.path.realpath(link)
            if "--fault-socket" in argv:
                ctl = Path(argv[argv.index("--fault-socket") + 1])
                _wait_for(ctl, proc)
                for client in clients:
                    cline = workdir.localise(client.line)
                    if str(ctl) not in cline:
                        continue
                    if shutil.which("socat"):
                        p = subprocess.run(cline, shell=True, capture_output=True, text=True, timeout=30)
                        assert p.returncode == 0, p.stderr
                        reply = p.stdout
                    else:
                        reply = _socat_stand_in(cline)
                    assert '"ok": true' in reply.replace("'", '"') or '"ok":true' in reply, reply
                    answered.append(client.line)
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                rc = proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                raise
        err = proc.stderr.read()
        assert rc == 0, f"`{server.line}` exited {rc} on SIGINT:\n{err}"
        assert "Traceback" not in err
        if "--record" in argv:
            assert Path(argv[argv.index("--record") + 1]).exists()
    assert sorted(answered) == sorted(c.line for c in clients), "an example that talks to no running emulator"


# --- sepa calibrate: against the AD512 emulator, a simulated hand on the arm ---------------------------


@pytest.fixture
def arm(workdir):
    """The AD512 emulator on config/rig-ad512.toml's link, in a thread, with a hand on the arm."""
    from test_calibrate import POSES, HandOnTheArm

    from sepa.config import load_config
    from sepa.drivers.emulators.ad512 import Ad512Emulator

    cfg = load_config(workdir.path / "config" / "rig-ad512.toml").config
    hand = HandOnTheArm(cfg.sim.model_copy(update={"initial_q_rad": POSES[0]}))
    emu = Ad512Emulator(workdir.emulator_link, cfg.daq.ad512, backplane=hand).start()
    hand.place(POSES[0])
    try:
        yield hand
    finally:
        emu.stop()


def _poses(argv: list[str]) -> tuple[tuple[float, float], tuple[float, float]] | None:
    if "--positions" not in argv:
        return None
    from sepa.calibrate import parse_positions

    return parse_positions(argv[argv.index("--positions") + 1])


@pytest.mark.parametrize("example", _of_kind("calibrate"), ids=_ids(_of_kind("calibrate")))
def test_calibrate_example_runs_against_the_emulated_card(workdir, arm, example):
    """The command as written; the hand answers what it asks: each pose placed (and Enter pressed
    when it prompts), each joint pushed when it records a manual tach move, 'yes' typed when it
    asks before driving, hands off while it drives."""
    import numpy as np
    from test_calibrate import wait_until

    argv = shlex.split(workdir.localise(example.line), comments=True)
    poses = _poses(argv)
    config = workdir.path / argv[argv.index("--config") + 1]
    before = config.read_text()
    hand = arm
    drive = "--tach" in argv and argv[argv.index("--tach") + 1] == "drive"
    if poses is None:
        hand.release()
    proc = subprocess.Popen(
        argv,
        cwd=workdir.path,
        env=workdir.env(),
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        preexec_fn=never_fifo,
    )
    seen: list[str] = []
    pose, buf = 0, b""
    deadline = time.monotonic() + EXAMPLE_TIMEOUT_S

    def answer(text: str) -> None:
        proc.stdin.write(text.encode())
        proc.stdin.flush()

    try:
        fd = proc.stdout.fileno()
        while True:
            assert time.monotonic() < deadline, f"`{example.line}` did not finish: {seen[-20:]}"
            if select.select([fd], [], [], 0.2)[0]:
                chunk = os.read(fd, 65536)
                if not chunk:
                    break
                buf += chunk
            elif proc.poll() is not None:
                break
            while b"\n" in buf:
                raw, _, buf = buf.partition(b"\n")
                line = raw.decode(errors="replace").strip()
                seen.append(line)
                if line.startswith("pose 2 of 2") and poses is not None:
                    pose = 1
                    hand.place((poses[0][1], poses[1][1]))
                elif line.startswith("pose 2:") and drive:
                    hand.release()  # the daemon's loop drives the tach moves: hands off
                elif line.startswith("press Enter to measure"):
                    target = np.array((poses[0][pose], poses[1][pose]))
                    wait_until(lambda t=target: hand.settled(t))
                    answer("\n")
                elif line.startswith("press Enter, then start moving"):
                    answer("\n")
                elif line.startswith("recording joint"):
                    j = int(line.split()[2]) - 1
                    hand.push(j, -1.0 if j == 0 else 1.0, 1.0)
                elif "type 'yes'" in line:
                    hand.release()
                    answer("yes\n")
        rc = proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 0, f"`{example.line}` exited {rc}:\n" + "\n".join(seen[-30:])
    assert any(line.startswith("wrote [signals]") or '"values"' in line for line in seen), seen[-30:]
    assert config.read_text() != before  # the calibration was written into the configuration


# --- the service verbs: one session, in the order the help gives -----------------------------------


def test_service_examples_run_as_one_session(workdir):
    """`sepa start` (a real daemon, the simulated rig in real time, never SCHED_FIFO here), the
    commands, `sepa stop`: each exits 0. The daemon is stopped whatever happens."""
    session = _of_kind("service")
    assert [e.argv[1] for e in session[:1]] == ["start"] and session[-1].argv[1] == "stop", _ids(session)
    try:
        for example in session:
            p = run_example(workdir, example)
            assert p.returncode == 0, f"`{example.line}` exited {p.returncode}:\n{p.stderr}\n{p.stdout}"
            assert "Traceback" not in p.stderr
    finally:
        subprocess.run(
            ["sepa", "stop"], cwd=workdir.path, env=workdir.env(), capture_output=True, timeout=60, check=False
        )
