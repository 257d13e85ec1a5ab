"""Robust-stability certificates of fixed gains over the uncertainty box (LMIs with cvxpy).

Two models, named in every verdict:

- **the sampled N-mode loop** (:func:`certify_sampled`, the default of ``cltune certify``):
  the loop that runs on the rig, :mod:`tuner.sim.sampled_loop` (exact ZOH, derivative filters,
  alpha from the strain gauge *and*, separately, from the tip angle). See "The sampled
  loop" below.
- **the design model** (:func:`certify`, ``cltune certify --model design``): the
  continuous one-mode model of eqs. (28)-(33) the paper designs on. It says nothing about
  the higher link modes or the sampling (docs/results.md, "spillover caveat").

The sampled loop
----------------
The scenario set S is the box's 2^d vertices (:meth:`UncertaintyBox.vertex_scenarios`: every
dimension, including the modal damping and the gauge gain) plus ``samples`` scrambled-Sobol
scenarios. For each alpha reading and each p in S the unsaturated loop is
xi_(k+1) = A_cl(p) xi_k with A_cl = F + G K^T Ce
(:func:`tuner.sim.sampled_loop.closed_loop_matrices`).

1. **Eigenvalues first.** rho_i = spectral radius of A_cl(p_i); any rho_i >= 1 is an
   unstable scenario, and then no Lyapunov function exists (no SDP is solved).
2. **Common quadratic Lyapunov function with contraction rho** (discrete time):
   P > 0 with A_i^T P A_i <= rho^2 P for every p_i in S, i.e. V = xi^T P xi shrinks by at
   least rho^2 per sample, |xi_k| <= sqrt(cond P) rho^k |xi_0|; reported as the decay rate
   sigma = -ln(rho) rate_hz [1/s]. The inequality is equivalent to the Schur-complement LMI
   [[rho^2 P, A^T P], [P A, P]] >= 0, affine in A, so it holds on the convex hull of the
   A_cl(p_i) (and for arbitrary switching among them); A_cl is not affine in the
   parameters, so the box itself is covered only a posteriori (``validation_samples`` fresh
   iid scenarios checked against P, with a Clopper-Pearson bound). The best rho is found by
   bisection on sigma in (0, sigma_eig], sigma_eig = -ln(max_i rho_i) rate_hz (no quadratic
   certificate can beat the slowest eigenvalue).
3. **Cutting planes, exact checks.** 2048 LMIs of size 12 in one cvxpy problem take minutes
   per solve (measured: ~20-35 s for 320), so each solve sees a *working set*: the
   ``working_set`` scenarios of largest rho_i, then, round after round, the ``cuts_per_round``
   worst violators of the last P among all of S. A P is accepted only after the exact check
   on every scenario of S: rho_P,i = ||L^T A_i L^-T||_2 (P = L L^T, numpy SVD), the
   contraction of V along A_i; its decay is -ln(max_i rho_P,i) rate_hz, and it must not beat
   the eigenvalues (rho_P,i >= rho_i, else :class:`SolverError`). An SDP that is infeasible on
   a working set is infeasible on S (a subset of the constraints), so "no common quadratic
   Lyapunov function" is then a statement about S.
4. **Numerics.** The LMIs are written in the real modal coordinates of the nominal
   scenario's closed loop (P = I is then the nominal plant's own Lyapunov function, and
   lightly damped modes are O(1)); in the raw state a single scenario's Lyapunov matrix has
   a condition number ~1e10.

Physics of the outcome: lightly damped link modes (0.5-2 %) whose frequencies move with
K_st, m_link, L_link have no common quadratic Lyapunov function (already a single 1.25 %
damped oscillator whose frequency varies by a factor 1.24, the K_st range of the default
box, has none; with 20 % damping it has one: tests/test_certificate.py), so over the
default box the verdict for stable gains is "stable at every checked point but no common
quadratic Lyapunov function", exit 3. A box whose dimensions do not move the mode
frequencies (motor, friction, modal damping, gauge gain) can be certified.

The design model
----------------
The scenario set S is the box's 2^d vertices (of its design-model dimensions; the loop
quantities modal damping and gauge gain do not enter eqs. 28-33) plus ``samples``
scrambled-Sobol points (and nothing else). For each p in S the unsaturated error dynamics
are e' = A_cl(p) e with A_cl(p) = A(p) + B(p) K, K the gains file's row (designed on the
nominal plant).

1. **Common quadratic Lyapunov function with decay rate alpha.** P > 0 with
   A_cl(p)^T P + P A_cl(p) <= -2 alpha P for every p in S. The inequality is affine in
   A_cl, so it then holds for every matrix in the convex hull co{A_cl(p) : p in S}:
   |e(t)| <= sqrt(cond P) exp(-alpha t) |e(0)| for any (even time-varying) mixture of
   those matrices. A_cl is *not* affine in the parameters (1/J, K_st/J, ... enter), so the
   box itself is not covered by this argument; a posteriori, ``validation_samples`` fresh
   iid plants of the box are checked against the same P, and the Clopper-Pearson bound on
   the share of plants it does not cover is reported.
   The best alpha is found by bisection on the generalised-eigenvalue problem (a DPP
   parameter, so cvxpy compiles the LMIs once).
2. **Eq. (45), the CL-specific check.** The shaped energy E_hat = T_hat + U_hat is
   quadratic in e; its Hessian (39) must be positive definite in every scenario (E_hat is
   the closed loop's Lyapunov candidate of the method). Its smallest eigenvalue is reported.
3. **Region of attraction with the clamp** (Hu & Lin's invariant ellipsoid for a saturated
   linear loop). E(P, 1) = {e : e^T P e <= 1} is contractively invariant for
   e' = A e + B sat(K e) if some row H has |H e| <= V_max on E(P, 1) and both
   A + B K and A + B H satisfy the Lyapunov inequality (then sat(K e) lies in the convex
   hull of K e and H e on E). With Q = P^{-1}, Y = H Q, robustly over S:
   He(A Q + B K Q) <= -2 beta Q, He(A Q + B Y) <= -2 beta Q, [[V_max^2, Y], [Y^T, Q]] >= 0,
   and e0 = theta_d [0, -1, 0, 0] must lie in E: [[eta, d^T], [d, Q]] >= 0 with
   theta_d^2 = 1 / eta maximised. The result is reported as the largest step amplitude
   [deg] from rest whose initial error state lies in the certified ellipsoid.

Numerics
--------
States are scaled (velocities divided by a frequency w, the median closed-loop pole
magnitude, and time multiplied by w) so the LMIs are O(1) even with poles from 0.1 to
150 rad/s. No solver status is taken on trust: every P (and H) the solver returns is
checked afterwards with numpy eigenvalues, and only the checked decay rate / ellipsoid is
reported. A solver failure is reported with cvxpy's status; it never yields a certificate.
"""

from __future__ import annotations

import itertools
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import cvxpy as cp
import numpy as np
import scipy.linalg

from plant.design_model import design_jacobians
from plant.errors import ConfigError, SolverError
from plant.parameters import ACTUATOR_LIMIT_V, FlexibleLinkParams
from plant.resources import require_memory
from plant.uncertainty import LOOP_PARAM_NAMES, Scenario, UncertaintyBox
from plant.validation import choice, finite_array, positive, probability, whole
from tuner.analysis import defaults
from tuner.analysis.certificate_diagnosis import CriticalMode, PairTest, critical_mode, pair_test
from tuner.analysis.montecarlo import (
    DEFAULT_CONFIDENCE,
    box_matrix,
    iid_unit_samples,
    violation_bound,
)
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_energy_function
from tuner.plots.certificate import plot_sampled_poles
from tuner.progress import counting
from tuner.sim.closed_loop import DESIGN_MODEL_LABEL
from tuner.sim.sampled_loop import (
    ALPHA_SOURCES,
    LoopModel,
    continuous_plants,
    discretise,
    nominal_scenario,
)
from tuner.sim.sampled_loop import closed_loop_matrices as sampled_closed_loop_matrices

__all__ = [
    "CERTIFY_BYTES_PER_SCENARIO",
    "DEFAULT_SAMPLES",
    "DEFAULT_SEED",
    "DEFAULT_VALIDATION_SAMPLES",
    "DEFAULT_VALIDATION_SEED",
    "DESIGN_MODEL_LABEL",
    "MODELS",
    "SOLVERS",
    "STEP_SHOWN_MAX_DEG",
    "Certificate",
    "CertificateOptions",
    "ReadingCertificate",
    "RegionOfAttraction",
    "SampledCertificate",
    "SampledCertificateOptions",
    "certified_step_text",
    "certify",
    "certify_sampled",
    "closed_loop_matrices",
    "decay_rate_of",
    "design_dimensions",
    "joint_label",
    "lyapunov_contraction",
    "sampled_scenario_set",
    "scenario_set",
    "spectral_radius_of",
    "write_sampled_certificate",
]

MODELS = defaults.CERTIFY_MODELS
SOLVERS = defaults.SDP_SOLVERS
DEFAULT_SAMPLES = defaults.CERTIFICATE_SAMPLES
DEFAULT_SEED = defaults.CERTIFICATE_SEED
DEFAULT_VALIDATION_SAMPLES = defaults.CERTIFICATE_VALIDATION_SAMPLES
DEFAULT_VALIDATION_SEED = defaults.CERTIFICATE_VALIDATION_SEED
CERTIFY_BYTES_PER_SCENARIO = 8192
"""Memory of a certificate per scenario, Sobol or fresh validation sample [bytes].

Measured once as the peak RSS of ``cltune certify`` (sampled loop, default two readings) on
the paper's gains: 172 MiB at 64 and at 512 Sobol samples, 279 MiB at 16384 (7.1 KB per
scenario: its closed loops and the SDP rows), and 810 MiB against 190 MiB for 100000 fresh
validation samples against none (6.5 KB each); rounded up to 8 KiB."""
_ACCEPT = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
"""cvxpy statuses whose answer is checked (and then possibly used)."""
_INFEASIBLE = (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE)
"""cvxpy statuses that say the LMIs have no solution."""
Progress = Callable[[str], None]


@dataclass(frozen=True, kw_only=True)
class _ScenarioOptions:
    """The settings both certificates share: the scenario set, the SDP solver and the check
    on fresh iid scenarios afterwards (documented in :class:`CertificateOptions` and
    :class:`SampledCertificateOptions`)."""

    samples: int = DEFAULT_SAMPLES
    seed: int = DEFAULT_SEED
    vertices: bool = True
    solver: str = SOLVERS[0]
    validation_samples: int = DEFAULT_VALIDATION_SAMPLES
    validation_seed: int = DEFAULT_VALIDATION_SEED
    confidence: float = DEFAULT_CONFIDENCE

    def __post_init__(self) -> None:
        for name in ("samples", "seed", "validation_samples", "validation_seed"):
            self._set(name, whole(f"certificate.{name}", getattr(self, name), lo=0))
        choice("certificate.solver", self.solver, SOLVERS)
        self._set("confidence", probability("certificate.confidence", self.confidence))
        if not self.vertices and self.samples == 0:
            raise ConfigError(
                "certificate: no scenarios (vertices off and samples = 0); "
                "enable vertices or give samples >= 1"
            )

    def require_memory(self) -> None:
        """Refuse, before any sampling, a scenario set and a fresh validation set that cannot
        fit in memory (:data:`CERTIFY_BYTES_PER_SCENARIO`; ``certificate.samples`` is named,
        or ``certificate.validation_samples`` when that is the larger)."""
        big = "samples" if self.samples >= self.validation_samples else "validation_samples"
        require_memory(
            f"certificate.{big}",
            float(self.samples + self.validation_samples) * CERTIFY_BYTES_PER_SCENARIO,
            f"a certificate over {self.samples} Sobol samples and {self.validation_samples} "
            "fresh validation samples",
        )

    def _set(self, name: str, value: Any) -> None:
        """Store a checked value in its canonical type (the options are frozen)."""
        object.__setattr__(self, name, value)

    def _check_bisection(self, rate_rtol: float, *budgets: str) -> None:
        """``rate_rtol`` in (0, 1) and the whole-number ``budgets`` (field names) >= 1."""
        self._set("rate_rtol", probability("certificate.rate_rtol", rate_rtol))
        for name in budgets:
            self._set(name, whole(f"certificate.{name}", getattr(self, name), lo=1))


@dataclass(frozen=True, kw_only=True)
class CertificateOptions(_ScenarioOptions):
    """Settings of :func:`certify`.

    Attributes
    ----------
    samples : int
        Scrambled-Sobol scenarios in addition to the vertices (>= 0).
    seed : int
        Seed of those samples.
    vertices : bool
        Include the box's 2^d vertices.
    solver : str
        ``CLARABEL`` (default) or ``SCS``.
    validation_samples : int
        Fresh iid plants of the box checked against the certificate's P afterwards (>= 0).
    validation_seed : int
    confidence : float
        Confidence of the bound on the share of uncovered plants, in (0, 1).
    rate_rtol : float
        Relative width at which the bisection on the decay rate stops.
    max_bisections : int
    roa_decay : float
        Decay rate beta the invariant ellipsoid must guarantee [1/s] (> 0 makes the
        inequalities strict).
    """

    rate_rtol: float = 1e-3
    max_bisections: int = 40
    roa_decay: float = defaults.ROA_DECAY

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_bisection(self.rate_rtol, "max_bisections")
        self._set("roa_decay", positive("certificate.roa_decay", self.roa_decay))


# --------------------------------------------------------------------------- matrices
def design_dimensions(box: UncertaintyBox) -> list[int]:
    """Indices of the box's intervals that enter the design model (every one but the loop
    quantities :data:`plant.uncertainty.LOOP_PARAM_NAMES`)."""
    return [j for j, iv in enumerate(box.intervals) if iv.name not in LOOP_PARAM_NAMES]


def scenario_set(
    box: UncertaintyBox, *, vertices: bool = True, samples: int = 0, seed: int = DEFAULT_SEED
) -> tuple[np.ndarray, list[str]]:
    """Design-model parameter rows (n, 11) of the vertices and Sobol samples, with a tag per
    row. The vertices are those of the design dimensions (:func:`design_dimensions`): the
    loop quantities do not enter the design model, so their corners would only repeat
    plants; a vertex tag's bits follow those dimensions in the box's order."""
    parts: list[np.ndarray] = []
    tags: list[str] = []
    if vertices:
        dims = design_dimensions(box)
        bits = np.array(list(itertools.product((0.0, 1.0), repeat=len(dims)))).reshape(
            -1, len(dims)
        )
        corners = np.full((bits.shape[0], box.dimension), 0.5)
        corners[:, dims] = bits
        parts.append(box_matrix(box, corners))
        tags += ["vertex " + "".join(str(int(c)) for c in row) for row in bits]
    if samples:
        pts = np.array([p.to_vector() for p in box.sample(samples, seed=seed)])
        parts.append(pts)
        tags += [f"sample {i}" for i in range(samples)]
    return np.vstack(parts), tags


def closed_loop_matrices(K: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(A_i, B_i) of the design model for parameter rows P (n, 11): shapes (n,4,4), (n,4,1).

    From :func:`plant.design_model.design_jacobians` (mapped over the rows).
    """
    n = P.shape[0]
    A, B = design_jacobians().map(n)(P.T)
    A = np.array(A.full()).reshape(4, n, 4).transpose(1, 0, 2)
    B = np.array(B.full()).reshape(4, n, 1).transpose(1, 0, 2)
    return A, B


def decay_rate_of(P: np.ndarray, A: np.ndarray) -> np.ndarray:
    """For each A_i (n, 4, 4): the largest alpha with A_i^T P + P A_i <= -2 alpha P.

    alpha_i = -lambda_max(L^{-1} (A_i^T P + P A_i) L^{-T}) / 2 with P = L L^T: the decay
    rate of V = e^T P e along e' = A_i e. Raises ``numpy.linalg.LinAlgError`` if P is not
    positive definite.
    """
    L = np.linalg.cholesky(0.5 * (P + P.T))
    Li = np.linalg.inv(L)
    M = np.einsum("nji,jk->nik", A, P) + np.einsum("ij,njk->nik", P, A)
    S = Li @ M @ Li.T
    return -0.5 * np.linalg.eigvalsh(0.5 * (S + S.transpose(0, 2, 1)))[:, -1]


def _solve(prob: cp.Problem, solver: str) -> str:
    """Solve; return cvxpy's status, or ``solver_error: ...`` when the solver raised."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prob.solve(solver=solver)
    except cp.error.SolverError as exc:
        return f"solver_error: {str(exc).splitlines()[0][:160]}"
    except (ValueError, ArithmeticError) as exc:
        return f"solver_error: {type(exc).__name__}: {str(exc)[:160]}"
    return str(prob.status)


# --------------------------------------------------------------------------- results
STEP_SHOWN_MAX_DEG = 180.0
"""Largest certified step a summary prints as a number [deg]; beyond it, "more than 180 deg"
(the design model has no hub-angle limit, so its ellipsoid may reach thousands of degrees)."""


def certified_step_text(amplitude_deg: float) -> str:
    """The largest certified step of a region of attraction in words, said plainly to be the
    certificate's region on the design model and not a limit or a move to make on a rig
    (the rig's own angle limits and the spec decide that)."""
    if amplitude_deg <= 0:
        return "none"
    value = (
        f"{amplitude_deg:.3g} deg"
        if amplitude_deg <= STEP_SHOWN_MAX_DEG
        else f"more than {STEP_SHOWN_MAX_DEG:g} deg"
    )
    return f"{value} (the certificate's region on the design model, not a limit or a usable move)"


@dataclass(frozen=True)
class RegionOfAttraction:
    """A verified invariant ellipsoid of the clamped loop (or why there is none).

    Attributes
    ----------
    status : str
        ``certified`` or the reason there is no ellipsoid.
    amplitude_deg : float
        Largest step (deg) from rest whose initial error lies in the ellipsoid (0 if none).
    covers_step : bool
        ``amplitude_deg >= step_deg``.
    step_deg : float
        The experiment's step [deg].
    P : ndarray or None, (4, 4)
        Ellipsoid {e : e^T P e <= 1} in error-state units (rad, rad/s), level included.
    H : ndarray or None, (4,)
        The auxiliary feedback of the Hu-Lin construction [V per state unit].
    decay_rate : float
        Verified decay rate of V inside the ellipsoid [1/s].
    solver_status : str
    """

    status: str
    amplitude_deg: float
    covers_step: bool
    step_deg: float
    P: np.ndarray | None = None
    H: np.ndarray | None = None
    decay_rate: float = 0.0
    solver_status: str = ""

    def document(self) -> dict[str, Any]:
        """JSON-ready dict."""
        P, H = (None if m is None else m.tolist() for m in (self.P, self.H))
        return {
            "status": self.status,
            "amplitude_deg": self.amplitude_deg,
            "covers_step": self.covers_step,
            "step_deg": self.step_deg,
            "P": P,
            "H": H,
            "decay_rate_per_s": self.decay_rate,
            "solver_status": self.solver_status,
        }


@dataclass(frozen=True)
class Certificate:
    """Outcome of :func:`certify` (see the module docstring for what each part means).

    Attributes
    ----------
    certified : bool
        A verified common Lyapunov function with decay rate > 0 exists over the scenarios
        and the shaped-energy Hessian is positive definite in every scenario.
    message : str
        One line saying what is (not) certified and why.
    decay_rate : float
        Best verified decay rate alpha [1/s] (0 if none).
    eigen_bound : float
        min over scenarios of -max Re(eig A_cl) [1/s]: no quadratic certificate can beat it.
    P : ndarray or None, (4, 4)
        The Lyapunov matrix of the best decay rate, error-state units, scaled to
        lambda_min = 1.
    n_scenarios, n_vertices, n_samples : int
    max_real_part : ndarray, (n,)
        Largest real part of the poles of each scenario [1/s].
    unstable : list of str
        Tags of scenarios with a pole in the closed right half-plane.
    hessian_min_eig : ndarray, (n,)
        Smallest eigenvalue of the shaped-energy Hessian (39) per scenario.
    roa : RegionOfAttraction
    validation : dict
        Fresh-sample check of P (and of the ellipsoid).
    nominal : dict
        The same analysis on the nominal plant alone.
    lmi_log : list of dict
        Every LMI solve: decay rate tried, status, verified rate.
    """

    certified: bool
    message: str
    decay_rate: float
    eigen_bound: float
    P: np.ndarray | None
    n_scenarios: int
    n_vertices: int
    n_samples: int
    tags: list[str]
    max_real_part: np.ndarray
    unstable: list[str]
    hessian_min_eig: np.ndarray
    roa: RegionOfAttraction
    validation: dict[str, Any]
    nominal: dict[str, Any]
    state_scale: float
    solver: str
    time_s: float
    lmi_log: list[dict[str, Any]] = field(default_factory=list)
    poles: np.ndarray | None = None
    scenario_parameters: np.ndarray | None = None
    K: np.ndarray | None = None
    v_max: float = ACTUATOR_LIMIT_V
    nominal_roa: RegionOfAttraction | None = None
    nominal_parameters: np.ndarray | None = None

    @property
    def verdict(self) -> str:
        """The verdict line, naming the model: ``CERTIFIED on the design model (...): ...``."""
        head = "CERTIFIED" if self.certified else "NOT CERTIFIED"
        return f"{head} on the {DESIGN_MODEL_LABEL}: {self.message}"

    def document(self) -> dict[str, Any]:
        """The ``certificate.json`` document."""
        worst = int(np.argmax(self.max_real_part))
        h_worst = int(np.argmin(self.hessian_min_eig))
        return {
            "certified": self.certified,
            "model": DESIGN_MODEL_LABEL,
            "verdict": self.verdict,
            "message": self.message,
            "what_is_certified": (
                "the unsaturated loop e' = A_cl e for every matrix in the convex hull of "
                f"A_cl(p) over {self.n_scenarios} scenarios ({self.n_vertices} box vertices "
                f"+ {self.n_samples} Sobol samples); not the whole box (A_cl is not affine "
                "in the parameters): see 'validation' for fresh box samples"
            ),
            "decay_rate_per_s": self.decay_rate,
            "eigenvalue_bound_per_s": self.eigen_bound,
            "lyapunov_P": None if self.P is None else self.P.tolist(),
            "lyapunov_condition_number": None if self.P is None else float(np.linalg.cond(self.P)),
            "scenarios": {
                "count": self.n_scenarios,
                "vertices": self.n_vertices,
                "samples": self.n_samples,
                "worst_max_real_part_per_s": float(self.max_real_part[worst]),
                "worst": self.tags[worst],
                "unstable": self.unstable,
            },
            "energy_hessian_eq45": {
                "positive_definite_everywhere": bool(np.all(self.hessian_min_eig > 0)),
                "smallest_eigenvalue": float(self.hessian_min_eig[h_worst]),
                "at": self.tags[h_worst],
            },
            "region_of_attraction": self.roa.document(),
            "validation": self.validation,
            "nominal_plant_only": self.nominal,
            "state_scale_rad_per_s": self.state_scale,
            "solver": self.solver,
            "time_s": self.time_s,
            "lmi_solves": self.lmi_log,
        }

    def markdown(self) -> str:
        """A short human summary."""
        d = self.document()
        roa = self.roa
        v = self.validation
        hess_text = (
            "positive definite in every scenario"
            if np.all(self.hessian_min_eig > 0)
            else "NOT positive definite everywhere"
        )
        lines = [
            f"**{self.verdict}**",
            "",
            f"- Scenarios: {self.n_vertices} vertices + {self.n_samples} Sobol samples; "
            f"worst max Re(pole) {d['scenarios']['worst_max_real_part_per_s']:.4f} /s "
            f"({d['scenarios']['worst']}); {len(self.unstable)} unstable.",
            f"- Common quadratic Lyapunov function: decay rate {self.decay_rate:.4g} /s "
            f"(eigenvalue bound {self.eigen_bound:.4g} /s) over the convex hull of the "
            "scenarios' closed-loop matrices.",
            f"- Shaped-energy Hessian (39)/(45): smallest eigenvalue "
            f"{d['energy_hessian_eq45']['smallest_eigenvalue']:.4g} "
            f"({hess_text}).",
            f"- Region of attraction with the ±V_max clamp: {roa.status}; largest certified "
            f"step {certified_step_text(roa.amplitude_deg)} "
            f"({'covers' if roa.covers_step else 'does not cover'} the {roa.step_deg:g} deg step).",
        ]
        if v.get("samples"):
            lines.append(
                f"- Fresh box samples: {v['samples']} iid plants, {v['unstable']} unstable by "
                f"eigenvalues, {v['not_covered']} not covered by P; share of uncovered plants "
                f"<= {100 * v['not_covered_bound']:.3g}% at {100 * v['confidence']:g}% confidence."
            )
        nom = self.nominal
        lines.append(
            f"- Nominal plant alone: decay rate {nom['decay_rate_per_s']:.4g} /s, certified step "
            f"{certified_step_text(nom['roa_amplitude_deg'])}."
        )
        return "\n".join(lines)


# --------------------------------------------------------------------------- LMIs
class _LyapunovLMI:
    """A^T P + P A + 2 alpha P <= 0 for all scaled A_i, P >= I; alpha a DPP parameter."""

    def __init__(self, As: np.ndarray) -> None:
        self.P = cp.Variable((4, 4), symmetric=True)
        self.alpha = cp.Parameter(nonneg=True)
        cons = [self.P >> np.eye(4)]
        for A in As:
            M = A.T @ self.P + self.P @ A + 2 * self.alpha * self.P
            cons.append(0.5 * (M + M.T) << 0)
        # least trace: a bounded, well-conditioned P among the feasible ones
        self.problem = cp.Problem(cp.Minimize(cp.trace(self.P)), cons)
        self.As = As

    def try_rate(self, alpha: float, solver: str) -> tuple[str, float, np.ndarray | None]:
        """(status, verified decay rate of the returned P (-inf if none), P)."""
        self.alpha.value = alpha
        status = _solve(self.problem, solver)
        P = self.P.value
        if status not in _ACCEPT or P is None or not np.all(np.isfinite(P)):
            return status, -math.inf, None
        try:
            rate = float(np.min(decay_rate_of(P, self.As)))
        except np.linalg.LinAlgError:
            return status + " (P not positive definite)", -math.inf, None
        return status, rate, P


def _best_decay_rate(
    As: np.ndarray, bound: float, opts: CertificateOptions, progress: Progress
) -> tuple[float, np.ndarray | None, list[dict[str, Any]], str]:
    """Bisection on alpha (scaled units); returns (rate, P, log, first status)."""
    with counting(progress, 1 + opts.max_bisections, "certify: SDP steps") as advance:
        return _bisect_decay_rate(As, bound, opts, progress, advance)


def _bisect_decay_rate(
    As: np.ndarray,
    bound: float,
    opts: CertificateOptions,
    progress: Progress,
    advance: Callable[..., None],
) -> tuple[float, np.ndarray | None, list[dict[str, Any]], str]:
    """:func:`_best_decay_rate`, ``advance`` after each SDP (and the steps left out)."""
    lmi = _LyapunovLMI(As)
    log: list[dict[str, Any]] = []
    # first: plain stability (a tiny positive rate keeps the LMI strict)
    a0 = max(bound, 0.0) * 1e-4
    status, rate, P = lmi.try_rate(a0, opts.solver)
    advance()
    log.append({"alpha_scaled": a0, "status": status, "verified_scaled": rate})
    first = status
    if status not in _ACCEPT + _INFEASIBLE or not (rate > 0 and P is not None):
        advance(opts.max_bisections)
        return 0.0, None, log, first
    best, best_P = rate, P
    lo, hi = rate, bound
    for k in range(opts.max_bisections):
        if hi - lo <= opts.rate_rtol * hi:
            advance(opts.max_bisections - k)
            break
        mid = 0.5 * (lo + hi)
        status, rate, P = lmi.try_rate(mid, opts.solver)
        advance()
        log.append({"alpha_scaled": mid, "status": status, "verified_scaled": rate})
        if P is not None and rate > best:
            best, best_P = rate, P
        # the solver's verdict steers the bisection; only verified rates are reported
        if P is not None and rate > 0:
            lo = max(mid, rate) if rate < hi else lo
        else:
            hi = mid
        progress(f"  decay-rate bisection: [{lo:.5g}, {hi:.5g}] (scaled), last {status}")
    return best, best_P, log, first


def _roa(
    As: np.ndarray,
    Bs: np.ndarray,
    Ks: np.ndarray,
    v_max: float,
    beta: float,
    solver: str,
) -> tuple[str, float, np.ndarray | None, np.ndarray | None, float]:
    """Hu-Lin ellipsoid in scaled coordinates: (status, amplitude [rad], P, H, decay)."""
    Q = cp.Variable((4, 4), symmetric=True)
    Y = cp.Variable((1, 4))
    eta = cp.Variable((1, 1))
    d = np.array([[0.0], [1.0], [0.0], [0.0]])  # e0 / theta_d (sign irrelevant)
    KQ = Ks[None, :] @ Q
    cons = [
        Q >> 1e-9 * np.eye(4),
        cp.bmat([[np.array([[v_max**2]]), Y], [Y.T, Q]]) >> 0,
        cp.bmat([[eta, d.T], [d, Q]]) >> 0,
    ]
    for A, B in zip(As, Bs, strict=True):
        for M in (A @ Q + B @ KQ, A @ Q + B @ Y):
            S = M + M.T + 2 * beta * Q
            cons.append(0.5 * (S + S.T) << 0)
    prob = cp.Problem(cp.Minimize(eta), cons)
    status = _solve(prob, solver)
    if status not in _ACCEPT or Q.value is None or Y.value is None:
        return status, 0.0, None, None, 0.0
    Qv = 0.5 * (Q.value + Q.value.T)
    try:
        P = np.linalg.inv(Qv)
        H = (Y.value @ P).ravel()
        r1 = decay_rate_of(P, As + Bs @ Ks[None, :])
        r2 = decay_rate_of(P, As + Bs @ H[None, :])
    except np.linalg.LinAlgError:
        return status + " (Q not positive definite)", 0.0, None, None, 0.0
    rate = float(min(r1.min(), r2.min()))
    if not rate > 0:
        return status + f" (a-posteriori check failed: decay {rate:.3g})", 0.0, None, None, 0.0
    # the level c for which E(P, c) lies inside |H e| <= v_max, exactly
    hqh = float(H @ Qv @ H)
    c = min(1.0, v_max**2 / hqh) * (1 - 1e-9) if hqh > 0 else 1.0
    amp = math.sqrt(c / float(P[1, 1]))  # e0 = theta_d d, d = [0, 1, 0, 0]
    return status, amp, P / c, H, rate


def _hessian_min_eigs(gains: CLGains, P: np.ndarray) -> np.ndarray:
    n = P.shape[0]
    H = cl_energy_function().map(n)(
        np.zeros((4, n)), np.tile(gains.to_vector()[:, None], (1, n)), P.T
    )[1]
    H = np.array(ca.DM(H).full()).reshape(4, n, 4).transpose(1, 0, 2)
    return np.linalg.eigvalsh(0.5 * (H + H.transpose(0, 2, 1)))[:, 0]


def _scaled(
    A: np.ndarray, B: np.ndarray, K: np.ndarray, w: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """z = T^{-1} e with T = diag(1, 1, w, w), tau = w t: A_z = T^{-1} A T / w, etc."""
    T = np.diag([1.0, 1.0, w, w])
    Ti = np.diag([1.0, 1.0, 1.0 / w, 1.0 / w])
    return Ti @ A @ T / w, Ti @ B / w, K @ T


def _analyse(
    A: np.ndarray,
    B: np.ndarray,
    K: np.ndarray,
    v_max: float,
    step: float,
    opts: CertificateOptions,
    progress: Progress,
    w: float,
) -> dict[str, Any]:
    """Decay rate and ellipsoid for one scenario set (scaled internally)."""
    Acl = A + B @ K[None, :]
    ev = np.linalg.eigvals(Acl)
    max_re = ev.real.max(axis=1)
    bound = float(-max_re.max())
    As, Bs, Ks = _scaled(A, B, K, w)
    Acl_s = As + Bs @ Ks[None, :]
    rate_s, P_s, log, first = _best_decay_rate(Acl_s, bound / w, opts, progress)
    T_inv = np.diag([1.0, 1.0, 1.0 / w, 1.0 / w])
    P = None
    if P_s is not None:
        P = T_inv @ P_s @ T_inv  # V = z^T P_s z = e^T (T^-T P_s T^-1) e
        P = P / np.linalg.eigvalsh(P)[0]
    out: dict[str, Any] = {
        "poles": ev,
        "decay_rate": rate_s * w if P_s is not None else 0.0,
        "P": P,
        "P_scaled": P_s,
        "bound": bound,
        "max_re": max_re,
        "log": [
            {
                "alpha_per_s": e["alpha_scaled"] * w,
                "status": e["status"],
                "verified_per_s": e["verified_scaled"] * w,
            }
            for e in log
        ],
        "first_status": first,
    }
    if P_s is None:
        out["roa"] = RegionOfAttraction(
            status="not computed: no common quadratic Lyapunov function for the unsaturated "
            "loop, so no invariant ellipsoid of this kind exists",
            amplitude_deg=0.0,
            covers_step=False,
            step_deg=math.degrees(abs(step)),
        )
        return out
    beta = min(opts.roa_decay, 0.5 * out["decay_rate"])
    status, amp, Pr, H, rate = _roa(As, Bs, Ks, v_max, beta / w, opts.solver)
    for factor in (0.25, 4.0):  # the SDP is scale-sensitive: retry before giving up
        if Pr is not None:
            break
        w2 = w * factor
        As2, Bs2, Ks2 = _scaled(A, B, K, w2)
        status, amp, Pr2, H2, rate2 = _roa(As2, Bs2, Ks2, v_max, beta / w2, opts.solver)
        if Pr2 is not None:  # back to the first scaling: z2 = S z with S = diag(1,1,w/w2,..)
            S = np.diag([1.0, 1.0, w / w2, w / w2])
            Pr, H, rate = S @ Pr2 @ S, H2 @ S, rate2 * w2 / w
    amp_deg = math.degrees(amp)
    out["roa"] = RegionOfAttraction(
        status="certified" if Pr is not None else f"not certified (solver status {status})",
        amplitude_deg=amp_deg,
        covers_step=amp_deg >= math.degrees(abs(step)),
        step_deg=math.degrees(abs(step)),
        P=None if Pr is None else T_inv @ Pr @ T_inv,
        H=None if H is None else H @ T_inv,
        decay_rate=rate * w,
        solver_status=status,
    )
    return out


# --------------------------------------------------------------------------- driver
def certify(
    K: np.ndarray,
    gains: CLGains,
    box: UncertaintyBox,
    *,
    v_max: float = ACTUATOR_LIMIT_V,
    step: float = math.radians(50.0),
    options: CertificateOptions | None = None,
    nominal: FlexibleLinkParams | None = None,
    progress: Progress = lambda _: None,
) -> Certificate:
    """Certify the gain row ``K`` (of ``gains``) over ``box``; see the module docstring.

    Parameters
    ----------
    K : ndarray, (4,)
        Gain row on e = [alpha, theta_error, alpha_dot, theta_dot].
    gains : CLGains
        The CL gains of ``K`` (for the shaped-energy Hessian).
    box : UncertaintyBox
    v_max : float
        Actuator limit [V].
    step : float
        The experiment's set-point step [rad] (only to say whether the ellipsoid covers it).
    options : CertificateOptions
    nominal : FlexibleLinkParams
        The nominal plant (default ``box.nominal``) for the nominal-only analysis.

    Raises
    ------
    SolverError
        When cvxpy's solver fails (status other than optimal/infeasible) on the first LMI.
    """
    t0 = time.perf_counter()
    opts = options or CertificateOptions()
    opts.require_memory()
    K = finite_array("K", np.ravel(K), shape=(4,))
    v_max = positive("voltage_limit_V", v_max)
    nominal = nominal or box.nominal
    P_rows, tags = scenario_set(box, vertices=opts.vertices, samples=opts.samples, seed=opts.seed)
    n_vert = (2 ** len(design_dimensions(box))) if opts.vertices else 0
    progress(
        f"certify: {P_rows.shape[0]} scenarios ({n_vert} vertices + {opts.samples} samples), "
        f"solver {opts.solver}"
    )
    A, B = closed_loop_matrices(K, P_rows)
    w = _state_scale(np.linalg.eigvals(A + B @ K[None, :]))
    main = _analyse(A, B, K, v_max, step, opts, progress, w)
    _raise_on_solver_failure(main["first_status"], opts.solver, "the Lyapunov LMIs")
    hmin = _hessian_min_eigs(gains, P_rows)
    progress(f"certify: decay rate {main['decay_rate']:.4g} /s; ROA {main['roa'].status}")
    nom = _nominal_analysis(K, nominal, v_max, step, opts, w)
    return Certificate(
        certified=main["decay_rate"] > 0 and bool(np.all(hmin > 0)),
        message=_design_message(main, hmin, tags),
        decay_rate=main["decay_rate"],
        eigen_bound=main["bound"],
        P=main["P"],
        n_scenarios=len(tags),
        n_vertices=n_vert,
        n_samples=opts.samples,
        tags=tags,
        max_real_part=main["max_re"],
        unstable=[tags[i] for i in np.flatnonzero(main["max_re"] >= 0)],
        hessian_min_eig=hmin,
        roa=main["roa"],
        validation=_design_validation(K, box, main, opts),
        nominal=nom["document"],
        state_scale=w,
        solver=opts.solver,
        time_s=time.perf_counter() - t0,
        lmi_log=main["log"],
        poles=main["poles"],
        scenario_parameters=P_rows,
        K=K,
        v_max=v_max,
        nominal_roa=nom["roa"],
        nominal_parameters=nominal.to_vector()[None, :],
    )


def _state_scale(poles: np.ndarray) -> float:
    """The frequency w [rad/s] that scales the velocities: the median closed-loop pole
    magnitude (1 if every pole is 0), clipped to [1e-2, 1e4]."""
    mags = np.abs(poles).ravel()
    return float(np.clip(np.median(mags[mags > 0]) if np.any(mags > 0) else 1.0, 1e-2, 1e4))


def _raise_on_solver_failure(status: str, solver: str, what: str) -> None:
    """:class:`SolverError` unless ``status`` (of the first SDP on ``what``) is optimal or
    infeasible: a solver failure never yields a verdict."""
    if status in _ACCEPT + _INFEASIBLE:
        return
    other = "SCS" if solver == "CLARABEL" else "CLARABEL"
    raise SolverError(
        f"certify: cvxpy/{solver} failed on {what} (status: {status}); no certificate is "
        f"claimed; try the other solver (certificate.solver = {other})"
    )


def _design_validation(
    K: np.ndarray, box: UncertaintyBox, main: dict[str, Any], opts: CertificateOptions
) -> dict[str, Any]:
    """Fresh iid plants of the box against the certificate's P and ellipsoid (``main``)."""
    n = opts.validation_samples
    validation: dict[str, Any] = {"samples": n}
    if not n:
        return validation
    U = iid_unit_samples(box.dimension, n, opts.validation_seed)
    Av, Bv = closed_loop_matrices(K, box_matrix(box, U))
    Av_cl = Av + Bv @ K[None, :]
    re_v = np.linalg.eigvals(Av_cl).real.max(axis=1)
    not_cov = n
    if main["P"] is not None:
        not_cov = int(np.count_nonzero(decay_rate_of(main["P"], Av_cl) <= 0))
    roa, roa_not = main["roa"], n
    if roa.P is not None and roa.H is not None:
        r1 = decay_rate_of(roa.P, Av_cl)
        r2 = decay_rate_of(roa.P, Av + Bv @ roa.H[None, :])
        roa_not = int(np.count_nonzero(np.minimum(r1, r2) <= 0))
    validation.update(
        {
            "seed": opts.validation_seed,
            "sampling": "iid uniform on the box",
            "unstable": int(np.count_nonzero(re_v >= 0)),
            "worst_max_real_part_per_s": float(re_v.max()),
            "not_covered": not_cov,
            "not_covered_bound": violation_bound(not_cov, n, opts.confidence),
            "roa_not_covered": roa_not,
            "roa_not_covered_bound": violation_bound(roa_not, n, opts.confidence),
            "confidence": opts.confidence,
        }
    )
    return validation


def _nominal_analysis(
    K: np.ndarray,
    nominal: FlexibleLinkParams,
    v_max: float,
    step: float,
    opts: CertificateOptions,
    w: float,
) -> dict[str, Any]:
    """The same analysis on the nominal plant alone (for comparison): its summary
    (``document``) and its ellipsoid (``roa``)."""
    An, Bn = closed_loop_matrices(K, nominal.to_vector()[None, :])
    nom_opts = CertificateOptions(
        samples=1, vertices=False, solver=opts.solver, roa_decay=opts.roa_decay
    )
    nom = _analyse(An, Bn, K, v_max, step, nom_opts, lambda _: None, w)
    document = {
        "decay_rate_per_s": nom["decay_rate"],
        "eigenvalue_bound_per_s": nom["bound"],
        "roa_amplitude_deg": nom["roa"].amplitude_deg,
        "roa_status": nom["roa"].status,
    }
    return {"document": document, "roa": nom["roa"]}


def _design_message(main: dict[str, Any], hmin: np.ndarray, tags: list[str]) -> str:
    """The one-line reason of the design-model verdict."""
    rate, first, max_re = main["decay_rate"], main["first_status"], main["max_re"]
    unstable = np.flatnonzero(max_re >= 0)
    if rate > 0 and np.all(hmin > 0):
        return (
            f"common quadratic Lyapunov function with decay rate {rate:.4g} /s over the convex "
            f"hull of {len(tags)} scenarios' closed-loop matrices; energy Hessian positive "
            "definite in every scenario"
        )
    if unstable.size:
        return (
            f"{unstable.size} of {len(tags)} scenarios are unstable by eigenvalues "
            f"(worst: {tags[int(np.argmax(max_re))]}, max Re = {max_re.max():.4g} /s); "
            f"the LMIs report {first}"
        )
    if rate <= 0:
        checked = "; the solver's P failed the a-posteriori check" if first in _ACCEPT else ""
        return (
            "every scenario is stable by eigenvalues, but no common quadratic Lyapunov "
            f"function was found (LMI status {first}{checked}; quadratic stability is "
            "sufficient, not necessary)"
        )
    return "the shaped-energy Hessian is not positive definite in every scenario"


# --------------------------------------------------------------------------- sampled loop
@dataclass(frozen=True, kw_only=True)
class SampledCertificateOptions(_ScenarioOptions):
    """Settings of :func:`certify_sampled` (the module docstring, "The sampled loop").

    Attributes
    ----------
    samples : int
        Scrambled-Sobol scenarios in addition to the vertices (>= 0, default 256).
    seed : int
        Seed of those samples (>= 0).
    vertices : bool
        Include the box's 2^d vertices (every dimension, the loop quantities included).
    solver : str
        ``CLARABEL`` (default) or ``SCS``.
    validation_samples : int
        Fresh iid scenarios of the box checked against each reading's P (>= 0).
    validation_seed : int
        Seed of those (>= 0).
    confidence : float
        Confidence of the Clopper-Pearson bounds on the fresh samples, in (0, 1).
    rate_rtol : float
        Relative width of the decay-rate bracket at which the bisection stops, in (0, 1).
    max_bisections : int
        Most bisection steps per reading (>= 1).
    working_set : int
        Scenarios (largest spectral radius first) the first SDP of a reading sees (>= 1).
    cuts_per_round : int
        Worst violators of the last P added to the working set per round (>= 1).
    max_rounds : int
        Most cutting-plane rounds per SDP decision (>= 1).
    readings : tuple of str
        The alpha readings certified, each its own loop (default both: gauge and tip).
    """

    rate_rtol: float = 0.01
    max_bisections: int = 20
    working_set: int = 8
    cuts_per_round: int = 8
    max_rounds: int = 30
    readings: tuple[str, ...] = ALPHA_SOURCES

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_bisection(
            self.rate_rtol, "max_bisections", "working_set", "cuts_per_round", "max_rounds"
        )
        if not isinstance(self.vertices, bool):
            raise ConfigError(
                f"certificate.vertices: expected true or false, got {self.vertices!r}"
            )
        readings = self.readings
        if isinstance(readings, str) or not isinstance(readings, tuple | list):
            raise ConfigError(
                f"certificate.readings: expected a list of {', '.join(ALPHA_SOURCES)}, "
                f"got {readings!r}"
            )
        if (
            not readings
            or len(set(readings)) != len(readings)
            or any(r not in ALPHA_SOURCES for r in readings)
        ):
            raise ConfigError(
                f"certificate.readings: expected distinct entries of {', '.join(ALPHA_SOURCES)}, "
                f"got {list(readings)!r}"
            )
        self._set("readings", tuple(readings))


def sampled_scenario_set(
    box: UncertaintyBox, *, vertices: bool = True, samples: int = 0, seed: int = DEFAULT_SEED
) -> tuple[list[Scenario], list[str]]:
    """Scenarios of the box's 2^d vertices (every dimension, loop quantities included) and
    ``samples`` Sobol points, with a tag per scenario (a vertex's bits follow
    ``box.intervals``: 0 = min, 1 = max)."""
    scenarios: list[Scenario] = []
    tags: list[str] = []
    if vertices:
        corners = box.corner_points()
        scenarios += box.scenarios_at_unit(corners)
        tags += ["vertex " + "".join(str(int(c)) for c in row) for row in corners]
    if samples:
        scenarios += box.sample_scenarios(samples, seed=seed)
        tags += [f"sample {i}" for i in range(samples)]
    return scenarios, tags


def lyapunov_contraction(P: np.ndarray, A: np.ndarray) -> np.ndarray:
    """For each A_i of ``A`` (n, m, m): the contraction r_i of V = xi^T P xi along
    xi_(k+1) = A_i xi_k, the least r with A_i^T P A_i <= r^2 P [-].

    r_i = ||L^T A_i L^-T||_2 with P = L L^T (largest singular value, numpy); V(A_i xi) <=
    r_i^2 V(xi), so r_i < 1 proves stability and r_i >= spectral radius of A_i. Raises
    ``numpy.linalg.LinAlgError`` if P is not positive definite.
    """
    L = np.linalg.cholesky(0.5 * (P + P.T))
    Li = scipy.linalg.solve_triangular(L, np.eye(L.shape[0]), lower=True)
    return np.linalg.norm(L.T @ A @ Li.T, ord=2, axis=(1, 2))


def _modal_basis(A0: np.ndarray) -> np.ndarray:
    """Real modal basis T of ``A0`` (columns Re v, Im v of each complex pair, v of each real
    eigenvalue): T^-1 A0 T is block diagonal with scaled rotations, so P = I is A0's own
    Lyapunov matrix. The identity when A0 is (nearly) defective."""
    lam, V = np.linalg.eig(A0)
    used = np.zeros(lam.size, dtype=bool)
    cols: list[np.ndarray] = []
    for i in range(lam.size):
        if used[i]:
            continue
        used[i] = True
        if abs(lam[i].imag) > 1e-12 * max(1.0, abs(lam[i])):
            free = np.flatnonzero(~used)
            j = free[np.argmin(np.abs(lam[free] - np.conj(lam[i])))]
            used[j] = True
            cols += [V[:, i].real, V[:, i].imag]
        else:
            cols.append(V[:, i].real)
    T = np.column_stack(cols)
    if T.shape != A0.shape or not np.all(np.isfinite(T)) or np.linalg.cond(T) > 1e8:
        return np.eye(A0.shape[0])
    return T


class _DiscreteLyapunovLMI:
    """A_i^T P A_i <= r2 P on a working set, P >= I, least trace; r2 a DPP parameter."""

    def __init__(self, As: np.ndarray) -> None:
        m = As.shape[1]
        self.P = cp.Variable((m, m), symmetric=True)
        self.r2 = cp.Parameter(nonneg=True)
        cons = [self.P >> np.eye(m)]
        for A in As:
            M = A.T @ self.P @ A - self.r2 * self.P
            cons.append(0.5 * (M + M.T) << 0)
        self.problem = cp.Problem(cp.Minimize(cp.trace(self.P)), cons)

    def solve(self, rho: float, solver: str) -> tuple[str, np.ndarray | None]:
        """(cvxpy status, symmetric P or None) for contraction ``rho``."""
        self.r2.value = rho**2
        status = _solve(self.problem, solver)
        P = self.P.value
        if status not in _ACCEPT or P is None or not np.all(np.isfinite(P)):
            return status, None
        return status, 0.5 * (P + P.T)


@dataclass(frozen=True)
class ReadingCertificate:
    """The certificate of one alpha reading (one loop) of :func:`certify_sampled`.

    Attributes
    ----------
    loop : LoopModel
        The loop certified (its ``label`` names it in verdicts).
    status : str
        ``certified``, ``unstable`` (some scenario by eigenvalues), ``no_common_lyapunov``
        (the SDP is infeasible on a working set), ``not_found`` (no verified P within the
        cutting-plane / bisection budget) or ``solver_failed``.
    message : str
        One line: what holds and why.
    decay_rate : float
        Verified decay rate -ln(rho_P) rate_hz of the best P [1/s] (0 if none).
    contraction : float
        Its rho_P = max_i ||L^T A_i L^-T||_2 over the scenario set [-] (nan if none).
    eigen_radius : ndarray, (S,)
        Spectral radius of every scenario's closed loop [-].
    eigen_decay : float
        -ln(max eigen_radius) rate_hz [1/s]: no quadratic certificate can beat it (< 0:
        unstable).
    unstable : list of str
        Tags of the scenarios with spectral radius >= 1.
    P : ndarray or None, (m, m)
        Lyapunov matrix on the loop state xi (plant, filters[, held voltage]), scaled to
        lambda_min = 1.
    working_set : list of str
        The scenarios the last SDP saw (for ``no_common_lyapunov``: a subset of the scenario
        set on which no common quadratic Lyapunov function exists).
    validation : dict
        Fresh iid scenarios: unstable by eigenvalues, not covered by P, and bounds.
    lmi_log : list of dict
        Every SDP solve: target decay [1/s], working-set size, status, verified decay.
    poles : ndarray, (S, m)
        Continuous-equivalent poles ln(lambda) rate_hz of every scenario [1/s] (for plots).
    diagnosis : dict
        Why no certificate can exist, in numbers (:mod:`tuner.analysis.certificate_diagnosis`):
        the critical mode and the pair test of the slowest scenarios (empty when unstable).
    """

    loop: LoopModel
    status: str
    message: str
    decay_rate: float
    contraction: float
    eigen_radius: np.ndarray
    eigen_decay: float
    unstable: list[str]
    P: np.ndarray | None
    working_set: list[str]
    validation: dict[str, Any]
    lmi_log: list[dict[str, Any]]
    poles: np.ndarray
    diagnosis: dict[str, Any] = field(default_factory=dict)

    @property
    def certified(self) -> bool:
        """A verified common quadratic Lyapunov function with decay > 0 exists."""
        return self.status == "certified"

    def document(self, tags: list[str]) -> dict[str, Any]:
        """JSON-ready dict (``tags`` of the scenario set, for the worst scenario)."""
        worst = int(np.argmax(self.eigen_radius))
        return {
            "loop": self.loop.to_dict(),
            "label": self.loop.label,
            "status": self.status,
            "certified": self.certified,
            "message": self.message,
            "decay_rate_per_s": self.decay_rate,
            "contraction_per_sample": None if math.isnan(self.contraction) else self.contraction,
            "eigenvalue_bound_per_s": self.eigen_decay,
            "max_spectral_radius": float(self.eigen_radius[worst]),
            "worst": tags[worst],
            "unstable": self.unstable,
            "lyapunov_P": None if self.P is None else self.P.tolist(),
            "lyapunov_condition_number": None if self.P is None else float(np.linalg.cond(self.P)),
            "working_set": self.working_set,
            "validation": self.validation,
            "lmi_solves": self.lmi_log,
            "diagnosis": self.diagnosis,
        }


@dataclass(frozen=True)
class SampledCertificate:
    """Outcome of :func:`certify_sampled`: every reading's certificate.

    The gains are certified only if every alpha reading is (each its own loop).

    Attributes
    ----------
    certified : bool
        Every reading is certified.
    verdict : str
        One line naming each loop (``loop.label``) and its decay rate or why it is not
        certified, and what was covered.
    readings : tuple of ReadingCertificate
    tags : list of str
        Scenario tags (vertices, then samples).
    n_vertices, n_samples : int
    box : dict
        The box (:meth:`UncertaintyBox.to_spec`) and the order of a vertex tag's bits.
    K : ndarray, (4,)
    solver : str
    time_s : float
        Wall time [s].
    coverage : str
        What was checked, in words (vertices, samples, dimensions).
    """

    certified: bool
    verdict: str
    readings: tuple[ReadingCertificate, ...]
    tags: list[str]
    n_vertices: int
    n_samples: int
    box: dict[str, Any]
    K: np.ndarray
    solver: str
    time_s: float
    coverage: str = ""

    @property
    def decay_rate(self) -> float:
        """The smallest verified decay rate over the readings [1/s] (0 if any has none)."""
        return min(r.decay_rate for r in self.readings)

    def document(self) -> dict[str, Any]:
        """The ``certificate.json`` document."""
        return {
            "model": "sampled",
            "certified": self.certified,
            "verdict": self.verdict,
            "what_is_certified": (
                "per alpha reading, the unsaturated sampled loop xi_(k+1) = A_cl xi_k for every "
                f"matrix in the convex hull of A_cl(p) over {len(self.tags)} scenarios "
                f"({self.n_vertices} box vertices + {self.n_samples} Sobol samples), by a "
                "common quadratic Lyapunov function verified on every one of them; not the "
                "whole box (A_cl is not affine in the parameters): see each reading's "
                "'validation' for fresh iid scenarios; not the clamped loop"
            ),
            "decay_rate_per_s": self.decay_rate,
            "K": self.K.tolist(),
            "scenarios": {
                "count": len(self.tags),
                "vertices": self.n_vertices,
                "samples": self.n_samples,
                "box": self.box,
            },
            "readings": {r.loop.alpha_source: r.document(self.tags) for r in self.readings},
            "solver": self.solver,
            "time_s": self.time_s,
        }

    def markdown(self) -> str:
        """A short human summary: the verdict, then one table row per reading."""
        lines = [
            f"**{self.verdict}**",
            "",
            "| alpha reading | scenarios | unstable | max spectral radius | eigenvalue bound "
            "[1/s] | certified decay [1/s] | SDP working set | fresh iid: unstable / not "
            "covered |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in self.readings:
            v = r.validation
            fresh = (
                f"{v['unstable']} / {v['not_covered'] if r.P is not None else '- (no P)'} of "
                f"{v['samples']}"
                if v.get("samples")
                else "-"
            )
            lines.append(
                f"| {r.loop.alpha_source} | {len(self.tags)} | {len(r.unstable)} | "
                f"{float(np.max(r.eigen_radius)):.6f} | {r.eigen_decay:.4g} | "
                f"{r.decay_rate:.4g} | {len(r.working_set)} | {fresh} |"
            )
        lines.append("")
        for r in self.readings:
            lines.append(f"- {r.loop.alpha_source}: {r.message}.")
            v = r.validation
            if v.get("samples") and r.P is not None:
                lines.append(
                    f"  Fresh iid scenarios: share not covered by P <= "
                    f"{100 * v['not_covered_bound']:.3g}% at {100 * v['confidence']:g}% "
                    "confidence."
                )
        lines.append(
            f"- Scenarios: {self.coverage} (the ±V_max clamp is not covered); "
            f"{self.time_s:.1f} s ({self.solver})."
        )
        return "\n".join(lines)


def joint_label(loops: list[LoopModel]) -> str:
    """One name for several readings of a loop: the labels' common head, then each tail,
    e.g. '... derivative filters, alpha from the strain gauge and alpha from the tip angle'."""
    labels = [lp.label for lp in loops]
    if len(set(labels)) == 1:
        return labels[0]
    n = 0
    while all(len(lb) > n for lb in labels) and len({lb[n] for lb in labels}) == 1:
        n += 1
    cut = labels[0][:n].rfind(", ")
    if cut < 0:
        return " and ".join(labels)
    return f"{labels[0][:cut]}, " + " and ".join(lb[cut + 2 :] for lb in labels)


def _coverage(box: UncertaintyBox, n_vert: int, n_samples: int) -> str:
    loop_dims = [iv.name for iv in box.intervals if iv.name in LOOP_PARAM_NAMES]
    incl = f", {' and '.join(loop_dims)} included" if loop_dims else ""
    return (
        f"{n_vert} box vertices (all {box.dimension} dimensions{incl}) + {n_samples} Sobol "
        "samples; unsaturated loop"
    )


class _ReadingSolver:
    """The cutting-plane bisection of one reading (module docstring, items 2-4)."""

    def __init__(
        self,
        Az: np.ndarray,
        radius: np.ndarray,
        rate_hz: float,
        opts: SampledCertificateOptions,
        progress: Progress,
    ) -> None:
        self.Az, self.radius, self.rate = Az, radius, rate_hz
        self.opts, self.progress = opts, progress
        order = np.argsort(-radius, kind="stable")
        self.W: list[int] = [int(i) for i in order[: opts.working_set]]
        self._lmi: tuple[tuple[int, ...], _DiscreteLyapunovLMI] | None = None
        self.best_rho = math.inf
        self.best_P: np.ndarray | None = None
        self.best_r: np.ndarray | None = None
        self.log: list[dict[str, Any]] = []
        self.first_decay = 0.0

    def lmi(self) -> _DiscreteLyapunovLMI:
        key = tuple(self.W)
        if self._lmi is None or self._lmi[0] != key:
            self._lmi = (key, _DiscreteLyapunovLMI(self.Az[list(key)]))
        return self._lmi[1]

    def decide(self, sigma: float) -> str:
        """``feasible`` (a verified P at about this decay), ``infeasible`` (the SDP has no
        solution on the working set), or why neither could be decided."""
        rho = math.exp(-sigma / self.rate)
        tol = 1e-3 * (1.0 - rho)
        for _ in range(self.opts.max_rounds):
            status, P = self.lmi().solve(rho, self.opts.solver)
            entry: dict[str, Any] = {
                "target_decay_per_s": sigma,
                "working_set": len(self.W),
                "status": status,
                "verified_decay_per_s": None,
            }
            self.log.append(entry)
            if status in _INFEASIBLE:
                return "infeasible"
            if P is None:
                return f"solver status {status}"
            try:
                r = lyapunov_contraction(P, self.Az)
            except np.linalg.LinAlgError:
                return f"solver status {status}, P not positive definite"
            r_max = float(np.max(r))
            if r_max < 1.0:
                entry["verified_decay_per_s"] = -math.log(max(r_max, 1e-300)) * self.rate
                if r_max < self.best_rho:
                    self.best_rho, self.best_P, self.best_r = r_max, P, r
            violators = np.flatnonzero(r > rho + tol)
            if violators.size == 0:
                return "feasible"
            members = set(self.W)
            new = [int(i) for i in violators[np.argsort(-r[violators])] if int(i) not in members]
            if not new:
                return "inaccurate (the solver's P misses its own working set)"
            self.W += new[: self.opts.cuts_per_round]
            self.progress(
                f"    cutting planes: {violators.size} scenarios violate the target; working "
                f"set now {len(self.W)}"
            )
        return f"undecided after {self.opts.max_rounds} cutting-plane rounds"

    def run(self, desc: str = "certify: SDP steps") -> str:
        """Bisection on the decay rate; returns the first decision (plain stability). A bar
        ``desc`` on the progress counts the SDP steps (the first and each bisection; the
        steps a converged bisection leaves out count as done)."""
        steps = 1 + self.opts.max_bisections
        with counting(self.progress, steps, desc) as advance:
            r_eig = float(np.max(self.radius))
            hi = -math.log(r_eig) * self.rate
            self.first_decay = 1e-3 * hi
            first = self.decide(self.first_decay)
            advance()
            self.progress(f"  SDP at decay {self.first_decay:.4g} 1/s: {first}")
            if self.best_P is None:
                advance(steps - 1)
                return first
            lo = self.best_decay
            for k in range(self.opts.max_bisections):
                if hi - lo <= self.opts.rate_rtol * hi:
                    advance(self.opts.max_bisections - k)
                    break
                mid = 0.5 * (lo + hi)
                outcome = self.decide(mid)
                if outcome == "feasible":
                    lo = max(lo, self.best_decay)
                else:
                    hi = mid
                advance()
                self.progress(f"  decay bisection: [{lo:.5g}, {hi:.5g}] 1/s, last {outcome}")
        return first

    @property
    def best_decay(self) -> float:
        if self.best_P is None:
            return 0.0
        return -math.log(max(self.best_rho, 1e-300)) * self.rate


@dataclass(frozen=True)
class _Eigen:
    """The eigenvalue facts of one reading over the scenario set."""

    radius: np.ndarray
    """Spectral radius per scenario (S,) [-]."""
    poles: np.ndarray
    """Continuous-equivalent poles ln(lambda) rate_hz (S, m) [1/s]."""
    decay: float
    """-ln(max radius) rate_hz [1/s] (< 0: unstable)."""
    unstable: list[str]
    """Tags of the scenarios with spectral radius >= 1."""

    @classmethod
    def of(cls, A: np.ndarray, rate_hz: float, tags: list[str]) -> _Eigen:
        """From the closed-loop matrices ``A`` (S, m, m) at ``rate_hz`` [Hz]."""
        lam = np.linalg.eigvals(A)
        radius = np.max(np.abs(lam), axis=1)
        with np.errstate(divide="ignore"):
            poles = np.log(lam.astype(complex)) * rate_hz
        r_eig = float(np.max(radius))
        decay = -math.log(r_eig) * rate_hz if r_eig > 0 else math.inf
        unstable = [tags[i] for i in np.flatnonzero(radius >= 1.0)]
        return cls(radius=radius, poles=poles, decay=decay, unstable=unstable)


def _certify_reading(
    K: np.ndarray,
    scenarios: list[Scenario],
    tags: list[str],
    loop: LoopModel,
    nominal: Scenario,
    fresh: list[Scenario],
    opts: SampledCertificateOptions,
    progress: Progress,
) -> ReadingCertificate:
    """The certificate of one reading (``loop``): eigenvalues first, then the cutting-plane
    bisection in the nominal closed loop's modal coordinates, then the fresh scenarios."""
    A = sampled_closed_loop_matrices(K, discretise(scenarios, loop))
    eig = _Eigen.of(A, loop.rate_hz, tags)
    progress(
        f"certify: {loop.label}: {len(tags)} scenarios, max spectral radius "
        f"{float(np.max(eig.radius)):.6f} (eigenvalue bound {eig.decay:.4g} 1/s), "
        f"{len(eig.unstable)} unstable"
    )
    T = _modal_basis(sampled_closed_loop_matrices(K, discretise([nominal], loop))[0])
    Ti = np.linalg.inv(T)
    fresh_A = sampled_closed_loop_matrices(K, discretise(fresh, loop)) if fresh else None
    validation = _fresh_eigen_validation(fresh_A, opts)
    if eig.unstable:
        worst = int(np.argmax(eig.radius))
        message = (
            f"unstable at {len(eig.unstable)} of {len(tags)} checked scenarios by eigenvalues "
            f"(worst: {tags[worst]}, spectral radius {eig.radius[worst]:.6f}, growing at "
            f"{-eig.decay:.4g} 1/s); no Lyapunov function exists"
        )
        return _reading(loop, eig, "unstable", message, validation)
    what = f"the Lyapunov LMIs of the {loop.label}"
    mode = critical_mode(A, continuous_plants(scenarios, loop)[0], loop.rate_hz)
    pairs = _pair_test(Ti @ A @ T, eig.radius, eig.decay, loop.rate_hz, opts, what)
    diagnosis = _diagnosis(mode, pairs, tags)
    progress(f"  {mode.text()}; {len(pairs.failed)} of {pairs.pairs} pairs fail the pair test")
    if pairs.failed:
        message = (
            "stable at every checked point but no common quadratic Lyapunov function can "
            f"exist: {_pairs_text(pairs, mode)}; {mode.text()}"
        )
        return _reading(
            loop,
            eig,
            "no_common_lyapunov",
            message,
            validation,
            pairs=pairs,
            tags=tags,
            diagnosis=diagnosis,
        )
    solver = _ReadingSolver(Ti @ A @ T, eig.radius, loop.rate_hz, opts, progress)
    first = solver.run(f"certify [{loop.alpha_source}]: SDP steps")
    if solver.log:
        _raise_on_solver_failure(solver.log[0]["status"], opts.solver, what)
    if solver.best_P is None or solver.best_r is None:
        status, message = _uncertified_reason(solver, first, eig.decay, len(tags))
        message += f"; {mode.text()}"
        return _reading(
            loop, eig, status, message, validation, solver=solver, tags=tags, diagnosis=diagnosis
        )
    _check_against_eigenvalues(solver.best_r, eig.radius, tags)
    P = Ti.T @ solver.best_P @ Ti
    P = P / np.linalg.eigvalsh(0.5 * (P + P.T))[0]
    if fresh_A is not None:
        rf = lyapunov_contraction(solver.best_P, Ti @ fresh_A @ T)
        validation.update(_fresh_lyapunov_validation(rf, solver.best_rho, loop.rate_hz, opts))
    message = (
        f"common quadratic Lyapunov function, decay >= {solver.best_decay:.4g} 1/s (eigenvalue "
        f"bound {eig.decay:.4g} 1/s), verified on all {len(tags)} scenarios"
    )
    return _reading(
        loop,
        eig,
        "certified",
        message,
        validation,
        solver=solver,
        tags=tags,
        P=P,
        diagnosis=diagnosis,
    )


def _pair_test(
    Az: np.ndarray,
    radius: np.ndarray,
    eigen_decay: float,
    rate_hz: float,
    opts: SampledCertificateOptions,
    what: str,
) -> PairTest:
    """The pair test (:func:`pair_test`) of the ``opts.working_set`` slowest scenarios at the
    first SDP's target (1e-3 of the eigenvalue bound); a solver failure raises."""
    rho = math.exp(-1e-3 * eigen_decay / rate_hz)
    pairs = pair_test(
        Az,
        radius,
        rho,
        lambda As, r: _DiscreteLyapunovLMI(As).solve(r, opts.solver)[0],
        n=opts.working_set,
        infeasible=_INFEASIBLE,
        feasible=_ACCEPT,
        stop=lambda status: status.startswith("solver_error"),
    )
    if pairs.log:
        _raise_on_solver_failure(pairs.log[-1]["status"], opts.solver, what)
    return pairs


def _pairs_text(pairs: PairTest, mode: CriticalMode) -> str:
    """'26 of the 28 pairs of the 8 slowest scenarios admit none (e.g. ... at 75.1 Hz and
    ... at 68.2 Hz)'."""
    i, j = pairs.failed[0]
    f = mode.scenario_freq_hz
    return (
        f"{len(pairs.failed)} of the {pairs.pairs} pairs of the {len(pairs.scenarios)} slowest "
        f"scenarios admit none (e.g. the mode at {f[i]:.2f} Hz and at {f[j]:.2f} Hz)"
    )


def _diagnosis(mode: CriticalMode, pairs: PairTest, tags: list[str]) -> dict[str, Any]:
    """The ``diagnosis`` block of a reading in ``certificate.json``."""
    f = mode.scenario_freq_hz

    def named(i: int) -> dict[str, Any]:
        return {"scenario": tags[i], "mode_freq_hz": float(f[i])}

    return {
        "critical_mode": {**mode.document(), "slowest_scenario": tags[mode.worst]},
        "pair_test": {
            "what": "pairs of the slowest scenarios without a common P > 0, A_i^T P A_i <= "
            "rho^2 P (a necessary condition of the certificate)",
            "target_contraction": pairs.log[0]["target_contraction"] if pairs.log else None,
            "scenarios": [named(i) for i in pairs.scenarios],
            "pairs": pairs.pairs,
            "failed": [[named(i), named(j)] for i, j in pairs.failed],
            "undecided": [[named(i), named(j)] for i, j in pairs.undecided],
        },
    }


def _reading(
    loop: LoopModel,
    eig: _Eigen,
    status: str,
    message: str,
    validation: dict[str, Any],
    *,
    solver: _ReadingSolver | None = None,
    tags: list[str] | None = None,
    P: np.ndarray | None = None,
    pairs: PairTest | None = None,
    diagnosis: dict[str, Any] | None = None,
) -> ReadingCertificate:
    """A reading's certificate: with ``P`` (on the loop state) certified by ``solver``'s best
    contraction, else without a Lyapunov function (every fresh scenario then uncovered). A
    failed pair test (``pairs``) gives the working set (its first failed pair) and the log."""
    working = [tags[i] for i in solver.W] if solver is not None and tags else []
    log = solver.log if solver is not None else []
    if pairs is not None and tags:
        working = [tags[i] for i in pairs.failed[0]] if pairs.failed else []
        log = pairs.log
    if P is None and validation["samples"]:
        validation = {**validation, "not_covered": validation["samples"], "not_covered_bound": 1.0}
    return ReadingCertificate(
        loop=loop,
        status=status,
        message=message,
        decay_rate=solver.best_decay if solver is not None and P is not None else 0.0,
        contraction=solver.best_rho if solver is not None and P is not None else math.nan,
        eigen_radius=eig.radius,
        eigen_decay=eig.decay,
        unstable=eig.unstable,
        P=P,
        working_set=working,
        validation=validation,
        lmi_log=log,
        poles=eig.poles,
        diagnosis=diagnosis or {},
    )


def _uncertified_reason(
    solver: _ReadingSolver, first: str, eigen_decay: float, n_scenarios: int
) -> tuple[str, str]:
    """(status, message) of a stable reading without a verified Lyapunov function."""
    slowest = f"slowest eigenvalue decay {eigen_decay:.4g} 1/s"
    if first == "infeasible":
        return "no_common_lyapunov", (
            "stable at every checked point but no common quadratic Lyapunov function "
            f"({slowest}; none with decay >= {solver.first_decay:.3g} 1/s: the SDP is "
            f"infeasible already on {len(solver.W)} of the {n_scenarios} scenarios)"
        )
    return "not_found", (
        "stable at every checked point but no common quadratic Lyapunov function was "
        f"found ({slowest}; {first})"
    )


def _check_against_eigenvalues(r: np.ndarray, radius: np.ndarray, tags: list[str]) -> None:
    """The eigenvalues re-check every answer: a verified contraction is never below the
    spectral radius (:class:`SolverError` otherwise)."""
    if np.any(r < radius * (1.0 - 1e-9) - 1e-12):
        i = int(np.argmax(radius - r))
        raise SolverError(
            f"certify: the verified contraction {r[i]:.9f} of {tags[i]} is below its spectral "
            f"radius {radius[i]:.9f}: inconsistent numerics, no certificate is claimed"
        )


def _fresh_eigen_validation(
    fresh_A: np.ndarray | None, opts: SampledCertificateOptions
) -> dict[str, Any]:
    """The fresh iid scenarios (closed loops ``fresh_A``) by eigenvalues: how many are
    unstable, with the Clopper-Pearson bound."""
    if fresh_A is None:
        return {"samples": 0}
    n = fresh_A.shape[0]
    rv = spectral_radius_of(fresh_A)
    n_unst = int(np.count_nonzero(rv >= 1.0))
    return {
        "samples": n,
        "seed": opts.validation_seed,
        "sampling": "iid uniform on the box (every dimension)",
        "unstable": n_unst,
        "unstable_bound": violation_bound(n_unst, n, opts.confidence),
        "max_spectral_radius": float(np.max(rv)),
        "confidence": opts.confidence,
    }


def _fresh_lyapunov_validation(
    rf: np.ndarray, rho: float, rate_hz: float, opts: SampledCertificateOptions
) -> dict[str, Any]:
    """The fresh scenarios against the certified P (their contractions ``rf``): not covered
    (rf >= 1), slower than the certified contraction ``rho``, and the worst decay [1/s]."""
    not_cov = int(np.count_nonzero(rf >= 1.0))
    worst = float(np.max(rf))
    return {
        "not_covered": not_cov,
        "not_covered_bound": violation_bound(not_cov, rf.size, opts.confidence),
        "below_certified_rate": int(np.count_nonzero(rf > rho)),
        "worst_verified_decay_per_s": -math.log(worst) * rate_hz if worst < 1.0 else None,
    }


def spectral_radius_of(A: np.ndarray) -> np.ndarray:
    """Spectral radius of every matrix of a stack (S, m, m) [-]."""
    return np.max(np.abs(np.linalg.eigvals(A)), axis=1)


def certify_sampled(
    K: np.ndarray,
    box: UncertaintyBox,
    *,
    loop: LoopModel | None = None,
    options: SampledCertificateOptions | None = None,
    nominal: FlexibleLinkParams | None = None,
    progress: Progress = lambda _: None,
) -> SampledCertificate:
    """Certify the gain row ``K`` on the sampled N-mode loop over ``box``, for every alpha
    reading of ``options.readings`` (module docstring, "The sampled loop").

    Parameters
    ----------
    K : ndarray, (4,)
        Gain row on e = [alpha, theta_error, alpha_dot, theta_dot] [V/rad, V s/rad].
    box : UncertaintyBox
        Its vertices (every dimension) and Sobol samples are the scenario set.
    loop : LoopModel
        The loop (default :class:`LoopModel()`); its ``alpha_source`` is replaced by each
        reading.
    options : SampledCertificateOptions
    nominal : FlexibleLinkParams
        The nominal plant (default ``box.nominal``): its closed loop gives the LMIs'
        coordinates.

    Raises
    ------
    ConfigError
        Bad ``K``, ``loop`` or ``options``.
    SolverError
        cvxpy's solver fails on a reading's first SDP, or the numerics are inconsistent.
    """
    t0 = time.perf_counter()
    opts = options or SampledCertificateOptions()
    if not isinstance(opts, SampledCertificateOptions):
        raise ConfigError(f"options: expected SampledCertificateOptions, got {type(opts).__name__}")
    opts.require_memory()
    loop = LoopModel() if loop is None else loop
    if not isinstance(loop, LoopModel):
        raise ConfigError(f"loop: expected a LoopModel, got {type(loop).__name__}")
    K = finite_array("K", np.ravel(K), shape=(4,))
    scenarios, tags = sampled_scenario_set(
        box, vertices=opts.vertices, samples=opts.samples, seed=opts.seed
    )
    n_vert = 2**box.dimension if opts.vertices else 0
    fresh: list[Scenario] = []
    if opts.validation_samples:
        U = iid_unit_samples(box.dimension, opts.validation_samples, opts.validation_seed)
        fresh = box.scenarios_at_unit(U)
    nom = nominal_scenario(nominal or box.nominal)
    progress(
        f"certify: sampled loop, {len(tags)} scenarios ({n_vert} vertices + {opts.samples} "
        f"samples) x {len(opts.readings)} alpha readings, solver {opts.solver}"
    )
    readings = tuple(
        _certify_reading(K, scenarios, tags, loop.reading(src), nom, fresh, opts, progress)
        for src in opts.readings
    )
    covered = _coverage(box, n_vert, opts.samples)
    box_doc = {"intervals": box.to_spec(), "vertex_bits": [iv.name for iv in box.intervals]}
    return SampledCertificate(
        certified=all(r.certified for r in readings),
        verdict=_sampled_verdict(readings, covered),
        readings=readings,
        tags=tags,
        n_vertices=n_vert,
        n_samples=opts.samples,
        box=box_doc,
        K=K,
        solver=opts.solver,
        time_s=time.perf_counter() - t0,
        coverage=covered,
    )


def _sampled_verdict(readings: tuple[ReadingCertificate, ...], covered: str) -> str:
    """The verdict line: the loops' joint name, each reading's decay rate or reason, and
    what was checked (``covered``)."""
    joint = joint_label([r.loop for r in readings])
    if all(r.certified for r in readings):
        rates = ", ".join(f"{r.loop.alpha_source} {r.decay_rate:.4g}" for r in readings)
        return (
            f"CERTIFIED on the {joint}: decay >= {min(r.decay_rate for r in readings):.4g} "
            f"1/s ({rates} 1/s; a common quadratic Lyapunov function per reading, verified "
            f"on {covered})"
        )
    messages = [r.message for r in readings]
    if len(readings) > 1 and len(set(messages)) == 1:
        reasons = f"{'both' if len(readings) == 2 else 'all'} readings: {messages[0]}"
    else:
        reasons = "; ".join(f"{r.loop.alpha_source}: {r.message}" for r in readings)
    return f"NOT CERTIFIED on the {joint}: {reasons} (checked: {covered})"


def write_sampled_certificate(cert: SampledCertificate, out: Path) -> list[str]:
    """Write ``certificate.json``, ``certificate.md`` and ``certificate_poles.png``."""
    from plant._io import atomic_write_json, atomic_write_text
    from tuner.plots.common import save_figure

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "certificate.json", cert.document())
    atomic_write_text(
        out / "certificate.md", "# Robustness certificate\n\n" + cert.markdown() + "\n"
    )
    save_figure(plot_sampled_poles(cert), out / "certificate_poles.png")
    return ["certificate.json", "certificate.md", "certificate_poles.png"]
