"""The symbolic design model against eqs. (32)-(33) solved by hand."""

import numpy as np
import pytest
from _reference import BETA, D_EQ, J_HUB, J_LINK, K_ST, plant_rhs
from _shared import TABLE1

from plant.design_model import design_dynamics, linearise
from plant.parameters import FlexibleLinkParams


def test_dynamics_match_hand_solution_of_32_33():
    rng = np.random.default_rng(0)
    f = design_dynamics()
    p = TABLE1.to_vector()
    for _ in range(20):
        x = rng.normal(size=4)
        V = rng.normal() * 3
        got = np.array(f(x, V, p)).ravel()
        np.testing.assert_allclose(got, plant_rhs(x, V), rtol=1e-12, atol=1e-12)


def test_dynamics_follow_parameters():
    p = FlexibleLinkParams(K_st=1.3, J_hub=2.5e-3, B_eq=0.015)
    x = np.array([0.1, -0.3, 0.7, 2.0])
    got = np.array(design_dynamics()(x, 1.5, p.to_vector())).ravel()
    want = plant_rhs(x, 1.5, k_st=1.3, j_hub=2.5e-3, d_eq=p.D_eq, beta=p.beta, j_link=p.J_link)
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_linearisation_entries_closed_form():
    A, B = linearise()
    # theta'' = (beta V - D t' + K a)/J_h ; alpha'' = -K a/J_l - theta''
    assert A[3, 0] == pytest.approx(K_ST / J_HUB)
    assert A[3, 3] == pytest.approx(-D_EQ / J_HUB)
    assert A[2, 0] == pytest.approx(-K_ST / J_LINK - K_ST / J_HUB)
    assert B[3, 0] == pytest.approx(BETA / J_HUB)
    assert B[2, 0] == pytest.approx(-BETA / J_HUB)
    assert np.all(A[:, 1] == 0), "no force depends on the hub angle itself"


def test_free_oscillation_frequency():
    # without damping the flexible mode is omega^2 = K_st (J_l + J_h) / (J_l J_h)
    p = FlexibleLinkParams(B_eq=1e-12, K_m=1e-12)
    A, _ = linearise(p)
    w = np.max(np.abs(np.linalg.eigvals(A).imag))
    assert w == pytest.approx(np.sqrt(K_ST * (J_LINK + J_HUB) / (J_LINK * J_HUB)), rel=1e-6)
