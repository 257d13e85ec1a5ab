"""Baselines: PFL linearises the hub exactly; LQR is stable and locally optimal."""

import numpy as np
import pytest
import scipy.linalg
from _reference import J_LINK, K_ST, plant_qdd
from _shared import TABLE1

from plant.design_model import linearise
from plant.errors import ConfigError
from tuner.control.baselines import lqr_law, pfl_law
from tuner.sim.closed_loop import closed_loop_poles


def test_pfl_makes_hub_a_second_order_system():
    zeta, wn = 0.6, 6.5
    law = pfl_law(zeta=zeta, omega_n=wn)
    rng = np.random.default_rng(0)
    for _ in range(10):
        e = rng.normal(size=4)
        qdd = plant_qdd(e, float(law.K @ e))
        assert qdd[1] == pytest.approx(-(wn**2) * e[1] - 2 * zeta * wn * e[3], abs=1e-9)


def test_pfl_poles_hub_pair_and_undamped_zero_dynamics():
    poles = closed_loop_poles(pfl_law(zeta=0.6, omega_n=6.5)).poles
    hub = np.roots([1, 2 * 0.6 * 6.5, 6.5**2])
    link = np.array([1j, -1j]) * np.sqrt(K_ST / J_LINK)  # alpha'' + K/J_l alpha = -theta''
    want = np.sort_complex(np.concatenate([hub, link]))
    np.testing.assert_allclose(np.sort_complex(poles), want, atol=1e-8)


def _cost_matrix(A, B, K, Q, R):
    Acl = A + B @ K[None, :]
    return scipy.linalg.solve_continuous_lyapunov(Acl.T, -(Q + R * np.outer(K, K)))


def test_lqr_is_stable_and_locally_optimal():
    p = TABLE1
    Q, R = np.diag([200.0, 200.0, 1.0, 1.0]), 1.0
    law = lqr_law(p, Q=np.diag(Q), R=R)
    assert closed_loop_poles(law, p).max_real_part < 0
    A, B = linearise(p)
    e0 = np.array([0.0, -np.radians(50), 0.0, 0.0])
    J0 = e0 @ _cost_matrix(A, B, law.K, Q, R) @ e0
    rng = np.random.default_rng(1)
    for _ in range(20):
        dK = rng.normal(size=4) * 1e-2 * np.abs(law.K).max()
        assert e0 @ _cost_matrix(A, B, law.K + dK, Q, R) @ e0 > J0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"Q": (1, 1, 1)}, "Q: expected 4"),
        ({"Q": (0, 0, 0, 0)}, "not all zero"),
        ({"Q": (-1, 1, 1, 1)}, "Q: expected 4"),
        ({"R": 0.0}, "R: must be finite and > 0"),
    ],
)
def test_lqr_bad_weights(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        lqr_law(**kwargs)


def test_pfl_bad_design():
    with pytest.raises(ConfigError, match="zeta: must be finite and > 0"):
        pfl_law(zeta=0.0)
    with pytest.raises(ConfigError, match="omega_n: must be finite and > 0"):
        pfl_law(omega_n=-1.0)
