"""Sensitivities by CasADi AD (tuner/analysis/sensitivity.py) against central finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.errors import ConfigError
from plant.parameters import PARAM_NAMES
from plant.uncertainty import UncertaintyBox
from tuner.analysis.sensitivity import sensitivities
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.sim.closed_loop import SimulationSpec
from tuner.tuning.objective import TERM_NAMES, scenario_terms_function

SMOOTH = SimulationSpec(duration=1.0, clamp="smooth")
BOX = UncertaintyBox.default()
K_TUNED = cl_law(CLGains(epsilon=2.2, c0=2.8)).K


def _terms(K, p_vec, spec=SMOOTH):
    return np.array(scenario_terms_function(spec)(K, p_vec)[0]).ravel()


def _fd(K, names, base, h=1e-5, spec=SMOOTH):
    """Central difference of the terms in log theta, theta moving every name in ``names``."""
    out = []
    for s in (1.0, -1.0):
        p = base.copy()
        for n in names:
            p[PARAM_NAMES.index(n)] *= math.exp(s * h)
        out.append(_terms(K, p, spec))
    return (out[0] - out[1]) / (2 * h)


@pytest.fixture(scope="module")
def result():
    return sensitivities(K_TUNED, BOX, SMOOTH)


def test_ad_matches_central_differences(result):
    base = BOX.nominal.to_vector()
    for j, names in enumerate(result.names):
        fd = _fd(K_TUNED, names, base)
        ad = result.d_dlogp[:, j]
        scale = np.maximum(np.abs(result.terms), 1e-12)
        # O(h^2) truncation and round-off: agreement to ~1e-6 of each term
        np.testing.assert_allclose(ad / scale, fd / scale, atol=2e-6, err_msg=str(names))


def test_tied_parameters_move_together(result):
    j = [iv.name for iv in BOX.intervals].index("K_t")
    assert result.names[j] == ("K_t", "K_m")
    assert result.parameters[j] == "K_t (= K_m)"
    base = BOX.nominal.to_vector()
    separate = _fd(K_TUNED, ["K_t"], base) + _fd(K_TUNED, ["K_m"], base)
    np.testing.assert_allclose(result.d_dlogp[:, j], separate, rtol=1e-5, atol=1e-12)


def test_elasticity_and_box_change_definitions(result):
    np.testing.assert_allclose(result.elasticity, result.d_dlogp / result.terms[:, None])
    widths = np.log(result.intervals[:, 1] / result.intervals[:, 0])
    np.testing.assert_allclose(result.box_change_pct, 100 * result.elasticity * widths[None, :])
    np.testing.assert_allclose(result.terms, _terms(K_TUNED, BOX.nominal.to_vector()))


def test_physics_signs(result):
    """A stiffer link deflects less; a longer (heavier, slower) link settles later."""
    names = [n[0] for n in result.names]
    peak = TERM_NAMES.index("alpha_peak")
    itae = TERM_NAMES.index("itae")
    assert result.elasticity[peak, names.index("K_st")] < 0
    assert result.elasticity[itae, names.index("L_link")] > 0


def test_exact_clamp_is_differentiable_away_from_the_corners():
    spec = SimulationSpec(duration=1.0)  # tuned gains stay below 4.2 V: no clamp corners
    r = sensitivities(K_TUNED, BOX, spec)
    base = BOX.nominal.to_vector()
    fd = _fd(K_TUNED, r.names[0], base, spec=spec)
    np.testing.assert_allclose(r.d_dlogp[:, 0], fd, rtol=1e-5, atol=1e-12)


@pytest.mark.slow
def test_document_and_figure(result, tmp_path):
    doc = result.document()
    assert [p["name"] for p in doc["parameters"]] == result.parameters
    assert set(doc["parameters"][0]["elasticity"]) == set(TERM_NAMES)
    assert "| K_st |" in result.markdown()
    from tuner.plots.common import save_figure
    from tuner.plots.sensitivity import plot_sensitivity

    save_figure(plot_sensitivity(result), tmp_path / "s.png")
    assert (tmp_path / "s.png").stat().st_size > 10_000


def test_bad_K():
    with pytest.raises(ConfigError, match=r"K: every entry must be finite"):
        sensitivities(np.array([1.0, np.nan, 0.0, 0.0]), BOX, SMOOTH)


def test_motor_parameters_enter_only_through_eta_m_eta_g_over_R_m(result):
    """beta and the back-EMF damping both scale with eta_m eta_g / R_m (eq. 31): the three
    elasticities must be equal (and opposite for R_m) for every term."""
    names = [n[0] for n in result.names]
    em, eg, rm = (result.elasticity[:, names.index(n)] for n in ("eta_m", "eta_g", "R_m"))
    np.testing.assert_allclose(em, eg, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(em, -rm, rtol=1e-9, atol=1e-12)
