"""The margins' plant-side memo (tuner.sim.margins.plants_memo, issue 23): the K-independent parts
of the frequency response, the frequency grid and the delayed loop's decomposition are
computed once per plants object, and every result is bit-identical to the implementation
before the memo (kept below as the reference)."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from plant.uncertainty import UncertaintyBox
from tuner.sim import margins as mg
from tuner.sim.sampled_loop import LoopModel, continuous_plants, discretise, nominal_scenario

K_SHIPPED = np.array([15.3285, -3.64846, 0.0244917, -0.461429])
GAINS = [K_SHIPPED, 1.1 * K_SHIPPED, np.eye(4)[2]]
LOOPS = [LoopModel(), LoopModel(delay_samples=1), LoopModel(alpha_source="tip")]
SCENARIOS = [nominal_scenario(), *UncertaintyBox.default().sample_scenarios(7, seed=3)]


def _reference_response(K, plants, w):
    """L(e^{jwT}) as tuner.sim.margins computed it before the memo (a1560b02)."""
    nx = 2 * plants.loop.n_modes + 2
    Phi = plants.F[:, :nx, :nx]
    Gamma = plants.F[:, :nx, -1] if plants.loop.delay_samples else plants.G[:, :nx]
    lam, V = np.linalg.eig(Phi)
    g = np.linalg.solve(V, Gamma[:, :, None].astype(complex))[:, :, 0]
    rm = np.einsum("sm,smi->si", plants.c_meas[:, :nx], V) * g
    rt = np.einsum("sm,smi->si", plants.c_theta[:, :nx], V) * g
    Af, Bf, Cf, Df = plants.loop.filter().state_space()
    S = plants.size
    w = np.broadcast_to(w, (S, w.shape[-1]))
    out = np.empty(w.shape, complex)
    for a0 in range(0, S, 64):
        r = np.arange(a0, min(S, a0 + 64))
        z = np.exp(1j * w[r] * plants.loop.dt)
        ym = np.zeros(z.shape, complex)
        yt = np.zeros(z.shape, complex)
        for i in range(lam.shape[1]):
            p = 1.0 / (z - lam[r, i : i + 1])
            ym += rm[r, i : i + 1] * p
            yt += rt[r, i : i + 1] * p
        a, b, c, d = Af[0, 0], Af[0, 1], Af[1, 0], Af[1, 1]
        det = (z - a) * (z - d) - b * c
        x0 = ((z - d) * Bf[0] + b * Bf[1]) / det
        x1 = (c * Bf[0] + (z - a) * Bf[1]) / det
        D = Cf[0] * x0 + Cf[1] * x1 + Df
        zd = z ** (-plants.loop.delay_samples)
        out[r] = -((K[0] + K[2] * D) * ym + (K[1] + K[3] * D) * yt) * zd
    return out


@pytest.mark.parametrize("loop", LOOPS, ids=["gauge", "delay", "tip"])
def test_memoised_response_is_bit_identical_to_the_reference(loop):
    plants = discretise(SCENARIOS, loop)
    for n in (100, 600):
        w = mg.frequency_grid(plants, n)
        for K in GAINS:  # the second and third gain rows read the memo
            ref = _reference_response(K, plants, w)
            assert np.array_equal(mg.frequency_response(K, plants, w), ref)
            # the uncached path (the grid response the golden search refines) agrees too
            assert np.array_equal(mg._chunked(mg._modal(K, plants), w), ref)


def test_memoised_margins_equal_a_fresh_computation():
    """loop_margins and the delayed loop on a plants object that has a memo equal those on
    an equal, fresh plants object (no memo) for every gain row."""
    used = discretise(SCENARIOS, LoopModel())
    mg.loop_margins(K_SHIPPED * 0.9, used)  # fills the memo
    for K in GAINS:
        fresh = discretise(SCENARIOS, LoopModel())
        a, b = mg.loop_margins(K, used), mg.loop_margins(K, fresh)
        for name in ("disk", "modulus", "gain_lower", "gain_upper", "phase_deg", "delay_s"):
            assert np.array_equal(getattr(a, name), getattr(b, name), equal_nan=True), name
        for tau in (0.5, 1.1):
            assert np.array_equal(
                mg.delayed_loop_matrices(K, used, tau), mg.delayed_loop_matrices(K, fresh, tau)
            )


def test_one_decomposition_per_plants_object(monkeypatch):
    """The continuous plants and the discrete eigen-decomposition are computed once for
    many gain rows on the same plants, and again for another plants object."""
    calls = {"continuous": 0, "eig": 0}
    real_cont, real_eig = continuous_plants, np.linalg.eig

    def counting_cont(*a, **k):
        calls["continuous"] += 1
        return real_cont(*a, **k)

    def counting_eig(*a, **k):
        calls["eig"] += 1
        return real_eig(*a, **k)

    monkeypatch.setattr(mg, "continuous_plants", counting_cont)
    monkeypatch.setattr(mg.np.linalg, "eig", counting_eig)
    plants = discretise(SCENARIOS, LoopModel())
    w = mg.frequency_grid(plants, 100)
    for K in GAINS:
        mg.frequency_response(K, plants, w)
        mg.delayed_loop_matrices(K, plants, 1.1)
        mg.delay_margin(K, plants)
    assert calls == {"continuous": 1, "eig": 2}  # eig: the discrete Phi and the continuous A
    other = discretise(SCENARIOS, LoopModel())
    mg.frequency_response(K_SHIPPED, other, w)
    assert calls["eig"] == 3


def test_memo_is_dropped_with_its_plants_and_is_read_only():
    plants = discretise(SCENARIOS[:3], LoopModel())
    w = mg.frequency_grid(plants, 100)
    mg.frequency_response(K_SHIPPED, plants, w)
    with pytest.raises(ValueError):
        w[0, 0] = 1.0  # the memo's grid cannot be changed by a caller
    key = id(plants)
    assert key in mg._MEMO
    del plants, w
    gc.collect()
    assert key not in mg._MEMO


def test_the_closed_loop_radius_of_a_gain_row_is_computed_once(monkeypatch):
    from tuner.sim.sampled_loop import spectral_radius

    plants = discretise(SCENARIOS, LoopModel())
    calls = []
    monkeypatch.setattr(
        mg, "spectral_radius", lambda K, pl: calls.append(1) or spectral_radius(K, pl)
    )
    first = mg.closed_loop_radius(K_SHIPPED, plants)
    mg.loop_margins(K_SHIPPED, plants, delay=False)  # reads the same radius
    assert mg.closed_loop_radius(list(K_SHIPPED), plants) is first
    assert len(calls) == 1
    assert np.array_equal(first, spectral_radius(K_SHIPPED, discretise(SCENARIOS, LoopModel())))
