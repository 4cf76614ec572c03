"""Command frames cost the control thread memory copies, never an import or per-sample objects.

The loop unpickles every command frame in its own thread between two cycles. A frame whose
classes live in a module the loop process has not imported would import it there (milliseconds,
tens of them without a bytecode cache), and a table kept as Python lists of floats took 0.2 s to
unpickle for 50 s of reference — long enough to trip the stall guard under a moving arm. These
tests build the frames the control-socket server sends (goto, track of the configured reference
and of a table, a hand-over, a switch to every law) with the server's own planner and encoder,
and unpickle them in a fresh interpreter that imports only what the daemon's start imports plus
``import_frame_classes``.
"""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from test_service_socket_limits import gentle_table

from sepa.config import load_config
from sepa.controllers import CONTROLLER_NAMES
from sepa.service.link import encode_frame
from sepa.service.planner import Planner
from sepa.trajectories import TableTrajectory

REPO = Path(__file__).resolve().parent.parent

#: what the daemon process has imported when its loop starts (daemon_main._run's imports), at most
DAEMON_IMPORTS = textwrap.dedent(
    """
    import sepa.service.daemon_main
    from sepa.run import build_runtime
    from sepa.service.control_socket import AccessPolicy
    from sepa.service.instance import InstanceLock, StateFile, instance_paths, utc_now
    from sepa.service.link import LoopLink, StatusBlock, import_frame_classes
    from sepa.service.notify import Notifier
    from sepa.service.supervisor import ServiceTask
    """
)


@pytest.fixture(scope="module")
def frames(tmp_path_factory) -> dict[str, bytes]:
    root = tmp_path_factory.mktemp("frames")
    gentle_table(root / "table.csv", 20.0)
    loaded = load_config(None, [f"service.trajectory_dirs=[{json.dumps(str(root))}]"])
    planner = Planner(loaded.config, loaded.source)
    start = (np.pi / 2, np.pi)
    out = {
        "goto": planner.goto(start, (1.2, 2.9)),
        "track": planner.track(start, [], False),
        "track_table": planner.track(
            start, ["trajectory.kind=table", f"trajectory.csv_path={root / 'table.csv'}"], False
        ),
    }
    sine = out["track"].trajectory
    moving = planner.goto(start, (1.2, 2.9), moving=((0.1, -0.1), 2.0))
    out["hand_over"] = Planner.hand_over(moving, sine, 0.0, "sine")
    for name in CONTROLLER_NAMES:
        out[f"switch_{name}"] = planner.controller(name, [])
    return {
        k: encode_frame(
            {"op": k.split("_")[0], "args": {}, "who": {}, ("controller" if k.startswith("switch") else "plan"): v}
        )
        for k, v in out.items()
    }


def _unpickle_in_daemon_like_process(tmp_path: Path, frames: dict[str, bytes], preload: bool) -> dict:
    blobs = {}
    for name, frame in frames.items():
        p = tmp_path / f"{name}.frame"
        p.write_bytes(frame[4:])  # the payload after the 4-byte length, as FrameReader hands it to pickle
        blobs[name] = str(p)
    code = DAEMON_IMPORTS + textwrap.dedent(
        f"""
        import json, pickle, sys
        if {preload!r}:
            import_frame_classes()
        report = {{}}
        for name, path in {blobs!r}.items():
            data = open(path, "rb").read()
            before = set(sys.modules)
            pickle.loads(data)
            report[name] = sorted(set(sys.modules) - before)
        print(json.dumps(report))
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_no_command_frame_imports_a_module_in_the_loop_process(tmp_path, frames):
    report = _unpickle_in_daemon_like_process(tmp_path, frames, preload=True)
    assert set(report) == set(frames)
    assert {name: mods for name, mods in report.items() if mods} == {}


def test_without_the_preload_a_plan_frame_would_import_in_the_control_thread(tmp_path, frames):
    # what import_frame_classes() prevents (and what shows this check can fail)
    report = _unpickle_in_daemon_like_process(tmp_path, {"goto": frames["goto"]}, preload=False)
    assert "sepa.service.planner" in report["goto"]


def test_a_table_pickles_as_its_numbers_and_samples_the_same_after(tmp_path):
    rng = np.random.default_rng(5)
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(5e-4, 2e-3, 20_000))])
    q = np.column_stack([np.sin(t), np.cos(0.3 * t)])
    qd = np.column_stack([np.cos(t), -0.3 * np.sin(0.3 * t)])
    for args, order in (((t, q), 4), ((t, q, qd), 6)):
        table = TableTrajectory(*args)
        blob = pickle.dumps(table, protocol=pickle.HIGHEST_PROTOCOL)
        numbers = 8 * (t.size + (t.size - 1) * 2 * order)  # breakpoints and coefficients, float64
        assert numbers < len(blob) < numbers + 4096, (len(blob), numbers)
        copy = pickle.loads(blob)
        times = np.concatenate([rng.uniform(-0.5, t[-1] + 0.5, 2000), t[:50], t[-50:]])
        for x in times:
            a, b = table.sample(float(x)), copy.sample(float(x))
            assert all(np.array_equal(u, v) for u, v in zip(a, b)), x
        for u, v in zip(table.sample_many(times), copy.sample_many(times)):
            assert np.array_equal(u, v)
