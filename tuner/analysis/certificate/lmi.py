"""The LMI core of both certificates: the cvxpy SDPs and the one bisection on the decay rate.

This is the only module of the package that imports cvxpy.

- :class:`LyapunovLMI`: A^T P + P A <= -2 alpha P over a stack of continuous closed loops
  (the design model), alpha a DPP parameter.
- :class:`DiscreteLyapunovLMI`: A^T P A <= rho^2 P over a stack of sampled closed loops
  (a working set of the sampled loop), rho^2 a DPP parameter.
- :func:`roa_ellipsoid`: the Hu-Lin invariant ellipsoid of the clamped design-model loop.
- :func:`bisect_decay_rate`: the bisection both certificates run on a
  :class:`DecayProblem` (an SDP decision at a target decay rate, with its best verified
  rate so far).

No solver status is taken on trust: every P the solvers return is checked with numpy
(:mod:`tuner.analysis.certificate.checks`) and only the verified rate is used.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Protocol

import cvxpy as cp
import numpy as np

from plant.errors import SolverError
from tuner.analysis.certificate.checks import decay_rate_of
from tuner.analysis.certificate.options import Progress
from tuner.progress import counting

__all__ = [
    "ACCEPT",
    "INFEASIBLE",
    "DecayProblem",
    "DiscreteLyapunovLMI",
    "LyapunovLMI",
    "bisect_decay_rate",
    "raise_on_solver_failure",
    "roa_ellipsoid",
    "solve",
]

ACCEPT: tuple[str, ...] = (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)
"""cvxpy statuses whose answer is checked (and then possibly used)."""
INFEASIBLE: tuple[str, ...] = (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE)
"""cvxpy statuses that say the LMIs have no solution."""


def solve(prob: cp.Problem, solver: str) -> str:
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


def raise_on_solver_failure(status: str, solver: str, what: str) -> None:
    """:class:`SolverError` unless ``status`` (of the first SDP on ``what``) is optimal or
    infeasible: a solver failure never yields a verdict."""
    if status in ACCEPT + INFEASIBLE:
        return
    other = "SCS" if solver == "CLARABEL" else "CLARABEL"
    raise SolverError(
        f"certify: cvxpy/{solver} failed on {what} (status: {status}); no certificate is "
        f"claimed; try the other solver (certificate.solver = {other})"
    )


# --------------------------------------------------------------------------- bisection
class DecayProblem(Protocol):
    """What :func:`bisect_decay_rate` bisects: an SDP decision at a target decay rate."""

    def attempt(self, target: float) -> tuple[bool, str]:
        """(feasible at ``target``, the outcome in words)."""
        ...

    @property
    def best_decay(self) -> float:
        """The best verified decay rate so far (<= 0: none)."""
        ...


def bisect_decay_rate(
    problem: DecayProblem,
    first: float,
    hi: float,
    *,
    rtol: float,
    steps: int,
    trust_target: bool,
    progress: Progress,
    desc: str,
    unit: str,
) -> str:
    """The bisection of both certificates on the decay rate; returns the first outcome.

    The first SDP at the small target ``first`` decides plain stability: without a
    verified rate > 0 there is nothing to bisect. Then the bracket [best verified, ``hi``]
    (``hi``: the eigenvalue bound, no quadratic certificate beats it) is halved until its
    width is ``rtol * hi`` or ``steps`` SDPs were solved. A feasible target raises the lower
    end to the best verified rate, and with ``trust_target`` to the target itself (the
    solver's verdict steers, only verified rates are reported); an infeasible one lowers
    ``hi``; the lower end never passes ``hi``. A bar ``desc`` on ``progress`` counts the SDP
    steps (those a converged bisection leaves out count as done); ``unit`` follows each
    rate in the progress lines.
    """
    with counting(progress, 1 + steps, desc) as advance:
        first_outcome = problem.attempt(first)[1]
        advance()
        progress(f"  SDP at decay {first:.4g}{unit}: {first_outcome}")
        if not problem.best_decay > 0:
            advance(steps)
            return first_outcome
        lo = problem.best_decay
        for k in range(steps):
            if hi - lo <= rtol * hi:
                advance(steps - k)
                break
            mid = 0.5 * (lo + hi)
            feasible, outcome = problem.attempt(mid)
            if feasible:
                new = max(lo, problem.best_decay, mid if trust_target else lo)
                lo = new if new < hi else lo
            else:
                hi = mid
            advance()
            progress(f"  decay bisection: [{lo:.5g}, {hi:.5g}]{unit}, last {outcome}")
    return first_outcome


# --------------------------------------------------------------------------- SDPs
class LyapunovLMI:
    """A^T P + P A + 2 alpha P <= 0 for all (scaled) A_i, P >= I; alpha a DPP parameter.

    A :class:`DecayProblem`: :meth:`attempt` solves at a target alpha and keeps the best
    verified rate and its P; :attr:`log` has every solve.
    """

    def __init__(self, As: np.ndarray, solver: str) -> None:
        self.P = cp.Variable((4, 4), symmetric=True)
        self.alpha = cp.Parameter(nonneg=True)
        cons = [self.P >> np.eye(4)]
        for A in As:
            M = A.T @ self.P + self.P @ A + 2 * self.alpha * self.P
            cons.append(0.5 * (M + M.T) << 0)
        # least trace: a bounded, well-conditioned P among the feasible ones
        self.problem = cp.Problem(cp.Minimize(cp.trace(self.P)), cons)
        self.As, self.solver = As, solver
        self.best_rate = -math.inf
        self.best_P: np.ndarray | None = None
        self.log: list[dict[str, Any]] = []

    def try_rate(self, alpha: float) -> tuple[str, float, np.ndarray | None]:
        """(status, verified decay rate of the returned P (-inf if none), P)."""
        self.alpha.value = alpha
        status = solve(self.problem, self.solver)
        P = self.P.value
        if status not in ACCEPT or P is None or not np.all(np.isfinite(P)):
            return status, -math.inf, None
        try:
            rate = float(np.min(decay_rate_of(P, self.As)))
        except np.linalg.LinAlgError:
            return status + " (P not positive definite)", -math.inf, None
        return status, rate, P

    def attempt(self, target: float) -> tuple[bool, str]:
        """Solve at ``target``; feasible when the returned P verifies a rate > 0."""
        status, rate, P = self.try_rate(target)
        self.log.append({"alpha_scaled": target, "status": status, "verified_scaled": rate})
        if P is not None and rate > self.best_rate:
            self.best_rate, self.best_P = rate, P
        return P is not None and rate > 0, status

    @property
    def best_decay(self) -> float:
        """The best verified rate (scaled units; -inf if none)."""
        return self.best_rate


class DiscreteLyapunovLMI:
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
        status = solve(self.problem, solver)
        P = self.P.value
        if status not in ACCEPT or P is None or not np.all(np.isfinite(P)):
            return status, None
        return status, 0.5 * (P + P.T)


def roa_ellipsoid(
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
    status = solve(prob, solver)
    if status not in ACCEPT or Q.value is None or Y.value is None:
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
