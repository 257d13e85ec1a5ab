"""Tests of tuner/analysis/high_fidelity.py: the high-fidelity Monte Carlo report, verdict, files.

The design-model numbers must be tuner.sim.closed_loop.simulate's, the high-fidelity ones
tuner.sim.metrics.step_metrics of tuner.sim.hifi_loop.simulate_high_fidelity on the same iid sample
(true and measured tip angle, the sample's modal damping and gauge error), the files must
be written, and the verdict must follow the rule: any case unstable (spectral radius of the
sampled loop from tuner.sim.sampled_loop, computed here) or not settled or outside the limits
fails.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from _shared import DAMPED, STABLE, TABLE1, UNSTABLE

from plant.errors import ConfigError
from plant.hifi_sim import HifiSpec
from plant.uncertainty import Scenario, UncertaintyBox
from tuner.analysis.high_fidelity import (
    HIFI_FIGURE,
    HIFI_METRICS,
    HIFI_SUMMARY,
    hifi_label,
    hifi_metrics,
    linear_loop_of,
    validate_high_fidelity,
)
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import load_gains_file, write_gains_file
from tuner.sim.closed_loop import SimulationSpec, simulate
from tuner.sim.hifi_loop import simulate_high_fidelity
from tuner.sim.metrics import METRIC_NAMES
from tuner.sim.sampled_loop import LoopModel, discretise, spectral_radius
from tuner.sim.validation_cases import iid_unit_samples
from tuner.tuning.specification import Specification


def _loaded(tmp_path_factory, gains: CLGains):
    path = tmp_path_factory.mktemp("g") / "gains.json"
    write_gains_file(path, gains, TABLE1)
    return load_gains_file(path, require_validation=False)


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    return _loaded(tmp_path_factory, DAMPED)


@pytest.mark.slow
def test_validate_high_fidelity_writes_its_files(loaded, tmp_path):
    box = UncertaintyBox.default(loaded.params)
    spec = SimulationSpec(duration=3.0, v_max=loaded.voltage_limit_V)
    lines: list[str] = []
    summary = validate_high_fidelity(
        loaded, box=box, samples=3, seed=7, spec=spec, out=tmp_path, progress=lines.append
    )
    assert lines == ["  1/1 tasks done"]  # one chunk of the 4 cases
    assert (tmp_path / HIFI_FIGURE).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / HIFI_SUMMARY).read_text().splitlines()[2] == (
        f"**{summary['verdict']['line']}**"
    )
    on_disk = json.loads((tmp_path / HIFI_METRICS).read_text())
    assert on_disk["samples"] == 3 and len(on_disk["per_sample"]) == 3
    assert summary["files"]["metrics"].endswith(HIFI_METRICS)
    # Nominal case: the design model is simulate(), the high-fidelity run is reproducible.
    nominal = summary["nominal"]
    law = cl_law(loaded.gains, loaded.params, loaded.friction)
    assert nominal["design"] == pytest.approx(
        simulate(law, loaded.params, spec).metrics().to_dict()
    )
    hifi = HifiSpec()
    hf = simulate_high_fidelity(
        law.K,
        hifi.plant_params(loaded.params),
        theta_d=spec.theta_d,
        duration=spec.duration,
        v_max=spec.v_max,
        spec=dataclasses.replace(hifi, seed=0),
    )
    assert nominal["hifi_true"] == pytest.approx(hifi_metrics(hf).to_dict())
    assert nominal["hifi_measured"] == pytest.approx(hifi_metrics(hf, measured=True).to_dict())
    # Sample i is the i-th iid point of the box (the changed parameters are reported).
    samples = box.scenarios_at_unit(iid_unit_samples(box.dimension, 3, 7))
    assert "per_sample" not in summary  # in the file only
    first = on_disk["per_sample"][0]
    assert first["parameters_changed"]["K_st"] == samples[0].params.K_st
    assert first["parameters_changed"]["modal_damping"] == samples[0].modal_damping
    assert first["parameters_changed"]["gauge_gain"] == samples[0].gauge_gain
    design0 = simulate(law, samples[0].params, spec).metrics().to_dict()
    assert first["design"] == pytest.approx(
        {k: ("inf" if v == math.inf else v) for k, v in design0.items()}
    )
    # Aggregates and differences over every metric.
    for rec in ("design", "hifi_true", "hifi_measured"):
        agg = summary["aggregate"][rec]
        assert agg["count"] == 3
        for key in METRIC_NAMES:
            assert agg[key]["best"] <= agg[key]["median"] <= agg[key]["worst"]
    assert set(summary["difference"]) == set(METRIC_NAMES)
    # For these well-damped gains the nominal high-fidelity loop stays close to the prediction
    # (measured: settling 1.99 vs 1.93 s, overshoot 0.3 %).
    assert nominal["hifi_true"]["settling_time_s"] == pytest.approx(
        nominal["design"]["settling_time_s"], abs=0.3
    )
    assert math.isfinite(nominal["max_tip_difference_deg"])


@pytest.mark.slow
def test_validate_high_fidelity_nominal_only(loaded, tmp_path):
    spec = SimulationSpec(duration=1.0)
    box = UncertaintyBox.default(loaded.params)
    summary = validate_high_fidelity(
        loaded,
        box=box,
        samples=0,
        seed=0,
        spec=spec,
        out=tmp_path / "n",
        hifi=HifiSpec.ideal(n_modes=1),
    )
    assert summary["aggregate"]["design"]["count"] == 1
    assert json.loads((tmp_path / "n" / HIFI_METRICS).read_text())["per_sample"] == []
    # no box samples: no yield and no bound, and the summary does not claim one
    assert summary["verdict"]["yield"] is None and summary["verdict"]["bound"] is None
    assert "Yield" not in summary["markdown"]
    assert summary["hifi"]["n_modes"] == 1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"samples": -1}, r"samples: expected a whole number >= 0"),
        ({"seed": 0.5}, r"seed: expected a whole number"),
        ({"hifi": {}}, r"hifi: expected a HifiSpec"),
        ({"spec": None}, r"spec: expected a SimulationSpec"),
        ({"seed": -1}, r"seed: expected a whole number >= 0, got -1"),
        (
            {"limits": {"settling_time_s": 1.0}},
            r"limits: expected a Specification or None, got dict",
        ),
        ({"confidence": 1.5}, r"confidence: must be finite and in \(0, 1\), got 1.5"),
    ],
)
def test_validate_high_fidelity_refuses_bad_arguments(loaded, tmp_path, kwargs, match):
    args = {
        "box": UncertaintyBox.default(loaded.params),
        "samples": 1,
        "seed": 0,
        "spec": SimulationSpec(duration=1.0),
        "out": tmp_path,
    }
    with pytest.raises(ConfigError, match=match):
        validate_high_fidelity(loaded, **{**args, **kwargs})
    assert not any(tmp_path.iterdir())  # refused before anything is written


# --------------------------------------------------------------------------- verdict
def _radii(K, loaded, box, samples, seed, hifi):
    """Spectral radius of every case's sampled loop, built here from the cases' scenarios."""
    scen = box.scenarios_at_unit(iid_unit_samples(box.dimension, samples, seed))
    cases = [Scenario(params=loaded.params, modal_damping=hifi.modal_damping), *scen]
    loop = LoopModel(n_modes=hifi.n_modes, rate_hz=hifi.rate_hz)
    return spectral_radius(K, discretise(cases, loop))


@pytest.mark.slow
def test_stable_gains_pass(tmp_path_factory, tmp_path):
    loaded = _loaded(tmp_path_factory, STABLE)
    box = UncertaintyBox.default(loaded.params)
    spec = SimulationSpec(duration=3.0, v_max=loaded.voltage_limit_V)
    s = validate_high_fidelity(loaded, box=box, samples=3, seed=11, spec=spec, out=tmp_path)
    v = s["verdict"]
    assert v["passed"] and v["failed_cases"] == 0 and v["cases"] == 4
    assert v["line"].startswith(f"PASS on the {hifi_label(HifiSpec())}: nominal + 3 iid box")
    assert v["bound"] == pytest.approx(1 - 0.01 ** (1 / 3))
    assert v["yield"] == 1.0
    radii = _radii(loaded.K, loaded, box, 3, 11, HifiSpec())
    got = [c["spectral_radius"] for c in s["checks"]]
    np.testing.assert_allclose(got, radii, rtol=1e-10)
    assert all(c["stable"] and c["settled"] and c["within_spec"] for c in s["checks"])
    assert "| nominal | 0.99" in s["markdown"] and s["markdown"].count("| pass |") == 4


@pytest.mark.slow
def test_unstable_gains_fail(tmp_path_factory, tmp_path):
    loaded = _loaded(tmp_path_factory, UNSTABLE)
    np.testing.assert_allclose(loaded.K, [14.04, -1.466, 1.510, 0.0565], rtol=1e-8)
    box = UncertaintyBox.default(loaded.params)
    spec = SimulationSpec(duration=2.0, v_max=loaded.voltage_limit_V)
    s = validate_high_fidelity(loaded, box=box, samples=2, seed=3, spec=spec, out=tmp_path)
    v = s["verdict"]
    radii = _radii(loaded.K, loaded, box, 2, 3, HifiSpec())
    assert np.all(radii >= 1.0)
    assert not v["passed"] and v["unstable"] == 3 and v["failed_samples"] == 2
    assert v["bound"] == 1.0 and v["yield"] == 0.0
    assert v["line"].startswith(f"FAIL on the {hifi_label(HifiSpec())}: 3 of 3 cases fail")
    assert "Yield over the 2 box samples (stable and settled): 0.0% (2 violate)" in s["markdown"]
    assert s["checks"][0]["reasons"][0] == f"unstable (spectral radius {radii[0]:.6f})"


@pytest.mark.slow
def test_limits_decide_and_are_reported(tmp_path_factory, tmp_path):
    loaded = _loaded(tmp_path_factory, STABLE)
    box = UncertaintyBox.default(loaded.params)
    spec = SimulationSpec(duration=3.0, v_max=loaded.voltage_limit_V)
    limits = Specification(settling_s_max=1.0, overshoot_pct_max=1e3, peak_alpha_deg_max=90.0)
    s = validate_high_fidelity(
        loaded, box=box, samples=1, seed=0, spec=spec, out=tmp_path, limits=limits
    )
    v = s["verdict"]
    assert not v["passed"] and v["outside_spec"] == 2 and v["unstable"] == 0
    assert f"required: stable, {limits.describe()}" in v["line"]
    assert "settling <= 1 s" in v["line"]
    assert s["checks"][0]["reasons"][0].startswith("outside the spec: settling_time_s 2.")
    assert s["limits"] == limits.to_dict()


def test_linear_loop_of_the_high_fidelity_spec():
    assert linear_loop_of(HifiSpec()) == LoopModel()
    assert linear_loop_of(HifiSpec(gauge_position=None)) == LoopModel(alpha_source="tip")
    assert linear_loop_of(HifiSpec(delay_samples=1, rate_hz=500.0)) == LoopModel(
        delay_samples=1, rate_hz=500.0
    )
    # friction, inductance and exact velocities are not the linear sampled loop
    assert linear_loop_of(HifiSpec(coulomb_Nm=0.01)) is None
    assert linear_loop_of(HifiSpec.ideal()) is None
    assert "1-sample delay" in hifi_label(HifiSpec(delay_samples=1))
