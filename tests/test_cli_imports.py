"""What `sepa` imports before it does its job, and the constants the CLI spells out to stay light.

Argument parsing and the client verbs (status, send, stop) must not import numpy, scipy,
matplotlib, pydantic (or the drivers' libraries): an operator types them dozens of times an hour.
Checked with ``python -X importtime``, which names every module a process imports, on the real
`sepa` entry point; against a real daemon for the client verbs. No timing is asserted here
(bench and the final report measure it).
"""

from __future__ import annotations

import contextlib
import io
import json
import socket
import subprocess
import sys
import threading

import pytest

import sepa.cli as sepa_cli
from sepa.cli import _service, build_parser
from sepa.cli.run import NO_APPROACH_OVERRIDE, run_overrides
from sepa.service import client

#: Top-level packages no parser and no client verb may import.
HEAVY = {"numpy", "scipy", "matplotlib", "pydantic", "pydantic_core", "mcap", "can", "serial", "zstandard", "lz4"}
MODULES = [__import__(name, fromlist=["register"]) for name in sepa_cli.COMMAND_MODULES]
VERBS = [m.VERB for m in MODULES if hasattr(m, "VERB")]


def imported_modules(
    *args: str, env: dict | None = None, timeout: float = 60.0, full: bool = False
) -> tuple[set[str], subprocess.CompletedProcess]:
    """Run ``python -X importtime -m sepa ARGS``; the top-level names of every module it imported
    (``full``: the full dotted names)."""
    r = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "sepa", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )
    names, r.stderr = _importtime_names(r.stderr, full)
    return names, r


def _importtime_names(stderr: str, full: bool = False) -> tuple[set[str], str]:
    """(the modules an ``-X importtime`` stderr names, the rest of that stderr)."""
    names = set()
    rest = []
    for line in stderr.splitlines():
        if line.startswith("import time:"):
            name = line.rsplit("|", 1)[1].strip()
            if name not in ("package", "imported package"):  # the header line
                names.add(name if full else name.split(".")[0])
        else:
            rest.append(line)
    return names, "\n".join(rest)


# --- what a verb imports ----------------------------------------------------------------------------------


def test_the_importtime_probe_sees_a_heavy_import():
    """The probe itself: a verb that does import numpy is seen to."""
    names, r = imported_modules("model", "kinematics", "--robot", "rig", "--q=0.5,2.0", "--json")
    assert r.returncode == 0, r.stderr
    assert "numpy" in names and "pydantic" in names


@pytest.mark.parametrize("verb", ["", *VERBS])
def test_help_of_every_verb_imports_nothing_heavy(verb):
    names, r = imported_modules(*([verb] if verb else []), "--help")
    assert r.returncode == 0, r.stderr
    assert "usage: sepa" in r.stdout
    assert names & HEAVY == set()


def test_client_verbs_without_a_daemon_import_nothing_heavy(tmp_path):
    sock = str(tmp_path / "none.sock")
    for args in (
        ["status", "--json", "--socket", sock],
        ["send", "--socket", sock, "goto", "--q=-0.5,1.2"],
        ["stop", "--socket", sock],
        ["status"],
    ):
        names, r = imported_modules(*args)
        assert r.returncode == 1 and "no sepa daemon at" in r.stderr, (args, r.stderr)
        assert names & HEAVY == set(), args


def test_bad_usage_is_refused_without_heavy_imports():
    names, r = imported_modules("send", "--socket", "/tmp/x.sock", "goto", "--q=abc,1")
    assert r.returncode == 2 and "argument --q: 'abc' is not a number" in r.stderr
    assert names & HEAVY == set()


def test_client_verbs_against_a_running_daemon_import_nothing_heavy(tmp_path):
    """A real daemon (the embedded default, sockets and files under tmp_path): status, send, stop."""
    sock = tmp_path / "s.sock"
    sets = [
        f"service.socket_path={sock}",
        f"service.state_directory={tmp_path}/state",
        "loop.rate_hz=200",
        f"recorder.directory={tmp_path}/logs",
        "loop.realtime.lock_memory=false",
        "loop.realtime.fifo_priority=0",
    ]
    start = subprocess.run(
        [sys.executable, "-m", "sepa", "start", *[f"--set={s}" for s in sets]],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert start.returncode == 0, start.stderr
    pid = int(start.stdout.split("pid ")[1].split(",")[0])
    try:
        names, r = imported_modules("status", "--json", "--socket", str(sock))
        assert r.returncode == 0, r.stderr
        status = json.loads(r.stdout)
        assert status["state"] == "disarmed" and status["pid"] == pid
        assert names & HEAVY == set()

        names, r = imported_modules("send", "--socket", str(sock), "goto", "--q=0.5,2.0")
        assert r.returncode == 1 and "arm" in r.stderr, r.stderr  # refused while disarmed, reason printed
        assert names & HEAVY == set()

        names, r = imported_modules("send", "--socket", str(sock), "switch", "--controller", "no-such-law")
        assert r.returncode == 2, r.stderr  # 'invalid' answers are bad usage
        assert names & HEAVY == set()
    finally:
        names, r = imported_modules("stop", "--socket", str(sock), timeout=120)
    assert r.returncode == 0 and f"sepa daemon pid {pid} stopped" in r.stdout, r.stderr
    assert names & HEAVY == set()


def test_every_verb_module_names_its_verb_and_help_line():
    """VERB and HELP let `sepa OTHER` skip building this verb's parser (sepa.cli.build_parser)."""
    for m in MODULES:
        assert isinstance(getattr(m, "VERB", None), str) and isinstance(getattr(m, "HELP", None), str), m.__name__


# --- one verb's parser is the same parser -----------------------------------------------------------------


def _help(parser, argv) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        parser.parse_args(argv)
    return out.getvalue()


@pytest.mark.parametrize("verb", VERBS)
def test_a_verb_built_alone_has_the_help_of_the_whole_parser(verb, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    assert _help(build_parser(verb), [verb, "--help"]) == _help(build_parser(), [verb, "--help"])


def test_top_level_help_lists_every_verb_with_its_help_line(monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    text = _help(build_parser(""), ["--help"])
    assert text == _help(build_parser(), ["--help"])
    assert all(f"    {v} " in text or f"    {v}\n" in text for v in VERBS)


# --- constants spelled out in the CLI ---------------------------------------------------------------------


def test_constants_spelled_out_in_the_cli_equal_their_sources():
    from sepa import robots
    from sepa.cli.model import ROBOT_KINDS
    from sepa.cli.study import REDUNDANCY_CASES
    from sepa.service.params import ServiceParams
    from sepa.service.protocol import USAGE_ERRORS
    from sepa.studies.redundancy import CASE_MOTOR_MASS_KG

    assert ROBOT_KINDS == robots.ROBOT_KINDS
    assert REDUNDANCY_CASES == tuple(sorted(CASE_MOTOR_MASS_KG))
    assert client.USAGE_ERRORS == USAGE_ERRORS
    assert _service.DEFAULT_STOP_TIMEOUT_S == ServiceParams().stop_timeout_s


@pytest.mark.parametrize("runtime_dir", [None, "/run/user/4242/sepa-test"])
def test_the_default_address_is_the_embedded_default_configurations(runtime_dir, monkeypatch):
    from sepa.config import embedded_default_text, load_config
    from sepa.service.instance import instance_paths

    assert _service.embedded_default_path().read_text() == embedded_default_text()
    if runtime_dir:
        monkeypatch.setenv("RUNTIME_DIRECTORY", runtime_dir)
    else:
        monkeypatch.delenv("RUNTIME_DIRECTORY", raising=False)
    found = _service.default_address()
    cfg = load_config(None, []).config
    assert found is not None
    assert found.paths == instance_paths(cfg)
    assert found.socket == instance_paths(cfg).socket
    assert found.stop_timeout_s == cfg.service.stop_timeout_s


def test_a_config_file_is_validated_before_its_daemon_is_asked(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[service]\nsocket_path = 42\n")
    assert sepa_cli.main(["status", "--config", str(bad)]) == 2
    assert "socket_path" in capsys.readouterr().err
    assert sepa_cli.main(["status", "--config", str(bad), "--socket", "/tmp/x.sock"]) == 2
    assert "not both" in capsys.readouterr().err


# --- sepa run --no-approach -------------------------------------------------------------------------------


def test_no_approach_is_exactly_the_override():
    parser = build_parser("run")
    flag = parser.parse_args(["run", "--no-approach", "--set", "loop.rate_hz=100"])
    override = parser.parse_args(["run", "--set", "loop.rate_hz=100", "--set", "trajectory.approach=false"])
    assert run_overrides(flag) == run_overrides(override) == ["loop.rate_hz=100", NO_APPROACH_OVERRIDE]
    assert NO_APPROACH_OVERRIDE == "trajectory.approach=false"
    assert run_overrides(parser.parse_args(["run"])) == []
    assert run_overrides(parser.parse_args(["run", "--lockstep", "--no-approach"])) == [
        "sim.time_base=lockstep",
        "trajectory.approach=false",
    ]


# --- the stdlib client ------------------------------------------------------------------------------------


def test_client_names_a_missing_and_a_stale_socket(tmp_path):
    missing = tmp_path / "missing.sock"
    with pytest.raises(client.SocketUnavailable, match="the socket does not exist"):
        client.request(missing, {"op": "status"}, 1.0)
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()  # the file stays, nobody listens
    with pytest.raises(client.SocketUnavailable, match="connection refused"):
        client.request(stale, {"op": "status"}, 1.0)


def test_client_sends_one_line_and_reads_one_answer(tmp_path):
    path = tmp_path / "one.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(1)
    got = {}

    def serve():
        conn, _ = server.accept()
        with conn:
            buf = b""
            while not buf.endswith(b"\n"):
                buf += conn.recv(4096)
            got["line"] = buf
            conn.sendall(b'{"ok":true,"op":"goto","data":{"pid":7}}\n{"ignored":1}\n')

    t = threading.Thread(target=serve)
    t.start()
    try:
        resp = client.request(path, {"op": "goto", "q_rad": (0.5, -1.25)}, 5.0)
    finally:
        t.join(5.0)
        server.close()
    assert got["line"] == b'{"op":"goto","q_rad":[0.5,-1.25]}\n'
    assert resp == {"ok": True, "op": "goto", "data": {"pid": 7}}


def test_client_names_a_daemon_that_hangs_up(tmp_path):
    path = tmp_path / "hangup.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(1)

    def serve():
        conn, _ = server.accept()
        conn.recv(4096)
        conn.close()

    t = threading.Thread(target=serve)
    t.start()
    try:
        with pytest.raises(client.SocketUnavailable, match="closed the connection without answering"):
            client.request(path, {"op": "status"}, 5.0)
    finally:
        t.join(5.0)
        server.close()


# --- what `sepa run` imports before its first cycle -------------------------------------------------------

#: What the simulated default's run never needs: the analysis' libraries (the Butterworth design is
#: sepa.filter_design's), the other drivers' links.
NOT_ON_THE_SIM_RUN = {"scipy", "matplotlib", "can", "serial"}


@pytest.mark.parametrize("mode", [["--lockstep"], []])
def test_the_sim_default_run_imports_no_scipy_matplotlib_can_or_serial(tmp_path, mode):
    names, r = imported_modules(
        "run", *mode, "--duration", "0.01", "--json", "--log", str(tmp_path / "run.mcap"), full=True
    )
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["cycles"] > 0
    tops = {n.split(".")[0] for n in names}
    assert tops & NOT_ON_THE_SIM_RUN == set(), sorted(n for n in names if n.split(".")[0] in NOT_ON_THE_SIM_RUN)
    assert "numpy" in tops and "sepa.filter_design" in names  # the probe sees the run's real imports
    # one law is built, so one law's module is imported
    laws = {n for n in names if n.startswith("sepa.controllers.")} - {
        "sepa.controllers.base",
        "sepa.controllers.params",
        "sepa.controllers.units",
    }
    assert laws == {"sepa.controllers.computed_torque"}, laws


def test_the_drivers_params_import_no_driver():
    """The configuration needs the drivers' parameters only: no python-can, pyserial or driver module."""
    r = subprocess.run(
        [
            sys.executable,
            "-X",
            "importtime",
            "-c",
            "import sepa.drivers.ad512.params, sepa.drivers.canbridge.params, sepa.drivers.sim.params",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    names, _ = _importtime_names(r.stderr, full=True)
    assert "sepa.drivers.canbridge.params" in names
    assert {n.split(".")[0] for n in names} & {"can", "serial"} == set()
    assert not names & {"sepa.drivers.ad512.driver", "sepa.drivers.canbridge.driver", "sepa.drivers.sim.driver"}


def test_the_lazy_driver_and_law_names_still_resolve():
    import sepa.controllers as controllers
    import sepa.drivers.ad512 as ad512
    import sepa.drivers.canbridge as canbridge

    assert canbridge.CanBridgeDriver.__module__ == "sepa.drivers.canbridge.driver"
    assert canbridge.SocketBus.__module__ == "sepa.drivers.canbridge.socketbus"
    assert ad512.Ad512Driver.__module__ == "sepa.drivers.ad512.driver"
    assert controllers.PidController is controllers.CONTROLLER_CLASSES["pid"]
    assert tuple(controllers.CONTROLLER_CLASSES) == controllers.CONTROLLER_NAMES
    with pytest.raises(AttributeError, match="no attribute 'NoSuchLaw'"):
        controllers.NoSuchLaw  # noqa: B018
    with pytest.raises(controllers.ControllerError, match="unknown controller 'nope'"):
        controllers.create_controller("nope", controllers.ControllerParams(), None, 1000.0)
    with pytest.raises(controllers.ControllerError, match="unknown controller"):
        controllers.create_controller(["pid"], controllers.ControllerParams(), None, 1000.0)  # type: ignore[arg-type]


def test_the_writer_process_imports_only_the_writers_needs():
    """The recorder's writer (``python -m sepa.recorder.writer``) imports mcap, three small recorder
    modules and the live view's standard-library front (``sepa.live``: the SDK only when live is on),
    never numpy, pydantic, foxglove or the rest of the product."""
    import os

    ctl_r, ctl_w = os.pipe()
    res_r, res_w = os.pipe()
    proc = subprocess.Popen(
        [sys.executable, "-X", "importtime", "-m", "sepa.recorder.writer", str(ctl_r), str(res_w)],
        pass_fds=(ctl_r, res_w),
        stderr=subprocess.PIPE,
        text=True,
    )
    os.close(ctl_r)
    os.close(res_w)
    os.close(ctl_w)  # EOF before a configuration: the writer reports it and exits
    try:
        _, err = proc.communicate(timeout=60)
        reply = os.read(res_r, 65536)
    finally:
        os.close(res_r)
    assert proc.returncode == 1 and b'"type": "error"' in reply.replace(b'"type":"error"', b'"type": "error"')
    names, _ = _importtime_names(err, full=True)
    assert "mcap.writer" in names
    assert {n.split(".")[0] for n in names} & HEAVY == {"mcap", "zstandard", "lz4"} & HEAVY
    sepa_modules = {n for n in names if n == "sepa" or n.startswith("sepa.")}
    assert sepa_modules <= {
        "sepa",
        "sepa.recorder",
        "sepa.recorder.ring",
        "sepa.recorder.channels",
        "sepa.recorder.mcap_format",
        "sepa.live",
    }, sepa_modules
    assert "foxglove" not in {n.split(".")[0] for n in names}


# --- the writer process `sepa run` starts before it imports -----------------------------------------------


def _recorder(tmp_path, name):
    from sepa.recorder import Recorder, RecorderParams

    return Recorder(
        RecorderParams(directory=str(tmp_path), ring_records=64), tmp_path / name, lockstep=True, rate_hz=1000.0
    )


def test_the_recorder_takes_the_prestarted_writer(tmp_path):
    from sepa.recorder import read_log, spawn

    spawn.prestart_writer()
    prestarted = spawn._spare.proc
    rec = _recorder(tmp_path, "a.mcap")
    rec.start()
    assert rec.writer_pid == prestarted.pid and spawn._spare is None
    result = rec.close()
    assert prestarted.poll() == 0
    log = read_log(result.parts)
    assert log.metadata["sepa"]["run_id"] == rec.run_id and len(log.cycles) == 0
    # the next recorder starts its own writer
    rec = _recorder(tmp_path, "b.mcap")
    rec.start()
    assert rec.writer_pid != prestarted.pid
    rec.close()


def test_a_writer_prestarted_from_another_environment_is_not_taken(tmp_path, monkeypatch):
    from sepa.recorder import spawn

    spawn.prestart_writer()
    prestarted = spawn._spare.proc
    monkeypatch.setenv("SEPA_TEST_ENVIRONMENT_CHANGED", "1")  # the writer reads test hooks from its environment
    rec = _recorder(tmp_path, "c.mcap")
    rec.start()
    try:
        assert rec.writer_pid != prestarted.pid
        assert prestarted.poll() is not None  # given up and reaped
    finally:
        rec.close()


def test_an_unused_prestarted_writer_exits_and_is_reaped():
    from sepa.recorder import spawn

    spawn.prestart_writer()
    first = spawn._spare.proc
    spawn.prestart_writer()  # replaces it
    assert first.poll() == 1  # EOF before a configuration: the writer reported it and exited
    second = spawn._spare.proc
    spawn._discard_spare()
    assert second.poll() == 1 and spawn._spare is None
