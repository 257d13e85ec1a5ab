"""The sampled-loop certificate (:func:`certify_sampled`, the default of ``cltune certify``).

The sampled N-mode loop is the loop that runs on the rig, :mod:`tuner.sim.sampled_loop`
(exact ZOH, derivative filters, alpha from the strain gauge *and*, separately, from the tip
angle).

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
   the bisection of :func:`~tuner.analysis.certificate.lmi.bisect_decay_rate` on sigma in
   (0, sigma_eig], sigma_eig = -ln(max_i rho_i) rate_hz (no quadratic certificate can beat
   the slowest eigenvalue).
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

Before the bisection, the pair test of the ``working_set`` slowest scenarios
(:mod:`tuner.analysis.certificate.diagnosis`) may already prove that no common quadratic
Lyapunov function exists.

Physics of the outcome: lightly damped link modes (0.5-2 %) whose frequencies move with
K_st, m_link, L_link have no common quadratic Lyapunov function (already a single 1.25 %
damped oscillator whose frequency varies by a factor 1.24, the K_st range of the default
box, has none; with 20 % damping it has one: tests/test_certificate.py), so over the
default box the verdict for stable gains is "stable at every checked point but no common
quadratic Lyapunov function", exit 3. A box whose dimensions do not move the mode
frequencies (motor, friction, modal damping, gauge gain) can be certified.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.errors import ConfigError, SolverError
from plant.parameters import FlexibleLinkParams
from plant.uncertainty import Scenario, UncertaintyBox
from plant.validation import finite_array
from tuner.analysis.certificate.checks import lyapunov_contraction, spectral_radius_of
from tuner.analysis.certificate.diagnosis import CriticalMode, PairTest, critical_mode, pair_test
from tuner.analysis.certificate.lmi import (
    ACCEPT,
    INFEASIBLE,
    DiscreteLyapunovLMI,
    bisect_decay_rate,
    raise_on_solver_failure,
)
from tuner.analysis.certificate.options import Progress, SampledCertificateOptions
from tuner.analysis.certificate.report import (
    ReadingCertificate,
    SampledCertificate,
    coverage_text,
    diagnosis_document,
    pairs_text,
    sampled_verdict,
)
from tuner.analysis.certificate.scenarios import FreshSet, no_fresh_samples, sampled_scenario_set
from tuner.sim.sampled_loop import (
    LoopModel,
    closed_loop_matrices,
    continuous_plants,
    discretise,
    nominal_scenario,
)

__all__ = ["certify_sampled"]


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
    reading of ``options.readings`` (module docstring).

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
    opts, loop, K = _checked(options, loop, K)
    scenarios, tags = sampled_scenario_set(
        box, vertices=opts.vertices, samples=opts.samples, seed=opts.seed
    )
    n_vert = 2**box.dimension if opts.vertices else 0
    fresh = FreshSet.draw(box, opts)
    sets = _Sets(scenarios, tags, nominal_scenario(nominal or box.nominal), fresh)
    progress(
        f"certify: sampled loop, {len(tags)} scenarios ({n_vert} vertices + {opts.samples} "
        f"samples) x {len(opts.readings)} alpha readings, solver {opts.solver}"
    )
    readings = tuple(
        _certify_reading(K, sets, loop.reading(src), opts, progress) for src in opts.readings
    )
    covered = coverage_text(box, n_vert, opts.samples)
    return SampledCertificate(
        certified=all(r.certified for r in readings),
        verdict=sampled_verdict(readings, covered),
        readings=readings,
        tags=tags,
        n_vertices=n_vert,
        n_samples=opts.samples,
        box={"intervals": box.to_spec(), "vertex_bits": [iv.name for iv in box.intervals]},
        K=K,
        solver=opts.solver,
        time_s=time.perf_counter() - t0,
        coverage=covered,
    )


def _checked(
    options: SampledCertificateOptions | None, loop: LoopModel | None, K: np.ndarray
) -> tuple[SampledCertificateOptions, LoopModel, np.ndarray]:
    """The arguments of :func:`certify_sampled` checked (defaults filled in), the options'
    memory need first (:class:`ConfigError` otherwise)."""
    opts = options or SampledCertificateOptions()
    if not isinstance(opts, SampledCertificateOptions):
        raise ConfigError(f"options: expected SampledCertificateOptions, got {type(opts).__name__}")
    opts.require_memory()
    loop = LoopModel() if loop is None else loop
    if not isinstance(loop, LoopModel):
        raise ConfigError(f"loop: expected a LoopModel, got {type(loop).__name__}")
    return opts, loop, finite_array("K", np.ravel(K), shape=(4,))


class _Sets:
    """The scenarios every reading is certified on: the scenario set with its tags, the
    nominal scenario (the LMIs' coordinates) and the fresh iid set (or ``None``)."""

    def __init__(
        self,
        scenarios: list[Scenario],
        tags: list[str],
        nominal: Scenario,
        fresh: FreshSet | None,
    ) -> None:
        self.scenarios, self.tags, self.nominal, self.fresh = scenarios, tags, nominal, fresh
        self.fresh_scenarios = fresh.scenarios() if fresh is not None else []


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


class _ReadingSolver:
    """The cutting-plane decisions of one reading and its bisection (module docstring,
    items 2-4): a :class:`~tuner.analysis.certificate.lmi.DecayProblem`."""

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
        self._lmi: tuple[tuple[int, ...], DiscreteLyapunovLMI] | None = None
        self.best_rho = math.inf
        self.best_P: np.ndarray | None = None
        self.best_r: np.ndarray | None = None
        self.log: list[dict[str, Any]] = []
        self.first_decay = 0.0

    def lmi(self) -> DiscreteLyapunovLMI:
        """The SDP of the current working set (built again when it grew)."""
        key = tuple(self.W)
        if self._lmi is None or self._lmi[0] != key:
            self._lmi = (key, DiscreteLyapunovLMI(self.Az[list(key)]))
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
            if status in INFEASIBLE:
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

    def attempt(self, target: float) -> tuple[bool, str]:
        """:meth:`decide` at ``target`` [1/s]: (feasible, the decision)."""
        outcome = self.decide(target)
        return outcome == "feasible", outcome

    def run(self, desc: str = "certify: SDP steps") -> str:
        """The bisection (:func:`~tuner.analysis.certificate.lmi.bisect_decay_rate`) from
        1e-3 of the eigenvalue bound to it; returns the first decision (plain stability).
        Only verified decay rates move the bracket's lower end."""
        hi = -math.log(float(np.max(self.radius))) * self.rate
        self.first_decay = 1e-3 * hi
        return bisect_decay_rate(
            self,
            self.first_decay,
            hi,
            rtol=self.opts.rate_rtol,
            steps=self.opts.max_bisections,
            trust_target=False,
            progress=self.progress,
            desc=desc,
            unit=" 1/s",
        )

    @property
    def best_decay(self) -> float:
        """The decay rate of the best verified P [1/s] (0 if none)."""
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
    sets: _Sets,
    loop: LoopModel,
    opts: SampledCertificateOptions,
    progress: Progress,
) -> ReadingCertificate:
    """The certificate of one reading (``loop``): eigenvalues first, then the pair test and
    the cutting-plane bisection in the nominal closed loop's modal coordinates, then the
    fresh scenarios."""
    tags = sets.tags
    A = closed_loop_matrices(K, discretise(sets.scenarios, loop))
    eig = _Eigen.of(A, loop.rate_hz, tags)
    progress(
        f"certify: {loop.label}: {len(tags)} scenarios, max spectral radius "
        f"{float(np.max(eig.radius)):.6f} (eigenvalue bound {eig.decay:.4g} 1/s), "
        f"{len(eig.unstable)} unstable"
    )
    T = _modal_basis(closed_loop_matrices(K, discretise([sets.nominal], loop))[0])
    Ti = np.linalg.inv(T)
    fresh_A = (
        closed_loop_matrices(K, discretise(sets.fresh_scenarios, loop)) if sets.fresh else None
    )
    validation = _fresh_eigen_validation(sets.fresh, fresh_A)
    if eig.unstable:
        worst = int(np.argmax(eig.radius))
        message = (
            f"unstable at {len(eig.unstable)} of {len(tags)} checked scenarios by eigenvalues "
            f"(worst: {tags[worst]}, spectral radius {eig.radius[worst]:.6f}, growing at "
            f"{-eig.decay:.4g} 1/s); no Lyapunov function exists"
        )
        return _reading(loop, eig, "unstable", message, validation)
    what = f"the Lyapunov LMIs of the {loop.label}"
    mode = critical_mode(A, continuous_plants(sets.scenarios, loop)[0], loop.rate_hz)
    pairs = _pair_test(Ti @ A @ T, eig.radius, eig.decay, loop.rate_hz, opts, what)
    diagnosis = diagnosis_document(mode, pairs, tags)
    progress(f"  {mode.text()}; {len(pairs.failed)} of {pairs.pairs} pairs fail the pair test")
    if pairs.failed:
        message = (
            "stable at every checked point but no common quadratic Lyapunov function can "
            f"exist: {pairs_text(pairs, mode)}; {mode.text()}"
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
    fresh_Az = None if fresh_A is None else Ti @ fresh_A @ T
    solver = _ReadingSolver(Ti @ A @ T, eig.radius, loop.rate_hz, opts, progress)
    first = solver.run(f"certify [{loop.alpha_source}]: SDP steps")
    if solver.log:
        raise_on_solver_failure(solver.log[0]["status"], opts.solver, what)
    return _bisected_reading(
        solver, first, Ti, eig, loop, sets, fresh_Az, validation, mode, diagnosis
    )


def _bisected_reading(
    solver: _ReadingSolver,
    first: str,
    Ti: np.ndarray,
    eig: _Eigen,
    loop: LoopModel,
    sets: _Sets,
    fresh_Az: np.ndarray | None,
    validation: dict[str, Any],
    mode: CriticalMode,
    diagnosis: dict[str, Any],
) -> ReadingCertificate:
    """The reading's certificate after the bisection of ``solver`` (modal coordinates
    z = Ti xi): its best verified P on the loop state, checked against the eigenvalues and
    on the fresh closed loops ``fresh_Az`` (modal), or why there is none."""
    tags = sets.tags
    if solver.best_P is None or solver.best_r is None:
        status, message = _uncertified_reason(solver, first, eig.decay, len(tags))
        message += f"; {mode.text()}"
        return _reading(
            loop, eig, status, message, validation, solver=solver, tags=tags, diagnosis=diagnosis
        )
    _check_against_eigenvalues(solver.best_r, eig.radius, tags)
    P = Ti.T @ solver.best_P @ Ti
    P = P / np.linalg.eigvalsh(0.5 * (P + P.T))[0]
    if fresh_Az is not None and sets.fresh is not None:
        rf = lyapunov_contraction(solver.best_P, fresh_Az)
        validation = {**validation, **_fresh_lyapunov_validation(rf, solver, sets.fresh)}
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
        lambda As, r: DiscreteLyapunovLMI(As).solve(r, opts.solver)[0],
        n=opts.working_set,
        infeasible=INFEASIBLE,
        feasible=ACCEPT,
        stop=lambda status: status.startswith("solver_error"),
    )
    if pairs.log:
        raise_on_solver_failure(pairs.log[-1]["status"], opts.solver, what)
    return pairs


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
    contraction, else without a Lyapunov function (the fresh scenarios stay uncovered). A
    failed pair test (``pairs``) gives the working set (its first failed pair) and the log."""
    working = [tags[i] for i in solver.W] if solver is not None and tags else []
    log = solver.log if solver is not None else []
    if pairs is not None and tags:
        working = [tags[i] for i in pairs.failed[0]] if pairs.failed else []
        log = pairs.log
    certified = solver is not None and P is not None
    return ReadingCertificate(
        loop=loop,
        status=status,
        message=message,
        decay_rate=solver.best_decay if certified else 0.0,
        contraction=solver.best_rho if certified else math.nan,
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


def _fresh_eigen_validation(fresh: FreshSet | None, fresh_A: np.ndarray | None) -> dict[str, Any]:
    """The fresh iid scenarios (closed loops ``fresh_A``) by eigenvalues: how many are
    unstable, with the Clopper-Pearson bound; every one counts as not covered until a
    certified P covers it (:func:`_fresh_lyapunov_validation`)."""
    if fresh is None or fresh_A is None:
        return no_fresh_samples()
    rv = spectral_radius_of(fresh_A)
    return {
        **fresh.head("iid uniform on the box (every dimension)"),
        **fresh.tally("unstable", rv >= 1.0),
        "max_spectral_radius": float(np.max(rv)),
        "confidence": fresh.confidence,
        **fresh.tally("not_covered", None),
    }


def _fresh_lyapunov_validation(
    rf: np.ndarray, solver: _ReadingSolver, fresh: FreshSet
) -> dict[str, Any]:
    """The fresh scenarios against the certified P (their contractions ``rf``): not covered
    (rf >= 1), slower than the certified contraction, and the worst decay [1/s]."""
    worst = float(np.max(rf))
    return {
        **fresh.tally("not_covered", rf >= 1.0),
        "below_certified_rate": int(np.count_nonzero(rf > solver.best_rho)),
        "worst_verified_decay_per_s": -math.log(worst) * solver.rate if worst < 1.0 else None,
    }
