"""The robustness certificates (tuner/analysis/certificate/): the design model's and, at the end,
the sampled loop's.

Independent cross-checks of the design-model certificate:

* the decay rate of a given P against closed forms (P = I, A = -a I; P from eigenvectors);
* every certificate against numpy eigenvalues of every scenario, computed here from
  ``linearise`` (a different path from the certificate's mapped Jacobians): a certified
  decay rate alpha implies Re(s) <= -alpha for every pole, and the returned P must satisfy
  the Lyapunov inequality in every scenario;
* one scenario: the best quadratic decay rate equals -max Re(s);
* gains that destabilise two vertices of the box: not certified, and the unstable
  scenarios named are exactly the ones the eigenvalues find;
* the shaped-energy Hessian against (35)-(38) written out here;
* the region of attraction: clamped-loop simulations from the certified step stay inside
  the ellipsoid (invariance) on every vertex.
"""

from __future__ import annotations

import math

import cvxpy as cp
import numpy as np
import pytest
import scipy.linalg

from plant.design_model import linearise
from plant.errors import ConfigError, SolverError
from plant.parameters import FlexibleLinkParams
from plant.uncertainty import UncertaintyBox
from tuner.analysis.certificate import (
    DESIGN_MODEL_LABEL,
    CertificateOptions,
    SampledCertificateOptions,
    certify,
    certify_sampled,
    decay_rate_of,
    design_dimensions,
    lyapunov_contraction,
    sampled_scenario_set,
    scenario_set,
    spectral_radius_of,
)
from tuner.analysis.certificate.lmi import bisect_decay_rate
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.sim.closed_loop import SimulationSpec, simulate
from tuner.sim.design_matrices import design_matrices
from tuner.sim.sampled_loop import LoopModel, discretise, spectral_radius
from tuner.sim.sampled_loop import closed_loop_matrices as sampled_closed_loop

BOX3 = UncertaintyBox.from_spec(
    {"B_eq": {"min": 0.002, "max": 0.015}, "K_t": {"rel": 0.1, "tie": ["K_m"]}, "R_m": {"rel": 0.1}}
)
GOOD = CLGains(epsilon=2.16248, c0=2.8296)  # a robust eps,c0 tune
BAD = CLGains(epsilon=2.0, c0=0.05)  # too little damping injection: two vertices unstable
OPTS = CertificateOptions(samples=4, validation_samples=50)


def _eigs(K: np.ndarray, params: list[FlexibleLinkParams]) -> np.ndarray:
    out = []
    for p in params:
        A, B = linearise(p)
        out.append(np.linalg.eigvals(A + B @ K[None, :]))
    return np.array(out)


@pytest.fixture(scope="module")
def good():
    K = cl_law(GOOD).K
    return K, certify(K, GOOD, BOX3, options=OPTS)


@pytest.fixture(scope="module")
def bad():
    K = cl_law(BAD).K
    return K, certify(K, BAD, BOX3, options=OPTS)


# --------------------------------------------------------------------------- decay rate
def test_decay_rate_closed_forms():
    A = np.array([-2.5 * np.eye(4), -0.1 * np.eye(4)])
    np.testing.assert_allclose(decay_rate_of(np.eye(4), A), [2.5, 0.1], rtol=1e-12)
    # a lightly damped oscillator with P from its eigenvectors: rate = -Re(s) exactly
    Acl = np.array([[0.0, 1.0], [-100.0, -0.4]])
    _, V = np.linalg.eig(Acl)
    Vi = np.linalg.inv(V)
    P = np.real(Vi.conj().T @ Vi)
    Abig = np.zeros((1, 4, 4))
    Abig[0, :2, :2] = Acl
    Abig[0, 2:, 2:] = -np.eye(2)
    Pbig = np.eye(4)
    Pbig[:2, :2] = P
    assert decay_rate_of(Pbig, Abig)[0] == pytest.approx(0.2, rel=1e-9)


def test_decay_rate_needs_positive_definite_P():
    with pytest.raises(np.linalg.LinAlgError):
        decay_rate_of(-np.eye(4), np.array([-np.eye(4)]))


# --------------------------------------------------------------------------- certified
def test_certified_gains_agree_with_eigenvalues(good):
    K, cert = good
    assert cert.certified, cert.message
    assert cert.n_scenarios == 8 + 4 and cert.n_vertices == 8
    P_rows, _ = scenario_set(BOX3, vertices=True, samples=4, seed=OPTS.seed)
    params = [FlexibleLinkParams.from_vector(r) for r in P_rows]
    ev = _eigs(K, params)
    max_re = ev.real.max(axis=1)
    np.testing.assert_allclose(cert.max_real_part, max_re, rtol=1e-9, atol=1e-9)
    # a quadratic certificate cannot beat the slowest pole ...
    assert 0 < cert.decay_rate <= -max_re.max() * (1 + 1e-9)
    assert cert.eigen_bound == pytest.approx(-max_re.max(), rel=1e-9)
    # ... and the P it returns satisfies the inequality in every scenario (numpy here)
    P = cert.P
    assert np.all(np.linalg.eigvalsh(P) > 0)
    for p in params:
        A, B = linearise(p)
        Acl = A + B @ K[None, :]
        M = Acl.T @ P + P @ Acl + 2 * cert.decay_rate * P
        L = np.linalg.cholesky(P)
        Li = np.linalg.inv(L)
        assert np.linalg.eigvalsh(Li @ M @ Li.T).max() <= 1e-7
    doc = cert.document()
    assert "convex hull" in doc["what_is_certified"]
    assert doc["energy_hessian_eq45"]["positive_definite_everywhere"]


def test_single_scenario_rate_equals_eigenvalue_bound():
    nominal_only = UncertaintyBox.from_spec({"R_m": {"min": 2.6, "max": 2.6 * (1 + 1e-9)}})
    K = cl_law(GOOD).K
    cert = certify(
        K,
        GOOD,
        nominal_only,
        options=CertificateOptions(samples=0, validation_samples=0, rate_rtol=1e-4),
    )
    assert cert.certified
    assert cert.decay_rate == pytest.approx(cert.eigen_bound, rel=2e-3)
    assert cert.nominal["decay_rate_per_s"] == pytest.approx(cert.eigen_bound, rel=2e-3)


def test_fresh_samples_checked_against_P(good):
    _, cert = good
    v = cert.validation
    assert v["samples"] == 50 and v["unstable"] == 0 and v["not_covered"] == 0
    assert v["not_covered_bound"] == pytest.approx(1 - 0.01 ** (1 / 50))


# --------------------------------------------------------------------------- not certified
def test_destabilising_gains_are_not_certified(bad):
    K, cert = bad
    assert not cert.certified
    assert cert.decay_rate == 0.0 and cert.P is None
    P_rows, tags = scenario_set(BOX3, vertices=True, samples=4, seed=OPTS.seed)
    max_re = _eigs(K, [FlexibleLinkParams.from_vector(r) for r in P_rows]).real.max(axis=1)
    expected = [t for t, re in zip(tags, max_re, strict=True) if re >= 0]
    assert len(expected) == 2  # the two vertices with the least plant damping
    assert cert.unstable == expected
    assert "unstable by eigenvalues" in cert.message
    assert cert.lmi_log[0]["status"].startswith("infeasible")
    assert cert.roa.amplitude_deg == 0.0 and not cert.roa.covers_step
    # but the nominal plant alone is stable, and certified as such
    assert cert.nominal["decay_rate_per_s"] > 0


@pytest.mark.slow
def test_stable_but_not_quadratically_stable_is_reported_honestly():
    """The paper's gains: every scenario stable, yet no common quadratic Lyapunov function
    over the default box's corners (lightly damped modes at different frequencies)."""
    K = cl_law(CLGains()).K
    box = UncertaintyBox.default()
    cert = certify(K, CLGains(), box, options=CertificateOptions(samples=0, validation_samples=0))
    assert not cert.certified
    assert cert.unstable == [] and cert.eigen_bound > 0
    assert "no common quadratic Lyapunov function" in cert.message


# --------------------------------------------------------------------------- eq. (45)
def test_energy_hessian_against_the_formulas(good):
    _, cert = good
    P_rows, _ = scenario_set(BOX3, vertices=True, samples=4, seed=OPTS.seed)
    g = GOOD
    M_hat = np.linalg.inv(np.array([[g.a1, g.a2], [g.a2, g.a3]]))  # (35)
    r = (g.a2 + g.a3) / (g.a1 + g.a2)
    for row, hmin in zip(P_rows, cert.hessian_min_eig, strict=True):
        p = FlexibleLinkParams.from_vector(row)
        k_alpha = p.K_st / ((g.a1 + g.a2) * p.J_link)  # (37)
        U = np.array([[k_alpha + g.epsilon * r**2, -g.epsilon * r], [-g.epsilon * r, g.epsilon]])
        H = np.zeros((4, 4))
        H[:2, :2], H[2:, 2:] = U, M_hat
        assert hmin == pytest.approx(np.linalg.eigvalsh(H)[0], rel=1e-9)
    assert np.all(cert.hessian_min_eig > 0)


# --------------------------------------------------------------------------- ROA
def test_region_of_attraction_is_invariant_in_simulation(good):
    K, cert = good
    roa = cert.roa
    assert roa.status == "certified" and roa.amplitude_deg > 0
    assert roa.covers_step == (roa.amplitude_deg >= 50.0)
    # |H e| <= V_max on the ellipsoid: H P^{-1} H^T <= V_max^2
    assert roa.H @ np.linalg.inv(roa.P) @ roa.H <= 4.2**2 * (1 + 1e-9)
    amp = math.radians(roa.amplitude_deg) * 0.999
    spec = SimulationSpec(theta_d=amp, duration=4.0)
    from tuner.control.linear_law import LinearLaw

    law = LinearLaw(name="k", K=K)
    for p in BOX3.vertices():
        r = simulate(law, p, spec)
        e = r.x - np.array([0.0, amp, 0.0, 0.0])
        V = np.einsum("ti,ij,tj->t", e, roa.P, e)
        assert V[0] <= 1.0
        assert V.max() <= 1.0 + 1e-6  # never leaves the ellipsoid
        assert V[-1] < V[0]  # and converges


@pytest.mark.slow
def test_saturated_region_is_invariant_in_simulation():
    """Large gains (the clamp is active from the certified step on): the ellipsoid of the
    Hu-Lin construction still contains every clamped trajectory that starts in it."""
    g = CLGains(epsilon=20.0, c0=3.0)
    K = cl_law(g).K
    cert = certify(K, g, BOX3, options=CertificateOptions(samples=0, validation_samples=0))
    assert cert.certified and cert.roa.status == "certified"
    roa = cert.roa
    amp = math.radians(roa.amplitude_deg) * 0.999
    assert abs(K[1]) * amp > 4.2  # the first command saturates: beyond the linear region
    from tuner.control.linear_law import LinearLaw

    for p in BOX3.vertices():
        r = simulate(LinearLaw(name="k", K=K), p, SimulationSpec(theta_d=amp, duration=3.0))
        assert r.metrics().saturated_fraction > 0
        e = r.x - np.array([0.0, amp, 0.0, 0.0])
        V = np.einsum("ti,ij,tj->t", e, roa.P, e)
        assert V.max() <= 1.0 + 1e-6
        assert V[-1] < 0.5 * V[0]


# --------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"solver": "MOSEK"}, r"certificate.solver: expected one of CLARABEL, SCS, got 'MOSEK'"),
        ({"samples": -1}, r"certificate.samples: expected a whole number >= 0, got -1"),
        ({"vertices": False, "samples": 0}, r"certificate: no scenarios"),
        ({"roa_decay": 0.0}, r"certificate.roa_decay: must be finite and > 0, got 0.0"),
        ({"confidence": 1.0}, r"certificate.confidence: must be finite and in \(0, 1\)"),
        ({"validation_samples": -2}, r"certificate.validation_samples: expected a whole number"),
        ({"rate_rtol": 0}, r"certificate.rate_rtol: must be finite and in \(0, 1\), got 0"),
    ],
)
def test_option_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        CertificateOptions(**kwargs)


def test_bad_K_and_voltage():
    with pytest.raises(ConfigError, match=r"K: expected shape \(4,\), got \(3,\)"):
        certify(np.ones(3), GOOD, BOX3, options=OPTS)
    with pytest.raises(ConfigError, match=r"voltage_limit_V: must be finite and > 0"):
        certify(cl_law(GOOD).K, GOOD, BOX3, v_max=0.0, options=OPTS)


def test_solver_failure_is_reported_never_certified(monkeypatch):
    def broken(self, *args, **kwargs):
        raise cp.error.SolverError("Solver 'CLARABEL' failed. Try another solver.")

    monkeypatch.setattr(cp.Problem, "solve", broken)
    with pytest.raises(
        SolverError,
        match=r"certify: cvxpy/CLARABEL failed on the Lyapunov LMIs \(status: solver_error",
    ):
        certify(cl_law(GOOD).K, GOOD, BOX3, options=OPTS)


def test_unverifiable_solver_answer_is_not_a_certificate(monkeypatch):
    """A solver that says 'optimal' with a useless P: the a-posteriori check refuses it."""

    def liar(self, *args, **kwargs):
        for v in self.variables():
            v.value = (
                np.eye(v.shape[0])
                if len(v.shape) == 2 and v.shape[0] == v.shape[1]
                else np.zeros(v.shape)
            )
        self._status = cp.OPTIMAL
        return 0.0

    monkeypatch.setattr(cp.Problem, "solve", liar)
    monkeypatch.setattr(cp.Problem, "status", property(lambda self: cp.OPTIMAL))
    K = cl_law(BAD).K  # unstable vertices: P = I cannot be a Lyapunov function
    cert = certify(K, BAD, BOX3, options=OPTS)
    assert not cert.certified and cert.P is None


# =========================================================================== sampled loop
# Independent cross-checks of the sampled-loop certificate: the contraction of a given P
# against closed forms and against the generalised eigenvalues of (A^T P A, P) (scipy); the
# eigenvalues of every scenario from tuner.sim.sampled_loop.spectral_radius (a different path
# from the certificate's); the returned P against the Lyapunov inequality in the raw loop
# coordinates; the unstable scenarios named against the eigenvalues.
STABLE = CLGains(a1=100.0, a2=-65.0, a3=65.0, epsilon=3.6, c0=2.4)
"""Stable on the sampled 3-mode loop, both readings, at all 2048 vertices of the default box,
256 Sobol and 2000 iid samples (max spectral radius 0.99847: decay >= 1.53 1/s)."""
UNSTABLE = CLGains(a1=108.0, a2=-82.24441757, a3=158.2637876, epsilon=0.22473565, c0=3.33722938)
"""K = [14.04, -1.466, 1.510, 0.0565]: unstable on the sampled 3-mode loop (gauge: 2234 of
the 2304 default scenarios)."""
NO_FREQ_BOX = UncertaintyBox.from_spec(
    {
        "B_eq": {"min": 0.002, "max": 0.015},
        "R_m": {"rel": 0.1},
        "modal_damping": {"min": 0.005, "max": 0.02},
        "gauge_gain": {"rel": 0.05},
    }
)
"""A box whose dimensions do not move the link's mode frequencies: quadratically stable."""
SOPTS = SampledCertificateOptions(samples=4, validation_samples=40, rate_rtol=0.05)


def _generalised_contraction(P: np.ndarray, A: np.ndarray) -> np.ndarray:
    """sqrt of the largest generalised eigenvalue of (A^T P A, P), per A (scipy)."""
    return np.sqrt([scipy.linalg.eigh(a.T @ P @ a, P, eigvals_only=True)[-1] for a in A])


def test_contraction_closed_forms_and_generalised_eigenvalues():
    c, s = math.cos(0.3), math.sin(0.3)
    R = np.array([[[c, -s], [s, c]]])
    np.testing.assert_allclose(lyapunov_contraction(np.eye(2), 0.9 * R), [0.9], rtol=1e-12)
    # a diagonal A and a diagonal P: the largest |a_ii|
    A = np.array([np.diag([0.5, -0.3]), np.diag([0.2, 0.7])])
    np.testing.assert_allclose(lyapunov_contraction(np.diag([1.0, 4.0]), A), [0.5, 0.7])
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 5, 5)) * 0.3
    M = rng.normal(size=(5, 5))
    P = M @ M.T + 5 * np.eye(5)
    r = lyapunov_contraction(P, A)
    np.testing.assert_allclose(r, _generalised_contraction(P, A), rtol=1e-10)
    assert np.all(r >= spectral_radius_of(A) * (1 - 1e-12))
    with pytest.raises(np.linalg.LinAlgError):
        lyapunov_contraction(-np.eye(5), A)


def test_sampled_scenario_set_covers_every_dimension():
    scen, tags = sampled_scenario_set(NO_FREQ_BOX, vertices=True, samples=3, seed=1)
    assert len(scen) == 16 + 3 and tags[0] == "vertex 0000" and tags[-1] == "sample 2"
    damping = {s.modal_damping for s in scen[:16]}
    gains = {s.gauge_gain for s in scen[:16]}
    assert damping == {0.005, 0.02}
    assert sorted(gains) == pytest.approx([0.95, 1.05])
    assert len(UncertaintyBox.default().vertex_scenarios()) == 2048


@pytest.fixture(scope="module")
def sampled_good():
    K = cl_law(STABLE).K
    return K, certify_sampled(K, NO_FREQ_BOX, options=SOPTS)


@pytest.mark.slow
def test_sampled_certificate_agrees_with_eigenvalues(sampled_good):
    K, cert = sampled_good
    assert cert.certified, cert.verdict
    assert cert.verdict.startswith(
        "CERTIFIED on the sampled 3-mode loop, 1 kHz ZOH, 50 Hz derivative filters, alpha "
        "from the strain gauge and alpha from the tip angle: decay >= "
    )
    assert "16 box vertices (all 4 dimensions, modal_damping and gauge_gain included)" in (
        cert.verdict
    )
    scen, _ = sampled_scenario_set(NO_FREQ_BOX, vertices=True, samples=4, seed=SOPTS.seed)
    assert [r.loop.alpha_source for r in cert.readings] == ["gauge", "tip"]
    for r in cert.readings:
        plants = discretise(scen, LoopModel(alpha_source=r.loop.alpha_source))
        rho = spectral_radius(K, plants)
        np.testing.assert_allclose(r.eigen_radius, rho, rtol=1e-10)
        eig_decay = -math.log(rho.max()) * 1000.0
        assert r.eigen_decay == pytest.approx(eig_decay, rel=1e-9)
        # a quadratic certificate cannot beat the slowest eigenvalue, and bisects close to it
        assert 0 < r.decay_rate <= eig_decay * (1 + 1e-9)
        assert r.decay_rate >= 0.9 * eig_decay
        # the returned P, in the raw loop state, satisfies A^T P A <= rho^2 P everywhere
        contraction = _generalised_contraction(r.P, sampled_closed_loop(K, plants))
        assert contraction.max() <= math.exp(-r.decay_rate / 1000.0) * (1 + 1e-7)
        assert r.validation["samples"] == 40 and r.validation["not_covered"] == 0
        assert r.validation["unstable"] == 0
    assert cert.decay_rate == min(r.decay_rate for r in cert.readings)
    doc = cert.document()
    assert doc["model"] == "sampled" and set(doc["readings"]) == {"gauge", "tip"}
    assert "convex hull" in doc["what_is_certified"]
    assert cert.markdown().startswith("**CERTIFIED on the sampled 3-mode loop")


@pytest.mark.slow
def test_sampled_unstable_gains_are_named_by_eigenvalues():
    K = cl_law(UNSTABLE).K
    np.testing.assert_allclose(K, [14.04, -1.466, 1.510, 0.0565], rtol=1e-8)
    box = UncertaintyBox.default()
    opts = SampledCertificateOptions(samples=8, validation_samples=0)
    cert = certify_sampled(K, box, options=opts)
    assert not cert.certified
    assert cert.verdict.startswith(
        "NOT CERTIFIED on the sampled 3-mode loop, 1 kHz ZOH, 50 Hz derivative filters"
    )
    scen, tags = sampled_scenario_set(box, vertices=True, samples=8, seed=opts.seed)
    for r in cert.readings:
        rho = spectral_radius(K, discretise(scen, LoopModel(alpha_source=r.loop.alpha_source)))
        assert r.status == "unstable" and r.lmi_log == []  # no SDP: none can exist
        assert r.unstable == [t for t, x in zip(tags, rho, strict=True) if x >= 1.0]
        assert r.P is None and r.decay_rate == 0.0
        assert f"unstable at {len(r.unstable)} of {len(tags)} checked scenarios" in r.message
    assert len(cert.readings[0].unstable) > 1900  # gauge: 1986 of 2056


@pytest.mark.slow
def test_sampled_stable_but_not_quadratically_stable_default_box():
    """Every one of the 2048 vertices (and the samples) is stable, yet no common quadratic
    Lyapunov function exists: lightly damped modes at frequencies that move with K_st."""
    K = cl_law(STABLE).K
    box = UncertaintyBox.default()
    cert = certify_sampled(
        K, box, options=SampledCertificateOptions(samples=16, validation_samples=0)
    )
    assert not cert.certified
    scen, tags = sampled_scenario_set(box, vertices=True, samples=16, seed=7)
    assert len(tags) == 2048 + 16
    for r in cert.readings:
        rho = spectral_radius(K, discretise(scen, LoopModel(alpha_source=r.loop.alpha_source)))
        assert rho.max() < 1.0 and r.unstable == []
        assert r.status == "no_common_lyapunov"
        assert set(r.working_set) <= set(tags)
        # the pair test stops it: a pair of the slowest scenarios admits none
        assert any(e["status"].startswith("infeasible") for e in r.lmi_log)
        assert r.diagnosis["pair_test"]["failed"] and len(r.working_set) == 2
    assert "stable at every checked point" in cert.verdict
    assert "but no common quadratic Lyapunov function can exist" in cert.verdict
    assert "critical mode: link mode" in cert.verdict
    assert "2048 box vertices (all 11 dimensions" in cert.verdict


def test_single_oscillator_frequency_spread_needs_damping():
    """The physics behind the default box's verdict, independently of the loop: a +-24 %
    frequency spread of a 1.25 %-damped oscillator has no common quadratic Lyapunov
    function (continuous time, cvxpy), 20 % damping has."""
    out = {}
    for zeta in (0.0125, 0.2):
        As = [np.array([[0.0, 1.0], [-(w**2), -2 * zeta * w]]) for w in (1.0, 1.24)]
        P = cp.Variable((2, 2), symmetric=True)
        cons = [P >> np.eye(2)] + [A.T @ P + P @ A << -1e-6 * np.eye(2) for A in As]
        prob = cp.Problem(cp.Minimize(0), cons)
        prob.solve(solver="CLARABEL")
        out[zeta] = prob.status
    assert out == {0.0125: cp.INFEASIBLE, 0.2: cp.OPTIMAL}


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"readings": ("gauge", "camera")}, r"certificate.readings: expected distinct entries"),
        ({"readings": "gauge"}, r"certificate.readings: expected a list of gauge, tip"),
        ({"readings": ()}, r"certificate.readings: expected distinct entries"),
        ({"working_set": 0}, r"certificate.working_set: expected a whole number >= 1, got 0"),
        ({"cuts_per_round": 1.5}, r"certificate.cuts_per_round: expected a whole number >= 1"),
        ({"max_rounds": 0}, r"certificate.max_rounds: expected a whole number >= 1"),
        ({"samples": -1}, r"certificate.samples: expected a whole number >= 0, got -1"),
        ({"vertices": False, "samples": 0}, r"certificate: no scenarios"),
        ({"vertices": 1}, r"certificate.vertices: expected true or false, got 1"),
        ({"solver": "MOSEK"}, r"certificate.solver: expected one of CLARABEL, SCS"),
        ({"rate_rtol": 1.0}, r"certificate.rate_rtol: must be finite and in \(0, 1\)"),
        ({"confidence": 0.0}, r"certificate.confidence: must be finite and in \(0, 1\)"),
        ({"validation_seed": -3}, r"certificate.validation_seed: expected a whole number >= 0"),
    ],
)
def test_sampled_option_errors(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        SampledCertificateOptions(**kwargs)


def test_sampled_argument_errors():
    K = cl_law(STABLE).K
    with pytest.raises(ConfigError, match=r"K: every entry must be finite"):
        certify_sampled(np.array([1.0, np.nan, 0.0, 0.0]), NO_FREQ_BOX, options=SOPTS)
    with pytest.raises(ConfigError, match=r"loop: expected a LoopModel, got dict"):
        certify_sampled(K, NO_FREQ_BOX, loop={}, options=SOPTS)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"options: expected SampledCertificateOptions"):
        certify_sampled(K, NO_FREQ_BOX, options=OPTS)  # type: ignore[arg-type]


@pytest.mark.slow
def test_sampled_solver_failure_is_reported_never_certified(monkeypatch):
    def broken(self, *args, **kwargs):
        raise cp.error.SolverError("Solver 'CLARABEL' failed. Try another solver.")

    monkeypatch.setattr(cp.Problem, "solve", broken)
    with pytest.raises(
        SolverError,
        match=r"certify: cvxpy/CLARABEL failed on the Lyapunov LMIs of the sampled 3-mode "
        r"loop.*\(status: solver_error",
    ):
        certify_sampled(cl_law(STABLE).K, NO_FREQ_BOX, options=SOPTS)


def test_sampled_unverifiable_solver_answer_is_not_a_certificate(monkeypatch):
    """A solver that says 'optimal' with P = I on a set without a common quadratic Lyapunov
    function: the exact check on every scenario refuses it."""

    def liar(self, *args, **kwargs):
        for v in self.variables():
            v.value = np.eye(v.shape[0])
        self._status = cp.OPTIMAL
        return 0.0

    monkeypatch.setattr(cp.Problem, "solve", liar)
    monkeypatch.setattr(cp.Problem, "status", property(lambda self: cp.OPTIMAL))
    box = UncertaintyBox.from_spec({"K_st": {"min": 1.30, "max": 1.992}})
    cert = certify_sampled(
        cl_law(STABLE).K,
        box,
        options=SampledCertificateOptions(samples=8, validation_samples=0, max_rounds=2),
    )
    assert not cert.certified
    for r in cert.readings:
        assert r.P is None and r.status == "not_found" and r.decay_rate == 0.0


@pytest.mark.slow
def test_sampled_inconsistent_check_raises(monkeypatch):
    """A verified contraction below a spectral radius is impossible: it is reported as a
    solver error instead of a certificate."""
    import tuner.analysis.certificate.sampled as sampled

    monkeypatch.setattr(sampled, "lyapunov_contraction", lambda P, A: np.zeros(A.shape[0]))
    with pytest.raises(SolverError, match=r"is below its spectral radius"):
        certify_sampled(cl_law(STABLE).K, NO_FREQ_BOX, options=SOPTS)


def test_design_vertices_skip_the_loop_quantities():
    box = UncertaintyBox.default()
    P_rows, tags = scenario_set(box, vertices=True, samples=2)
    assert len(tags) == 2**9 + 2 and tags[0] == "vertex 000000000"
    assert len({tuple(r) for r in P_rows[:512]}) == 512  # no repeated plant
    assert design_dimensions(box) == list(range(9))


def test_design_verdict_names_the_model(good):
    _, cert = good
    assert cert.verdict.startswith(f"CERTIFIED on the {DESIGN_MODEL_LABEL}: ")
    assert cert.document()["model"] == DESIGN_MODEL_LABEL
    assert cert.markdown().startswith("**CERTIFIED on the design model (continuous")


# =========================================================================== the package
class _Edge:
    """A decay problem feasible up to the rate ``edge``; a feasible target verifies at
    ``verify`` times itself (a solver that lands a little inside its target)."""

    def __init__(self, edge: float, verify: float) -> None:
        self.edge, self.verify, self.best_decay, self.targets = edge, verify, 0.0, []

    def attempt(self, target: float) -> tuple[bool, str]:
        self.targets.append(target)
        if target > self.edge:
            return False, "infeasible"
        self.best_decay = max(self.best_decay, self.verify * target)
        return True, "feasible"


@pytest.mark.parametrize("trust_target", [True, False])
@pytest.mark.parametrize("verify", [1.0, 0.99])
def test_the_one_bisection_closes_on_the_feasibility_edge(trust_target, verify):
    """Both certificates' bisection (lmi.bisect_decay_rate, used by certify with the solver's
    verdict steering and by certify_sampled with verified rates only): the best verified
    rate ends within the bracket's tolerance below the edge, never above it, and every
    target stays inside (0, hi]."""
    edge, hi, rtol = 0.37, 1.0, 1e-3
    problem = _Edge(edge, verify)
    first = bisect_decay_rate(
        problem, 1e-3, hi, rtol=rtol, steps=60, trust_target=trust_target,
        progress=lambda _: None, desc="test", unit=" 1/s",
    )  # fmt: skip
    assert first == "feasible"
    assert verify * edge * (1 - 3 * rtol) <= problem.best_decay <= edge
    assert all(0 < t <= hi for t in problem.targets)
    # infeasible already at the first target: nothing to bisect, one SDP
    none = _Edge(1e-4, verify)
    out = bisect_decay_rate(
        none, 1e-3, hi, rtol=rtol, steps=60, trust_target=trust_target,
        progress=lambda _: None, desc="test", unit=" 1/s",
    )  # fmt: skip
    assert out == "infeasible" and none.targets == [1e-3] and none.best_decay == 0.0


def test_design_matrices_are_the_linearised_design_model():
    """tuner.sim.design_matrices (no gain argument: the closed loop is A + B K, formed by the
    caller) against plant.design_model.linearise row by row."""
    P_rows, _ = scenario_set(BOX3, vertices=True, samples=3)
    A, B = design_matrices(P_rows)
    assert A.shape == (P_rows.shape[0], 4, 4) and B.shape == (P_rows.shape[0], 4, 1)
    for i, row in enumerate(P_rows):
        A_i, B_i = linearise(FlexibleLinkParams.from_vector(row))
        np.testing.assert_allclose(A[i], A_i, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(B[i], np.reshape(B_i, (4, 1)), rtol=1e-12, atol=1e-12)


def test_the_verdicts_and_options_load_no_solver():
    """Importing the package, its options, scenario sets and report (the verdict types) does
    not import cvxpy; only the certificates that solve do."""
    import subprocess
    import sys

    probe = (
        "import sys; import tuner.analysis.certificate as c; "
        "import tuner.analysis.certificate.report, tuner.analysis.certificate.scenarios; "
        "c.Certificate, c.SampledCertificateOptions, c.MODELS, c.certified_step_text; "
        "print('cvxpy' in sys.modules); c.certify_sampled; print('cvxpy' in sys.modules)"
    )
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert proc.stdout.split() == ["False", "True"]
