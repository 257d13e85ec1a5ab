"""Why the sampled-loop certificate cannot exist, in numbers (used by
:mod:`tuner.analysis.certificate.sampled`).

Two cheap facts, computed before the cutting-plane bisection:

1. **The critical mode.** The closed-loop pole of largest modulus of the slowest scenario
   (largest spectral radius) is matched to a link mode by frequency: the open-loop flexible
   pairs of the continuous plant, sorted by frequency, are link modes 1..N. Over every
   scenario, the closed-loop pole nearest to that scenario's open-loop mode j gives the
   mode's frequency range over the box [Hz], its worst closed-loop damping ratio and the
   largest spectral radius (of the slowest scenario).
2. **The pair test** (a necessary condition). A common quadratic Lyapunov function of the
   scenario set is one of every pair of its scenarios, so a pair of scenarios whose closed
   loops admit no common P > 0 with A_i^T P A_i <= rho^2 P proves that none exists: the
   certificate stops at once, naming the pairs. Only the ``n`` slowest scenarios are
   paired (n (n - 1) / 2 SDPs of two LMIs each); lightly damped modes whose frequency moves
   over the box fail it (one 2 x 2 oscillator at two frequencies already does:
   tests/test_certificate_diagnosis.py).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["CriticalMode", "PairTest", "critical_mode", "pair_test"]


@dataclass(frozen=True)
class CriticalMode:
    """The slowest closed-loop mode over a scenario set.

    Attributes
    ----------
    link_mode : int
        Which link mode (1 = lowest open-loop flexible frequency) the slowest pole belongs to.
    freq_hz : tuple of float
        (min, max) frequency of that mode's closed-loop pole over the scenarios [Hz].
    damping_min : float
        Its smallest closed-loop damping ratio over the scenarios [-].
    open_loop_damping_min : float
        Smallest open-loop damping ratio of the same link mode over the scenarios [-].
    spectral_radius : float
        Largest spectral radius over the scenarios [-].
    worst : int
        Index of the slowest scenario.
    scenario_freq_hz : ndarray, (S,)
        The mode's closed-loop frequency in every scenario [Hz].
    """

    link_mode: int
    freq_hz: tuple[float, float]
    damping_min: float
    open_loop_damping_min: float
    spectral_radius: float
    worst: int
    scenario_freq_hz: np.ndarray

    def text(self) -> str:
        """One phrase, e.g. 'critical mode: link mode 3, 65.1-75.0 Hz over the box, ...'."""
        lo, hi = self.freq_hz
        return (
            f"critical mode: link mode {self.link_mode}, {lo:.1f}-{hi:.1f} Hz over the checked "
            f"scenarios, closed-loop damping down to {100 * self.damping_min:.3g} % "
            f"(open loop >= {100 * self.open_loop_damping_min:.3g} %), spectral radius "
            f"{self.spectral_radius:.6f}"
        )

    def document(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {
            "link_mode": self.link_mode,
            "freq_hz_min": self.freq_hz[0],
            "freq_hz_max": self.freq_hz[1],
            "closed_loop_damping_min": self.damping_min,
            "open_loop_damping_min": self.open_loop_damping_min,
            "max_spectral_radius": self.spectral_radius,
        }


def _flexible_poles(A: np.ndarray) -> np.ndarray:
    """Upper-half-plane oscillatory eigenvalues of each continuous A (S, n, n), sorted by
    frequency, shape (S, N); the rigid-body (real) poles are left out."""
    lam = np.linalg.eigvals(A)
    out = []
    for row in lam:
        osc = row[row.imag > 1e-9 * np.maximum(1.0, np.abs(row))]
        out.append(osc[np.argsort(np.abs(osc))])
    n = min(len(r) for r in out)
    return np.array([r[:n] for r in out])


def _damping(s: np.ndarray) -> np.ndarray:
    return -s.real / np.maximum(np.abs(s), 1e-300)


def critical_mode(A_cl: np.ndarray, A_open: np.ndarray, rate_hz: float) -> CriticalMode:
    """The slowest closed-loop mode of the sampled closed loops ``A_cl`` (S, m, m) at
    ``rate_hz`` [Hz], matched to a link mode of the continuous open-loop plants ``A_open``
    (S, n, n) of the same scenarios (module docstring, item 1)."""
    lam = np.linalg.eigvals(A_cl)
    radius = np.max(np.abs(lam), axis=1)
    with np.errstate(divide="ignore"):
        s_cl = np.log(lam.astype(complex)) * rate_hz
    s_cl = np.where(s_cl.imag < 0, np.conj(s_cl), s_cl)  # the upper member of each pair
    s_ol = _flexible_poles(A_open)
    worst = int(np.argmax(radius))
    s_star = s_cl[worst, int(np.argmax(np.abs(lam[worst])))]
    mode = int(np.argmin(np.abs(np.abs(s_ol[worst]) - abs(s_star.imag))))
    # per scenario: the closed-loop pole nearest the open-loop pole of that link mode
    near = np.argmin(np.abs(s_cl - s_ol[:, mode, None]), axis=1)
    s_mode = s_cl[np.arange(len(near)), near]
    f = s_mode.imag / (2 * math.pi)
    return CriticalMode(
        link_mode=mode + 1,
        freq_hz=(float(f.min()), float(f.max())),
        damping_min=float(np.min(_damping(s_mode))),
        open_loop_damping_min=float(np.min(_damping(s_ol[:, mode]))),
        spectral_radius=float(radius[worst]),
        worst=worst,
        scenario_freq_hz=f,
    )


@dataclass(frozen=True)
class PairTest:
    """Outcome of :func:`pair_test`.

    Attributes
    ----------
    scenarios : list of int
        The scenarios paired (slowest first).
    failed : list of (int, int)
        Pairs without a common quadratic Lyapunov function (the SDP is infeasible).
    undecided : list of (int, int)
        Pairs whose SDP status was neither feasible nor infeasible.
    log : list of dict
        Every pair SDP: the pair, its status.
    """

    scenarios: list[int]
    failed: list[tuple[int, int]]
    undecided: list[tuple[int, int]]
    log: list[dict[str, Any]]

    @property
    def pairs(self) -> int:
        """Number of pairs tested."""
        return math.comb(len(self.scenarios), 2)


def pair_test(
    A: np.ndarray,
    radius: np.ndarray,
    rho: float,
    solve: Callable[[np.ndarray, float], str],
    *,
    n: int = 8,
    infeasible: tuple[str, ...] = ("infeasible", "infeasible_inaccurate"),
    feasible: tuple[str, ...] = ("optimal", "optimal_inaccurate"),
    stop: Callable[[str], bool] = lambda _: False,
) -> PairTest:
    """Every pair of the ``n`` scenarios of largest spectral ``radius`` among the closed
    loops ``A`` (S, m, m): is there a common P > 0 with A_i^T P A_i <= rho^2 P?
    ``solve(As, rho)`` returns the SDP's cvxpy status for the stack ``As``; ``stop(status)``
    true ends the test at once (a solver failure, reported by the caller)."""
    order = [int(i) for i in np.argsort(-radius, kind="stable")[:n]]
    failed: list[tuple[int, int]] = []
    undecided: list[tuple[int, int]] = []
    log: list[dict[str, Any]] = []
    for i, j in itertools.combinations(order, 2):
        status = solve(A[[i, j]], rho)
        log.append({"pair": [i, j], "target_contraction": rho, "status": status})
        if stop(status):
            break
        if status in infeasible:
            failed.append((i, j))
        elif status not in feasible:
            undecided.append((i, j))
    return PairTest(scenarios=order, failed=failed, undecided=undecided, log=log)
