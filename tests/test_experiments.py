"""config/source/ (the source's rig experiments) and `sepa study experiments` (issue 14)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from sepa.analysis.identify import tach_noise
from sepa.cli import main as sepa_main
from sepa.config import load_config
from sepa.controllers.units import source_gains_to_params
from sepa.loop import RunTask
from sepa.recorder.reader import read_log
from sepa.run import Runtime
from sepa.studies import experiments as ex

#: a path into the team's reference pages (beside the repository, not in a clone of it)
TEAM_REFERENCE = re.compile(r"\.\./shared\b|\bshared/sp[e]c\b")

SOURCE = ex.SOURCE_CONFIG_DIR
FILES = sorted(SOURCE.glob("*.toml"))
DOCS = Path(__file__).resolve().parents[1] / "docs"


def cfg(name: str):
    return load_config(SOURCE / f"{name}.toml").config


def test_one_configuration_per_experiment_run_on_the_rig():
    numbers = {int(p.name[:2]) for p in FILES}
    assert numbers == {1, 2, 3, 4, 5, 6, 8, 9, 10, 11}  # 7 is a finding across runs, 12 never ran on the rig
    assert len(FILES) >= 20


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_every_source_file_is_faithful_in_rate_friction_and_filter(path):
    c = load_config(path).config
    n = int(path.name[:2])
    assert c.robot.kind == "rig" and c.daq.backend == "sim"
    assert c.loop.rate_hz == (100.0 if n <= 6 else 200.0)
    assert c.controller.model.friction is False  # no friction model in the source's laws
    law = getattr(c.controller, c.controller.name.replace("-", "_"))
    if hasattr(law, "include_friction"):
        assert law.include_friction is False
    analog = c.sim.analog_filters.tach_cutoff_hz
    assert list(analog) == ([50.0, 50.0] if 4 <= n <= 6 else [20.0, 20.0])  # analogue, ahead of the A/D
    assert c.signals.tach_cutoff_hz == pytest.approx(
        c.loop.rate_hz / 2 - 1.0
    )  # the digital one as near "none" as allowed
    text = path.read_text()
    assert "differs from the daemon's recommended rig settings" in text
    assert not TEAM_REFERENCE.search(text)  # the product's own docs, never the team's reference pages


def test_the_gains_are_the_sources_converted_with_the_stated_reading():
    assert list(cfg("02-ct-fast").controller.computed_torque.kp) == [100.0, 100.0]
    r = cfg("06-robust-fast").controller.robust_computed_torque
    assert (list(r.k), list(r.lam), list(r.q), r.alpha) == ([9.0, 8.0], [10.0, 10.0], [5.0, 8.0], 0.7)
    ff = source_gains_to_params("feedforward")
    assert list(cfg("01-ff-medium").controller.feedforward.kv) == pytest.approx(ff["kv"])
    pid = source_gains_to_params("pid", speed_signal="tach")
    p = cfg("08-pid-pid-caseI").controller.pid
    assert list(p.kd) == pytest.approx(pid["kd"]) and p.derivative_on == "measurement"
    p2 = cfg("08-pid-pid-caseII").controller.pid
    assert list(p2.kp) == pytest.approx([0.75 * x for x in pid["kp"]])
    p0 = cfg("08-pid-p-caseI").controller.pid
    assert list(p0.kd) == [0.0, 0.0] and list(p0.ki) == [0.0, 0.0]


def test_the_disturbed_start_is_the_sources_and_sepa_run_refuses_it(tmp_path, capsys):
    c = cfg("03-ct-disturbed")
    assert c.sim.initial_q_rad == pytest.approx((math.radians(25), math.radians(105)))
    assert c.trajectory.approach is False
    assert c.limits.following_error_rad >= 0.6
    code = sepa_main(
        [
            "run",
            "--config",
            str(SOURCE / "03-ct-disturbed.toml"),
            "--lockstep",
            "--duration",
            "1",
            "--log",
            str(tmp_path / "d.mcap"),
        ]
    )
    assert code != 0
    assert "start_tolerance_rad" in capsys.readouterr().err


def test_the_study_replays_a_disturbed_start_and_measures_the_pull_in(tmp_path):
    m = ex.run_one("03-ct-disturbed", SOURCE / "03-ct-disturbed.toml", ["loop.duration_s=3"], tmp_path, disturbed=True)
    assert m.state == "completed" and not m.trips
    assert m.max_error_rad[1] == pytest.approx(math.radians(30), abs=0.02)  # it started 30° off
    assert m.converged_s is not None and 0.0 < m.converged_s < 2.0
    assert not list(tmp_path.iterdir())  # the logs are removed


def test_step_metrics_of_a_replay(tmp_path):
    m = ex.run_one("11-phase-plane-pd", SOURCE / "11-phase-plane-pd.toml", ["loop.duration_s=4"], tmp_path)
    assert len(m.steps) == 1 and m.steps[0]["t_s"] == 1.0  # the double step is not a single step
    assert all(r is not None and 0.0 < r < 3.0 for r in m.steps[0]["rise_s"])
    assert 0.0 <= m.saturation_fraction <= 1.0


def test_sign_changes_count_crossings_beyond_the_band():
    import numpy as np

    assert ex._sign_changes(np.array([0.1, 0.005, -0.005, 0.1])) == 0
    assert ex._sign_changes(np.array([0.1, -0.05, 0.05, -0.02, 0.0])) == 3


def test_findings_name_each_source_statement_and_judge_it():
    def run(name, worst, **kw):
        return ex.RunMetrics(
            name=name,
            config="",
            overrides=[],
            state="completed",
            trips=[],
            max_error_rad=[worst, worst],
            rms_error_rad=[worst / 2] * 2,
            saturation_fraction=kw.pop("sat", 0.0),
            **kw,
        )

    runs = {
        n: run(n, w, max_error_at_reversal=True)
        for n, w in (("01-ff-medium", 0.06), ("01-ff-fast", 0.07), ("02-ct-medium", 0.03), ("02-ct-fast", 0.05))
    }
    runs["03-ff-disturbed"] = run("03-ff-disturbed", 0.5, converged_s=None)
    runs["03-ct-disturbed"] = run("03-ct-disturbed", 0.5, converged_s=0.4)
    out = {(f.number, f.statement): f.holds for f in ex.findings(runs, [])}
    assert out[(2, "computed torque tracks better than feed-forward")] is True
    assert out[(2, "computed torque: the slower sine tracks better than the faster")] is True
    assert out[(3, "from the disturbed start computed torque converges faster than feed-forward")] is True
    runs["02-ct-fast"] = run("02-ct-fast", 0.08)
    out = {(f.number, f.statement): f.holds for f in ex.findings(runs, [])}
    assert out[(2, "computed torque tracks better than feed-forward")] is False


def test_identify_estimates_the_tachometer_noise_of_a_log(tmp_path):
    for level in (0.02, 0.05):
        log_path = tmp_path / f"n{level}.mcap"
        rt = Runtime(
            load_config(
                SOURCE / "06-robust-fast.toml",
                [
                    "sim.time_base=lockstep",
                    f"sim.sensors.tach_noise_v={level}",
                    "loop.rate_hz=1000",
                    "signals.tach_cutoff_hz=499",
                ],
            ),
            log_path,
            3.0,
        )
        rt.start()
        try:
            rt.loop.run(RunTask(rt.duration_s))
        finally:
            result = rt.finish()
        est = tach_noise(read_log(result.parts))
        assert est["rms_v"] == pytest.approx([level, level], rel=0.08)


def test_study_cli_refuses_a_missing_report_directory(capsys):
    assert sepa_main(["study", "experiments", "--markdown", "/nonexistent/dir/E.md"]) == 2
    assert "--markdown" in capsys.readouterr().err


def test_the_report_in_docs_is_the_commands():
    text = (DOCS / "EXPERIMENTS.md").read_text()
    assert "Generated by `sepa study experiments" in text
    for name in ex.SOURCE_FIGURES:
        assert f"`{name}`" in text
    assert "## The source's findings" in text


def test_study_cli_writes_the_table_the_report_and_the_figure(tmp_path, capsys):
    configs = tmp_path / "source"
    configs.mkdir()
    text = (SOURCE / "06-robust-fast.toml").read_text().replace("duration_s = 16.0", "duration_s = 2.0")
    (configs / "06-robust-fast.toml").write_text(text)
    md, png = tmp_path / "E.md", tmp_path / "E.png"
    assert (
        sepa_main(
            [
                "study",
                "experiments",
                "--configs",
                str(configs),
                "--no-effects",
                "--markdown",
                str(md),
                "--plot",
                str(png),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "06-robust-fast" in out and "0.2" in out
    report = md.read_text()
    assert f"Generated by `sepa study experiments --no-effects --markdown {md} --plot {png}`" in report
    assert "![source vs simulator, and the effect variants](E.png)" in report
    assert "| 6 | `06-robust-fast` | ≈ 0.2 |" in report
    assert png.read_bytes()[:4] == b"\x89PNG"
