"""What `track` may read, how long planning may take, and what the loop does with a command that
arrives after its deadline: table trajectories only from regular files under
service.trajectory_dirs (never a FIFO, a device, or a file outside them; never quoted in a
refusal), `sepa run`'s own table never blocking on a FIFO, the bounds of the new [service] keys,
and the loop refusing an expired frame (lockstep, through the real link pipes)."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from pydantic import ValidationError
from test_service_task import Harness, events, states

from sepa.config import load_config
from sepa.service.params import ServiceParams
from sepa.service.planner import PlanInvalid, Planner, PlanRefused
from sepa.trajectories import TrajectoryError, load_table

SECRET = "secret-line-do-not-echo"


def write_table(path, n=50):
    t = np.arange(n) * 0.01
    rows = "\n".join(f"{a:.3f},{np.pi / 2:.6f},{np.pi:.6f}" for a in t)
    path.write_text("t_s,q1_rad,q2_rad\n" + rows + "\n")
    return path


def planner_for(tmp_path, *sets, config_name="sepa.toml"):
    cfg = load_config(None, ["loop.rate_hz=500", *sets]).config
    return Planner(cfg, str(tmp_path / config_name))


def call_with_deadline(fn, limit_s=20.0):
    """fn() in a thread; fails (instead of hanging the suite) if it blocks."""
    out = {}

    def run():
        try:
            out["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - handed to the test
            out["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(limit_s)
    assert not t.is_alive(), "the call blocked"
    return out


def track_table(planner, path):
    return planner.track((np.pi / 2, np.pi), ["trajectory.kind=table", f"trajectory.csv_path={path}"], False)


# --- table files: what may be read ----------------------------------------------------------------
def test_a_table_in_the_config_directory_is_planned(tmp_path):
    write_table(tmp_path / "ok.csv")
    plan = track_table(planner_for(tmp_path), "ok.csv")  # relative: to the config's directory
    assert plan.trajectory.duration_s == pytest.approx(0.49)


def test_a_fifo_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "ref.csv"
    os.mkfifo(fifo)
    out = call_with_deadline(lambda: track_table(planner_for(tmp_path), fifo))
    assert isinstance(out.get("error"), PlanInvalid), out
    assert "not a regular file (a FIFO)" in str(out["error"])
    # `sepa run`'s own table (no directory rule) never blocks on a FIFO either
    out = call_with_deadline(lambda: load_table(fifo))
    assert isinstance(out.get("error"), TrajectoryError) and "a FIFO" in str(out["error"])


def test_a_device_and_a_directory_are_refused(tmp_path):
    for path, kind in (("/dev/zero", "character device"), (tmp_path, "a directory")):
        with pytest.raises(TrajectoryError, match=f"not a regular file \\(.*{kind}\\)"):
            load_table(path)


def test_files_outside_the_trajectory_dirs_are_refused_without_quoting_them(tmp_path):
    planner = planner_for(tmp_path)
    with pytest.raises(PlanInvalid) as info:
        track_table(planner, "/etc/passwd")
    msg = str(info.value)
    assert "outside the directories" in msg and "service.trajectory_dirs" in msg and "root:" not in msg
    # a symbolic link in the directory pointing out of it is followed and refused
    (tmp_path / "link.csv").symlink_to("/etc/passwd")
    with pytest.raises(PlanInvalid, match="outside the directories"):
        track_table(planner, "link.csv")
    # ../ does not escape either
    other = tmp_path.parent / f"{tmp_path.name}-other"
    other.mkdir()
    write_table(other / "t.csv")
    with pytest.raises(PlanInvalid, match="outside the directories"):
        track_table(planner, f"../{other.name}/t.csv")


def test_a_refusal_of_a_bad_table_names_line_and_column_but_not_the_content(tmp_path):
    (tmp_path / "bad.csv").write_text(f"{SECRET},q1_rad,q2_rad\n0,1,2\n")
    with pytest.raises(PlanInvalid) as info:
        track_table(planner_for(tmp_path), "bad.csv")
    assert "line 1, column 1: unknown column" in str(info.value) and SECRET not in str(info.value)
    (tmp_path / "bad2.csv").write_text(f"t_s,q1_rad,q2_rad\n0,1,2\n0.1,{SECRET},2\n")
    with pytest.raises(PlanInvalid) as info:
        track_table(planner_for(tmp_path), "bad2.csv")
    assert "line 3, column 2 (q1_rad): is not a number" in str(info.value) and SECRET not in str(info.value)
    # `sepa run` reads the operator's own file: there the bad cell is shown
    with pytest.raises(TrajectoryError, match=SECRET):
        load_table(tmp_path / "bad2.csv")


def test_the_size_limit_and_configured_directories(tmp_path):
    tdir = tmp_path / "tables"
    tdir.mkdir()
    write_table(tdir / "big.csv", n=200)
    write_table(tmp_path / "here.csv")
    planner = planner_for(tmp_path, 'service.trajectory_dirs=["tables"]', "service.trajectory_max_bytes=2048")
    assert planner.trajectory_dirs == [tmp_path / "tables"]
    with pytest.raises(PlanInvalid, match="more than the limit of 2048 bytes"):
        track_table(planner, tdir / "big.csv")
    with pytest.raises(PlanInvalid, match="outside the directories"):  # the config's own dir no longer counts
        track_table(planner, "here.csv")


def test_without_a_config_file_tables_need_configured_directories():
    planner = Planner(load_config(None, ["loop.rate_hz=500"]).config, "<embedded default>")
    with pytest.raises(PlanRefused, match="set service.trajectory_dirs"):
        track_table(planner, "/tmp/x.csv")


# --- [service] bounds -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "key, value, words",
    [
        ("plan_timeout_s", float("inf"), "less than or equal to 20"),
        ("plan_timeout_s", float("nan"), "plan_timeout_s"),
        ("plan_timeout_s", 0.0, "greater than 0"),
        ("plan_timeout_s", 21.0, "less than or equal to 20"),
        ("client_idle_timeout_s", 1e9, "less than or equal to 3600"),
        ("reserved_clients", 0, "greater than or equal to 1"),
        ("trajectory_dirs", [""], "non-empty"),
        ("trajectory_max_bytes", 1 << 40, "less than or equal to"),
    ],
)
def test_service_keys_are_bounded(key, value, words):
    with pytest.raises(ValidationError, match=words):
        ServiceParams(**{key: value})


def test_plan_and_loop_timeouts_must_fit_in_the_time_the_client_waits():
    ServiceParams(plan_timeout_s=18.0, loop_reply_timeout_s=10.0)
    with pytest.raises(ValidationError, match="below the 30 s `sepa send` waits"):
        ServiceParams(plan_timeout_s=20.0, loop_reply_timeout_s=10.0)


# --- the loop refuses a frame taken after its deadline -------------------------------------------
def test_the_loop_refuses_a_command_taken_after_its_deadline_and_applies_one_in_time(tmp_path):
    h = Harness(tmp_path)

    def late(loop):
        return {
            "op": "goto",
            "plan": h.planner.goto(loop.measured_q.copy(), (1.2, 2.6)),
            "expires_ns": time.monotonic_ns() - 1,
        }

    def in_time(loop):
        return {
            "op": "goto",
            "plan": h.planner.goto(loop.measured_q.copy(), (1.2, 2.6)),
            "expires_ns": time.monotonic_ns() + 60_000_000_000,
        }

    log = h.run([(0.1, h.op("arm")), (0.2, late), (0.4, h.op("hold")), (0.5, in_time)], end_t_s=0.8)
    arm, goto_late, hold, goto_ok = h.replies()
    assert arm["ok"] and hold["ok"]
    assert not goto_late["ok"] and goto_late["error"] == "timeout" and "after its deadline" in goto_late["message"]
    assert goto_ok["ok"], goto_ok
    cmds = [(e["op"], e["result"]) for e in events(log, "command")]
    assert cmds == [("arm", "accepted"), ("goto", "refused"), ("hold", "accepted"), ("goto", "accepted")]
    assert states(log).count(("idle", "tracking")) == 1


def test_a_plan_too_big_for_the_link_is_refused_with_its_size(tmp_path, monkeypatch):
    from sepa.service import link
    from sepa.service.control_socket import ControlServer

    plan = track_table(planner_for(tmp_path), write_table(tmp_path / "t.csv", n=2000))
    ControlServer._fits_the_link(plan)  # 2000 samples fit in 16 MiB
    monkeypatch.setattr(link, "MAX_FRAME_BYTES", 100_000)
    with pytest.raises(PlanRefused, match=r"MiB to hand to the loop, more than the link's"):
        ControlServer._fits_the_link(plan)
