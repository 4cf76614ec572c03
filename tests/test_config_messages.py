"""What `sepa check-config` tells a person: the nearest key for a misspelt one, modes in octal."""

from __future__ import annotations

import json

import pytest

from sepa.cli import main
from sepa.config import load_config
from sepa.errors import UsageError


@pytest.mark.parametrize(
    "override, hint",
    [
        ("loop.rate_hzz=500", "loop.rate_hzz: unknown key (did you mean rate_hz?)"),
        ("trajectory.omega=1.0", "trajectory.omega: unknown key (did you mean omega_rad_s?)"),
        ("limits.following_error=0.1", "did you mean following_error_rad"),
    ],
)
def test_an_unknown_key_names_the_nearest_known_one(override, hint):
    with pytest.raises(UsageError) as info:
        load_config(None, [override])
    assert hint in str(info.value)


def test_a_key_like_no_other_gets_no_guess():
    with pytest.raises(UsageError) as info:
        load_config(None, ["loop.zzzzqqq=1"])
    assert "unknown key" in str(info.value) and "did you mean" not in str(info.value)


def test_check_config_prints_file_modes_in_octal(capsys):
    assert main(["check-config", "--set", "service.socket_mode=0o640"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["service"]["socket_mode"] == "0o640"
    assert printed["loop"]["rate_hz"] == 1000.0  # numbers stay numbers


def test_an_empty_log_is_summarised_as_no_cycles_not_as_perfect_tracking(tmp_path):
    from _loop_helpers import build_runtime

    from sepa.errors import SepaError
    from sepa.recorder.reader import read_log
    from sepa.summary import format_text, summarize

    rt = build_runtime(tmp_path, overrides=["sim.initial_q_rad=[1.05, 2.2]", "trajectory.approach=false"])
    with pytest.raises(SepaError, match="refused before motion"):
        rt.start()  # refused before any cycle: the log is closed with its start_check event only
    summary = summarize(read_log(rt.log_path), [str(rt.log_path)], rt.rate_hz, [], rt.trajectory.start(), 0)
    text = format_text(summary)
    assert summary["cycles"] == 0
    assert "no cycles recorded" in text and "rms error" not in text
