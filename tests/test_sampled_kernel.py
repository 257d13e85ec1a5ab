"""The sampled loop's fast inner loop (tuner.sim.sampled_kernel) against the old one.

The reference is a copy of the previous ``simulate_sampled`` (stacked ``np.matmul`` per
sample, kept here), run on default-box plants with gains that saturate the clamp and with
gains that are unstable; the C kernel and the numpy fallback must give its records to 1e-12
of each record's size.
"""

from __future__ import annotations

import numpy as np
import pytest
from _shared import GOOD, STEP, TABLE1, UNSTABLE, V_MAX

from plant.uncertainty import UncertaintyBox
from tuner.control.cl_law import cl_law
from tuner.sim import sampled_kernel
from tuner.sim.native import jit_available
from tuner.sim.sampled_loop import LoopModel, discretise, simulate_sampled, spectral_radius
from tuner.sim.validation_cases import iid_unit_samples


def _old_records(
    K: np.ndarray, plants, theta_d: float, n: int, v_max: float = V_MAX
) -> dict[str, np.ndarray]:
    """The loop of simulate_sampled before issue 23 (copied), n + 1 samples."""
    S, m = plants.size, plants.n_states
    H = np.einsum("j,sjm->sm", K, plants.Ce)
    offset = K[1] * theta_d
    xi = np.zeros((S, m))
    X = np.empty((n + 1, S, m))
    V = np.empty((n + 1, S))
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(n + 1):
            X[k] = xi
            v = (H * xi).sum(axis=1) - offset
            V[k] = v
            xi = (
                np.matmul(plants.F, xi[:, :, None])[:, :, 0]
                + plants.G * np.clip(v, -v_max, v_max)[:, None]
            )
    Xs = X.transpose(1, 0, 2)
    rows = np.stack([plants.c_alpha, plants.c_theta, plants.c_meas], axis=2)
    out = np.matmul(Xs, rows)
    alpha, theta = out[:, :, 0], out[:, :, 1]
    return {
        "tip": alpha + theta,
        "alpha": alpha,
        "alpha_meas": out[:, :, 2],
        "theta": theta,
        "v_cmd": V.T,
    }


CLAMP = 0.5
"""A clamp [V] every 50 deg step of these gains reaches (GOOD peaks at 0.84 V)."""


@pytest.fixture(scope="module")
def box_scenarios():
    box = UncertaintyBox.default(TABLE1)
    return box.scenarios_at_unit(iid_unit_samples(box.dimension, 7, 3))


def _assert_same(rec, ref: dict[str, np.ndarray], tol: float = 1e-12) -> None:
    for name, want in ref.items():
        got = getattr(rec, name)
        assert got.shape == want.shape and got.flags.c_contiguous
        scale = np.max(np.abs(want), axis=1, keepdims=True)
        assert np.all(np.isfinite(scale))
        assert np.max(np.abs(got - want) / scale) < tol, name


@pytest.mark.parametrize("native", [True, False], ids=["C", "numpy"])
@pytest.mark.parametrize(
    ("loop", "gains"),
    [
        (LoopModel(), GOOD),
        (LoopModel(), UNSTABLE),
        (LoopModel(delay_samples=1, n_modes=2), GOOD),
        (LoopModel(n_modes=1, alpha_source="tip", rate_hz=500.0), GOOD),
    ],
    ids=["3-mode", "3-mode-unstable", "2-mode-delay", "1-mode-500Hz"],
)
def test_records_equal_the_old_loop(monkeypatch, box_scenarios, native, loop, gains) -> None:
    if native and not jit_available():
        pytest.skip("no C compiler: the numpy path is the one that runs")
    if not native:
        monkeypatch.setenv(sampled_kernel.NO_NATIVE_VARIABLE, "1")
    monkeypatch.setattr(sampled_kernel, "CHUNK", 3)  # several chunks, a short last one
    sampled_kernel.native_kernel.cache_clear()
    try:
        plants = discretise(box_scenarios, loop)
        K = cl_law(gains, TABLE1).K
        duration = 3.0
        rec = simulate_sampled(K, plants, theta_d=STEP, duration=duration, v_max=CLAMP)
        assert (sampled_kernel.native_kernel(plants.n_states) is not None) == native
    finally:
        sampled_kernel.native_kernel.cache_clear()
    ref = _old_records(K, plants, STEP, round(duration * loop.rate_hz), CLAMP)
    # an unstable loop held in a clamped oscillation amplifies the rounding of the other
    # summation order as it goes: 1e-10 of the record there (the issue asks 1e-9 rad)
    _assert_same(rec, ref, 1e-10 if gains is UNSTABLE else 1e-12)
    assert np.all(np.max(np.abs(rec.v_cmd), axis=1) > CLAMP)  # every plant saturates
    if gains is UNSTABLE:
        rho = spectral_radius(K, plants)
        assert np.all(rho > 1.0)


def test_blown_up_records_stay_nan_like_the_old_loop(monkeypatch, box_scenarios) -> None:
    """A loop that overflows gives the same inf/NaN record on both paths (the clamp keeps
    NaN, it does not turn it into +-v_max)."""
    plants = discretise(box_scenarios[:3], LoopModel())
    K = cl_law(UNSTABLE, TABLE1).K * 40.0
    huge = 1.7e308  # a clamp that never acts: the unstable loop grows until it overflows
    ref = _old_records(K, plants, STEP, 4000, huge)
    for off in ("0", "1"):
        monkeypatch.setenv(sampled_kernel.NO_NATIVE_VARIABLE, off)
        sampled_kernel.native_kernel.cache_clear()
        rec = simulate_sampled(K, plants, theta_d=STEP, duration=4.0, v_max=huge)
        assert np.isnan(ref["v_cmd"][:, -1]).all()
        np.testing.assert_array_equal(np.isnan(rec.v_cmd), np.isnan(ref["v_cmd"]))
        np.testing.assert_array_equal(np.isinf(rec.tip), np.isinf(ref["tip"]))
    sampled_kernel.native_kernel.cache_clear()
