"""The controller's model estimate and the simulated plant's truth are separate objects."""

import pytest

from sepa.config import load_config
from sepa.run import Runtime


def runtime(tmp_path, *overrides):
    return Runtime(
        load_config(None, ["sim.time_base=lockstep", *overrides]), log_path=tmp_path / "x.mcap", duration_s=1.0
    )


def test_estimate_and_plant_are_distinct_objects(tmp_path):
    rt = runtime(tmp_path)
    plant = rt.driver.true_model
    assert rt.estimate is not plant
    assert rt.controller.model is rt.estimate
    # the plant carries rotor inertia and its own friction model, which the estimate does not know
    assert rt.driver.rotor_inertia_matrix_kgm2[0, 0] > 0
    assert plant.coulomb_nm == (0.0, 0.0) and rt.estimate.coulomb_nm != (0.0, 0.0)


def test_a_wrong_estimate_leaves_the_plant_untouched(tmp_path):
    right = runtime(tmp_path)
    wrong = runtime(
        tmp_path,
        "controller.model.form=coefficients",
        "controller.model.coefficients={a11 = 1.0, a22 = 1.0, a12 = 0.1}",
    )
    assert wrong.estimate.a11 == 1.0 and wrong.estimate.a12 == 0.1
    assert wrong.driver.true_model.a11 == pytest.approx(right.driver.true_model.a11)
    assert wrong.driver.true_model.a12 == pytest.approx(right.driver.true_model.a12)


def test_a_heavier_true_payload_is_not_known_to_the_controller(tmp_path):
    base = runtime(tmp_path)
    heavy = runtime(tmp_path, "sim.payload_kg=0.5")
    assert heavy.driver.true_model.a11 > base.driver.true_model.a11
    assert heavy.estimate.a11 == pytest.approx(base.estimate.a11)
