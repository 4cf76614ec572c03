"""CLI papercuts of issue 15 point 5: each case as a user meets it, and each failed on the old code.

- an error from ``--set`` names that option, not ``<embedded default>``;
- ``sepa model torque`` at a singularity and ``sepa model kinematics`` of an unreachable tip are
  refusals (exit 1) with a message, not a silent 0 or the bad-usage 2;
- ``sepa log salvage`` of an intact log says there is nothing to salvage and writes no copy;
- a goto refused for speed, acceleration or torque says the shortest ``--time`` that passes.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import pytest

from sepa.cli import main
from sepa.config import load_config
from sepa.errors import UsageError
from sepa.motion import MotionContext, MotionRefused, round_up_2, validate_motion
from sepa.output_stage import OutputStage
from sepa.run import trajectory_limits
from sepa.service.planner import Planner, PlanRefused
from sepa.trajectories import PointToPointTrajectory, quintic_between

REPO = Path(__file__).resolve().parents[1]

# --- --set blamed on itself -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "override, rest",
    [
        ("loop.rate_hz=abc", "loop.rate_hz: Input should be a valid number"),
        ("loop.rate_hz=inf", "loop.rate_hz: must be a finite number"),
        ("loop.rte_hz=100", "loop.rte_hz: unknown key (did you mean rate_hz?)"),
        ("output.channels=[{ka_a_per_v=1e300}, {}]", "output.channels.0.ka_a_per_v"),
    ],
)
def test_a_bad_set_value_is_blamed_on_its_set_option(override, rest):
    with pytest.raises(UsageError) as info:
        load_config(None, ["controller.name=pid", override])
    msg = str(info.value)
    assert msg.startswith(f"--set {override}: {rest}"), msg
    assert "<embedded default>" not in msg


def test_a_file_error_stays_on_the_file_and_a_cross_check_names_both(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    text = (REPO / "config" / "default.toml").read_text()
    bad.write_text(text.replace("rate_hz = 1000.0", 'rate_hz = "fast"', 1))
    with pytest.raises(UsageError) as info:
        load_config(bad, ["controller.name=pid"])
    assert str(info.value).startswith(f"{bad}: loop.rate_hz:"), info.value
    # a value of the file refused because of a --set value: both are named
    robust = REPO / "config" / "rig-robust.toml"
    assert main(["check-config", str(robust), "--set", "loop.rate_hz=100"]) == 2
    err = capsys.readouterr().err
    assert f"{robust} with --set loop.rate_hz=100: signals." in err, err


# --- sepa model: refusals ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "robot, q",
    [("rig", "1.0,1.0"), ("sepa-redundant", "0.3,0.3"), ("sepa-serial", f"0.5,{0.5 + math.pi}")],
)
def test_model_torque_at_a_singularity_is_refused_with_exit_1(capsys, robot, q):
    rc = main(["model", "torque", "--robot", robot, f"--q={q}", "--qd=0,0", "--qdd=0,0"])
    out, err = capsys.readouterr()
    assert rc == 1 and out == ""
    assert "refused" in err and "singularity" in err and "kπ" in err, err


def test_model_torque_next_to_the_singularity_still_answers(capsys):
    assert main(["model", "torque", "--robot", "rig", "--q=1.0,1.01", "--qd=0,0", "--qdd=1,0", "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)["tau"]) == 2


@pytest.mark.parametrize("tip, words", [("0.4,0.4", "reach 0.5 m"), ("0,0", "folded singularity")])
def test_model_kinematics_of_an_unreachable_tip_is_a_refusal_not_bad_usage(capsys, tip, words):
    rc = main(["model", "kinematics", "--robot", "sepa-normal", f"--tip={tip}", "--branch", "+"])
    out, err = capsys.readouterr()
    assert rc == 1 and out == ""
    assert "refused: --tip" in err and words in err, err


# --- sepa log salvage of an intact log ------------------------------------------------------------


@pytest.fixture(scope="module")
def intact_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    rc = main(["run", "--lockstep", "--duration", "0.1", "--json", "--set", f"recorder.directory={d}"])
    assert rc == 0
    (log,) = d.glob("*.mcap")
    return log


def test_salvage_of_an_intact_log_says_so_and_writes_no_copy(intact_log, capsys):
    capsys.readouterr()
    assert main(["log", "salvage", str(intact_log)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"nothing to salvage: {intact_log} is intact (")
    cycles = int(out.split("(")[1].split()[0])
    assert cycles > 0
    assert sorted(p.name for p in intact_log.parent.iterdir()) == [intact_log.name]
    assert main(["log", "salvage", str(intact_log), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["intact"] is True and report["output"] is None and report["cycles"] == cycles


def test_salvage_of_a_cut_log_still_salvages(intact_log, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    data = intact_log.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    assert main(["log", "salvage", str(cut), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["intact"] is False and report["source_truncated"]
    assert (tmp_path / "cut.salvaged.mcap").is_file()
    # the salvaged copy is itself intact: salvaging it again is nothing to do
    assert main(["log", "salvage", str(tmp_path / "cut.salvaged.mcap")]) == 0
    assert "it is itself a salvaged copy" in capsys.readouterr().out


# --- the shortest feasible --time -----------------------------------------------------------------


def _context(*overrides: str) -> MotionContext:
    cfg = load_config(None, list(overrides)).config
    est = cfg.estimate()
    return MotionContext(est, trajectory_limits(cfg, OutputStage(cfg.output, est)), cfg.loop.rate_hz)


@pytest.fixture(scope="module")
def ctx():
    """The embedded default: the rig's amplifiers make the torque limit the tightest."""
    return _context()


@pytest.fixture(scope="module")
def slow():
    """Speed and acceleration limits low enough to decide before the torque limit does."""
    return _context("limits.qd_max_rad_s=[1.0, 1.0]", "limits.qdd_max_rad_s2=[5.0, 5.0]")


def _refusal(ctx, traj) -> MotionRefused | None:
    try:
        validate_motion(ctx, traj)
    except MotionRefused as exc:
        return exc
    return None


@pytest.mark.parametrize(
    "context, q0, qf, decides",
    [
        ("slow", (0.5, 2.0), (1.0, 2.5), "speed"),  # 0.5 rad per joint: the speed limit decides
        ("slow", (0.5, 2.0), (0.52, 2.02), "acceleration"),  # a short move: the acceleration limit
        ("slow", (0.3, 2.2), (1.3, 2.4), "speed"),
        ("ctx", (0.5, 2.0), (1.0, 2.5), "torque"),  # the rig's default: its amplifiers decide
        ("ctx", (0.3, 2.2), (0.4, 2.1), "torque"),
    ],
)
def test_a_refused_quintic_says_the_shortest_duration_that_passes(request, context, q0, qf, decides):
    ctx = request.getfixturevalue(context)
    exc = _refusal(ctx, quintic_between(q0, qf, 0.02))
    assert exc is not None and exc.shortest_s is not None, exc
    assert f"needs at least {exc.shortest_s:.3f} s" in str(exc)
    assert _refusal(ctx, quintic_between(q0, qf, exc.suggested_s())) is None
    assert _refusal(ctx, quintic_between(q0, qf, exc.shortest_s)) is None
    longest_refused = _refusal(ctx, quintic_between(q0, qf, 0.99 * exc.shortest_s))
    assert longest_refused is not None and longest_refused.kind == decides, longest_refused


def test_the_shortest_duration_is_the_closed_form_of_the_issue(slow):
    lim = slow.limits
    for d in (0.5, 0.02):
        peak_v = 15 / 8 * d / lim.qd_max_rad_s[0]  # peak speed 15/8·Δ/T
        peak_a = math.sqrt(10 / math.sqrt(3) * d / lim.qdd_max_rad_s2[0])  # peak accel 10/√3·Δ/T²
        exc = _refusal(slow, PointToPointTrajectory((0.5, 2.0), (0.5 + d, 2.0 + d), 0.01, "quintic"))
        assert exc.shortest_s == pytest.approx(max(peak_v, peak_a), rel=1e-6)


def test_a_path_through_the_singularity_margin_says_no_duration_helps(ctx):
    exc = _refusal(ctx, quintic_between((0.5, 2.0), (2.0, 2.1), 5.0))
    assert exc is not None and exc.kind == "singularity" and exc.no_time_helps and exc.shortest_s is None
    assert "no duration helps" in str(exc)


@pytest.mark.parametrize("x, up", [(0.496, 0.5), (0.4225, 0.43), (1.234, 1.3), (0.5, 0.5), (12.01, 13.0)])
def test_round_up_2(x, up):
    assert round_up_2(x) == up and round_up_2(x) >= x


def test_goto_with_too_short_a_time_suggests_the_time_to_type():
    planner = Planner(load_config(None).config, "<embedded default>")
    with pytest.raises(PlanRefused) as info:
        planner.goto((0.5, 2.0), (1.0, 2.5), time_s=0.05)
    msg = str(info.value)
    assert msg.endswith(": try --time 0.43"), msg
    assert "needs at least 0.423 s" in msg
    planner.goto((0.5, 2.0), (1.0, 2.5), time_s=0.43)  # the suggestion passes
    with pytest.raises(PlanRefused, match=r"no duration helps: the path itself is refused"):
        planner.goto((0.5, 2.0), (2.0, 2.1), time_s=5.0)


# --- identify --write-config: a valid configuration -----------------------------------------------


@pytest.fixture(scope="module")
def fast_sine_log(tmp_path_factory):
    """A lockstep run of the simulated rig on a fast sine (5 rad/s, 0.25 rad, 6 s): enough excitation."""
    d = tmp_path_factory.mktemp("ident")
    log = d / "fast-sine.mcap"
    q0 = f"[{math.pi / 2 - 0.25}, {math.pi - 0.25}]"
    sets = ["trajectory.omega_rad_s=5.0", "trajectory.amplitude_rad=0.25", f"sim.initial_q_rad={q0}"]
    argv = ["run", "--lockstep", "--duration", "6", "--json", "--log", str(log)]
    assert main(argv + [a for s in sets for a in ("--set", s)]) == 0
    return log


def _identified(capsys, *argv) -> dict:
    capsys.readouterr()
    assert main(["identify", *argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)["parameters"]


def _assert_holds_the_identified_model(path: Path, p: dict) -> None:
    from sepa.robots import rig

    est = load_config(path).config.estimate()
    assert est.a11 == pytest.approx(p["inertia_scale"]["value"] * rig().a11)
    assert est.coulomb_nm == pytest.approx([max(0.0, x["value"]) for x in p["coulomb_nm"]])
    assert est.viscous_nms == pytest.approx([max(0.0, x["value"]) for x in p["viscous_nms"]])


def test_identify_write_config_writes_a_complete_valid_configuration(fast_sine_log, tmp_path, capsys):
    out = tmp_path / "identified.toml"
    p = _identified(capsys, str(fast_sine_log), "--write-config", str(out))
    assert main(["check-config", str(out)]) == 0
    capsys.readouterr()
    _assert_holds_the_identified_model(out, p)
    # the rest is the run's own configuration, as the log recorded it
    from sepa.analysis.loading import log_config
    from sepa.recorder.reader import read_log

    run = log_config(read_log(fast_sine_log)).model_dump(mode="json")
    written = load_config(out).config.model_dump(mode="json")
    assert written["controller"]["model"]["form"] == "coefficients"
    run["controller"].pop("model"), written["controller"].pop("model")
    assert written == run


def test_identify_write_config_merges_into_the_given_config_keeping_the_rest(fast_sine_log, tmp_path, capsys):
    base = tmp_path / "mine.toml"
    original = (
        (REPO / "config" / "default.toml")
        .read_text()
        .replace("[controller.pid]", "# my own note, kept\n[controller.pid]", 1)
    )
    base.write_text(original)
    out = tmp_path / "merged.toml"
    p = _identified(capsys, str(fast_sine_log), "--config", str(base), "--write-config", str(out))
    assert main(["check-config", str(out)]) == 0
    capsys.readouterr()
    _assert_holds_the_identified_model(out, p)
    merged = out.read_text()
    assert "# my own note, kept\n[controller.pid]" in merged
    # every line of the given file outside its [controller.model] table is there, in order
    model_lines = {'form = "nominal"', "friction = true", "[controller.model]"}
    kept = [ln for ln in original.splitlines() if ln not in model_lines]
    it = iter(merged.splitlines())
    assert all(any(ln == m for m in it) for ln in kept)
    a, b = tomllib.loads(original), tomllib.loads(merged)
    a["controller"].pop("model"), b["controller"].pop("model")
    assert a == b
    assert base.read_text() == original  # the given file itself is not touched


def test_identify_write_config_into_a_missing_directory_says_so(fast_sine_log, tmp_path, capsys):
    out = tmp_path / "no-such-dir" / "x.toml"
    assert main(["identify", str(fast_sine_log), "--write-config", str(out)]) == 1
    assert f"--write-config {out}: cannot write: No such file or directory" in capsys.readouterr().err


def test_identify_config_without_write_config_is_bad_usage(fast_sine_log, capsys):
    assert main(["identify", str(fast_sine_log), "--config", "config/default.toml"]) == 2
    assert "--write-config" in capsys.readouterr().err


def test_a_table_given_as_dotted_keys_is_not_merged_blind():
    from sepa.analysis.config_write import replace_table
    from sepa.errors import SepaError

    text = '[controller]\nname = "pid"\nmodel.form = "nominal"\n'
    with pytest.raises(SepaError, match="dotted keys or an inline table"):
        replace_table(text, ("controller", "model"), '[controller.model]\nform = "coefficients"\n')


# --- check-config: units beside every gain --------------------------------------------------------

LAWS = (
    "pid",
    "feedforward",
    "computed-torque",
    "sliding-mode",
    "robust-computed-torque",
    "nonlinear-pid",
    "modulated-pd",
    "phase-plane-pd",
)


@pytest.mark.parametrize("law", LAWS)
def test_check_config_prints_every_gain_of_the_law_with_its_unit(law, capsys):
    assert main(["check-config", "--set", f"controller.name={law}"]) == 0
    out, err = capsys.readouterr()
    resolved = json.loads(out)  # standard output stays the resolved configuration, JSON
    key = law.replace("-", "_")
    section = resolved["controller"][key]
    numeric = [k for k, v in section.items() if isinstance(v, (int, float, list)) and not isinstance(v, bool)]
    lines = {ln.split(" = ")[0].strip(): ln for ln in err.splitlines() if " = " in ln}
    for name in numeric:
        line = lines[f"controller.{key}.{name}"]
        assert "(unit not stated)" not in line, line
        assert json.dumps(section[name]) in line.replace("'", '"'), (line, section[name])


@pytest.mark.parametrize(
    "law, key, unit",
    [
        ("pid", "kp", "N·m/rad"),
        ("pid", "kd", "N·m·s/rad"),
        ("pid", "ki", "N·m/(rad·s)"),
        ("computed-torque", "kp", "1/s²"),
        ("computed-torque", "ki", "1/s³"),
        ("robust-computed-torque", "q", "(rad/s²)/(rad/s)^α"),
        ("robust-computed-torque", "alpha", "dimensionless"),
        ("modulated-pd", "k1", "N·m/rad²"),
        ("phase-plane-pd", "k", "s/rad"),
        ("nonlinear-pid", "k2", "1/rad"),
    ],
)
def test_check_config_units_are_the_ones_of_the_parameter(law, key, unit, capsys):
    assert main(["check-config", "--set", f"controller.name={law}"]) == 0
    err = capsys.readouterr().err
    (line,) = [ln for ln in err.splitlines() if ln.strip().startswith(f"controller.{law.replace('-', '_')}.{key} = ")]
    assert line.endswith(f" {unit}"), line


def test_check_config_says_where_the_source_left_units_unstated(capsys):
    assert main(["check-config", "--set", "controller.name=modulated-pd"]) == 0
    assert "left the units of its modulated-pd gains unstated" in capsys.readouterr().err
    assert main(["check-config", "--set", "controller.name=feedforward"]) == 0
    assert "gains were in volts" in capsys.readouterr().err


def test_a_move_whose_holding_torque_is_too_much_says_no_duration_helps():
    # a vertical cell: gravity alone needs 0.5 N·m at the start, the limit is 0.2 N·m
    vertical = _context("robot.kind=multicell", "robot.orientation=vertical", "limits.torque_limit_nm=[0.2, 0.2]")
    exc = _refusal(vertical, quintic_between((1.4, 2.9), (1.5, 3.0), 0.02))
    assert exc is not None and exc.no_time_helps and exc.shortest_s is None, exc
    assert "no duration of this move passes" in str(exc) and "holding still at (1.400, 2.900) rad" in str(exc)
