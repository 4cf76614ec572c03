"""The AD512 driver's link self-check at open(), and the defaults an emulator without --config runs.

The emulator delays every frame by the configured link's wire time (a lower bound it guarantees
by construction): a card on a 115200-baud link cannot answer a CYCLE in less than 2.65 ms, which
is what the refusal below rests on. No upper bound on this machine's timing is asserted.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from sepa.drivers.ad512 import Ad512Driver, Ad512Params, LinkParams
from sepa.drivers.base import DriverError
from sepa.drivers.emulators.ad512 import Ad512Emulator

ROOT = Path(__file__).resolve().parents[1]
#: timeouts far above any scheduling hiccup; only the baud rate differs between the tests' links
SLOW_OK = dict(request_timeout_s=0.25, max_retries=3, watchdog_timeout_ms=5000)


def test_a_link_slower_than_configured_is_refused_naming_the_figures(tmp_path):
    link = str(tmp_path / "ad512")
    card = Ad512Params(link=LinkParams(baud_rate=115200), **SLOW_OK)  # the emulator's old default
    daemon = Ad512Params(link=LinkParams(baud_rate=921600), **SLOW_OK)  # what rig-ad512.toml believes
    with Ad512Emulator(link, card):
        drv = Ad512Driver(daemon, link, rate_hz=500.0)  # the model allows 1997 Hz at 921600
        with pytest.raises(DriverError) as err:
            drv.open()
    msg = err.value.message
    assert err.value.kind == "config"
    assert "500 Hz" in msg and "fastest of 16" in msg and "baud" in msg
    for key in ("daq.ad512.link", "loop.rate_hz", "daq.ad512.max_round_trip_share"):
        assert key in msg
    check = drv.link_check
    assert check["verdict"] == "refused" and check["round_trip_p50_s"] >= 30 * 10 / 115200
    assert check["implied_baud_rate"] < 130_000  # what the link really is
    assert not drv.link.is_open


def test_a_matching_link_passes_and_its_figures_are_kept(tmp_path):
    link = str(tmp_path / "ad512")
    params = Ad512Params(link=LinkParams(baud_rate=921600), **SLOW_OK)
    with Ad512Emulator(link, params):
        drv = Ad512Driver(params, link, rate_hz=20.0)
        drv.open()
        try:
            check = drv.link_check
            json.dumps(check)
            assert check["verdict"] == "ok" and check["cycles"] == 16 and check["link"] == "UART 921600 baud"
            assert check["round_trip_min_s"] >= 30 * 10 / 921600  # the emulated wire
            assert check["implied_baud_rate"] <= 921600 * 1.01
            assert drv.stats.cycles == 0
            drv.read(1.0)  # the counter continues
            assert drv.skipped_samples == 0 and drv.stale_samples == 0
        finally:
            drv.close()


def test_no_check_without_cycles(tmp_path):
    link = str(tmp_path / "ad512")
    card = Ad512Params(link=LinkParams(baud_rate=115200), **SLOW_OK)
    daemon = Ad512Params(link=LinkParams(baud_rate=921600), link_check_cycles=0, **SLOW_OK)
    with Ad512Emulator(link, card):
        drv = Ad512Driver(daemon, link, rate_hz=500.0)
        drv.open()
        try:
            assert drv.link_check["verdict"] == "not measured"
        finally:
            drv.close()


def test_the_defaults_are_the_shipped_rig_config():
    """`sepa emulate ad512` without --config runs these defaults: the link rig-ad512.toml expects."""
    shipped = tomllib.loads((ROOT / "config" / "rig-ad512.toml").read_text())["daq"]["ad512"]
    assert Ad512Params.model_validate(shipped) == Ad512Params()


def test_after_idle_the_card_emulator_never_integrates_the_whole_gap(tmp_path):
    """The simulated rig behind the card is advanced every idle tick (10 ms) while no request
    comes, so the first request after a silence is answered without a long integration."""
    from sepa.drivers.emulators.ad512 import SimBackplane

    class Spy(SimBackplane):
        steps: list = []

        def _timed(self, fn, *args):
            before = self.sim.t_s
            try:
                return fn(*args)
            finally:
                self.steps.append(self.sim.t_s - before)

        def apply_outputs(self, ao_codes, do_port):
            return self._timed(super().apply_outputs, ao_codes, do_port)

        def sample_volts(self):
            return self._timed(super().sample_volts)

        def idle(self):
            return self._timed(super().idle)

    link = str(tmp_path / "ad512")
    params = Ad512Params(**SLOW_OK)
    spy = Spy(drive_enable_bit=params.drive_enable_bit)
    with Ad512Emulator(link, params, backplane=spy):
        import time

        time.sleep(1.5)
        spy.steps.clear()
        drv = Ad512Driver(params, link, rate_hz=20.0)
        drv.open()
        drv.close()
    assert spy.steps and max(spy.steps) < 0.5, max(spy.steps)
