"""Tuning to a specification on the sampled loop: the shortest worst-case settling time.

The problem (:mod:`tuner.tuning.specification` for the spec itself). Over the gains z (mode
``all``: a2, a3, epsilon, c0 with a1 fixed, the plain coordinates of
:class:`tuner.tuning.gain_map.GainMap`, with (40) as two rows; or an unstructured gain row
K) and a target settling time T,

    minimise T  subject to, for every record r (every scenario at every step size d):

    band       KS_k[ w_k(T) e_k^2 ] <= 1,   e_k = (tip_k - d) / (band |d|),
               w_k(T) = sigmoid((t_k - T) / tau + shift)
    overshoot  KS_k[ 100 (sign(d) tip_k - |d|) / |d| ] <= overshoot_pct_max
    deflection KS_k[ (alpha_k / alpha_max)^2 ] <= 1, for the true alpha and for the alpha
               the gauge reads
    decay      every scenario's loop decays at >= sigma_min with either alpha reading
               (:func:`tuner.sim.sampled_loop.smooth_decay_rate`)
    gains      the bounds of the study;  T <= min(settling_s_max, horizon - hold)

on t_k = k T_s of the sampled 3-mode loop with the smooth clamp. KS_rho(v) = max v +
log(sum exp(rho (v - max v))) / rho is the Kreisselmeier-Steinhauser smooth maximum: it is
never below the true maximum, so each smooth constraint implies the exact one. The weight
w_k is ~0 well before T and >= sigmoid(shift) = 0.98 from T on, so the band constraint says
"every sample from T on is inside the band" (to 1 %): T is the settling time of the worst
record. CVaR (``aggregate = "cvar"``): one T_r per record and the Rockafellar-Uryasev
epigraph of their CVaR.

Five unknowns and a few hundred smooth constraints with exact Jacobians (forward
sensitivities of the loop, :func:`tuner.sim.sampled_loop.sensitivity_function`, chained
through dK/dz): a small dense NLP that SLSQP solves in ~15-30 iterations (IPOPT with a
limited-memory Hessian needed ~60 on the same problem). Every result is then checked with
the exact metrics and the exact clamp (:func:`tuner.tuning.specification.spec_rows`): that check,
not the smooth T, is what the report and the gate use.

The search over starts and the scenario exchange that drive this problem are
:mod:`tuner.tuning.spec_search` (:func:`~tuner.tuning.spec_search.tune_to_spec`).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import casadi as ca
import numpy as np
from scipy.optimize import minimize

from plant.errors import ConfigError, GainsError
from plant.uncertainty import Scenario
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_gain_function
from tuner.sim.margins import closed_loop_radius, plants_memo
from tuner.sim.sampled_loop import (
    ALPHA_SOURCES,
    LoopRecords,
    SampledPlants,
    discretise,
    smooth_decay_rate,
)
from tuner.tuning.gain_map import GainMap
from tuner.tuning.margin_terms import MarginTerms, margin_check, margin_violations
from tuner.tuning.spec_terms import SpecTerms
from tuner.tuning.specification import spec_rows, spec_summary

__all__ = ["SpecProblem", "SpecSolve", "SpecTerms", "shared_plants", "spec_check"]

Progress = Callable[[str], None]

SHARED_SETS = 16
"""Discretised scenario sets :func:`shared_plants` keeps (the pool, both readings, and the
latest tuning sets of a tune or a Pareto sweep)."""


def shared_plants(scenarios: list[Scenario], loop: Any) -> SampledPlants:
    """:func:`tuner.sim.sampled_loop.discretise`, the same object for the same scenarios and
    loop: the problems of the exchange rounds, the families and the Pareto points share it,
    and with it what :mod:`tuner.sim.margins` keeps per plants object (equal arrays: the
    results are those of a fresh discretisation)."""
    return _shared(tuple(scenarios), loop)


def releasing_shared_plants(job: Callable[..., Any]) -> Callable[..., Any]:
    """``job`` (a tune or a Pareto sweep) that forgets the :func:`shared_plants` sets when it
    ends, so that they and what :mod:`tuner.sim.margins` keeps with them do not outlive it
    (an API session, a study of many tunes, a test process)."""

    @functools.wraps(job)
    def run(*args: Any, **kwargs: Any) -> Any:
        try:
            return job(*args, **kwargs)
        finally:
            _shared.cache_clear()

    return run


@lru_cache(maxsize=SHARED_SETS)
def _shared(scenarios: tuple[Scenario, ...], loop: Any) -> SampledPlants:
    return discretise(list(scenarios), loop)


def spec_check(
    K: np.ndarray, plants: SampledPlants, cfg: Any, largest: LoopRecords | None = None
) -> dict[str, Any]:
    """The study's exact spec check of K on ``plants``: :func:`tuner.tuning.specification.spec_rows`
    for the experiment's duration and clamp (``largest``: the records of the largest step,
    when already simulated), summarised by :func:`tuner.tuning.specification.spec_summary`.
    The rows are kept with ``plants`` (:func:`tuner.sim.margins.plants_memo`) for the same
    K, steps, band, hold, duration and clamp: another check of them (another limit, as the
    Pareto points ask; the tune's table) is not simulated again."""
    spec = cfg.specification
    K = np.asarray(K, dtype=float).ravel()
    duration, v_max = float(cfg.spec.duration), float(cfg.spec.v_max)
    key = ("spec_rows", K.tobytes(), spec.steps_rad.tobytes(), spec.band, spec.settle_hold_s)
    key = (*key, duration, v_max)
    memo = plants_memo(plants)
    rows = memo.get(key)
    if rows is None:
        rows = spec_rows(K, plants, spec, duration=duration, v_max=v_max, largest=largest)
        rows.setflags(write=False)
        memo[key] = rows
    return spec_summary(rows, spec)


@dataclass(frozen=True)
class SpecSolve:
    """One SLSQP solve of a :class:`SpecProblem` and the exact check of its result."""

    z: np.ndarray
    K: np.ndarray
    gains: CLGains | None
    objective: str
    value: float
    status: str
    success: bool
    iterations: int
    evaluations: int
    time_s: float
    exact: dict[str, Any]
    max_violation: float

    @property
    def met(self) -> bool:
        """The exact metrics meet the spec on the problem's scenarios."""
        return bool(self.exact["met"])

    @property
    def worst_settling_s(self) -> float:
        """Exact worst settling time over the problem's records [s]."""
        return float(self.exact["worst"]["settling_time_s"])


class SpecProblem:
    """The spec NLP of the module docstring over one scenario set and one family of K.

    Parameters
    ----------
    cfg : TuneConfig
        The study: ``specification``, loop, experiment (voltage limit, duration of the
        exact checks), sigma_min, bounds, start (a1), mode, aggregate, cvar_beta, jit.
    scenarios : list of Scenario
    friction : str
        The CL law's friction mode (``compensate`` or ``keep``): its family of K.
    stability_extra : list of Scenario, optional
        Scenarios (box corners) that join the decay constraints only.
    structure : str
        ``cl`` (the CL gains, cfg.mode) or ``unstructured`` (the four entries of K free:
        what the CL structure is compared with).
    """

    def __init__(
        self,
        cfg: Any,
        scenarios: list[Scenario],
        *,
        friction: str,
        structure: str = "cl",
        stability_extra: list[Scenario] | None = None,
    ) -> None:
        if structure not in ("cl", "unstructured"):
            raise ConfigError(f"structure: expected 'cl' or 'unstructured', got {structure!r}")
        if cfg.aggregate not in ("worst", "cvar"):
            raise ConfigError(
                f"tune.aggregate: the spec objective takes 'worst' or 'cvar', got {cfg.aggregate!r}"
            )
        self.cfg, self.spec = cfg, cfg.specification
        self.friction, self.structure = friction, structure
        self.scenarios = list(scenarios)
        self.plants = shared_plants(self.scenarios, cfg.loop)
        # jit "auto" without a compiler falls back to CasADi's VM inside the sensitivity build
        self.terms = SpecTerms(
            self.plants,
            self.spec,
            v_max=cfg.spec.v_max,
            smoothness=cfg.smoothness,
            use_jit=cfg.jit != "off",
        )
        # box corners exchanged in for stability only (not for the spec)
        self.stability_extra = list(stability_extra or [])
        self.rate_plants = {
            src: shared_plants(self.scenarios + self.stability_extra, cfg.loop.reading(src))
            for src in ALPHA_SOURCES
        }
        self.margins = MarginTerms(
            list(self.rate_plants.values()),
            disk_min=self.spec.disk_margin_min,
            delay_min_s=self.spec.delay_margin_s_min,
        )
        self.R = self.terms.records
        self.T_hi = min(self.spec.settling_s_max, self.spec.horizon_s - self.spec.settle_hold_s)
        self._build_map()

    # ------------------------------------------------------------------ z -> K, bounds
    def _build_map(self) -> None:
        """z -> K through the plain coordinates of :class:`tuner.tuning.gain_map.GainMap`
        (the study's bounds as simple bounds, (40) as two scaled rows); the unstructured
        family: z = K."""
        cfg = self.cfg
        if self.structure == "unstructured":
            self.nz = 4
            self.zlo, self.zhi = np.full(4, -1e4), np.full(4, 1e4)
            self._zfun = None
            return
        self.map = GainMap(cfg.mode, cfg.start, "plain")
        self.nz = self.map.size
        self.zlo, self.zhi = self.map.box(cfg.bounds, cfg.margin)
        z = ca.SX.sym("z", self.nz)
        g = self.map.gains_expr(z)
        b = self.map.positivity_rows(z, cfg.margin)
        K = cl_gain_function(self.friction)(g, cfg.nominal.to_vector()).T
        self._zfun = ca.Function(
            "spec_gain_map", [z], [K, ca.jacobian(K, z), b, ca.jacobian(b, z), g]
        )

    def K_of(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(K, dK/dz, gain-bound rows (<= 0), their Jacobian) at z."""
        z = np.asarray(z, dtype=float)
        if self._zfun is None:
            return z.copy(), np.eye(4), np.zeros(0), np.zeros((0, 4))
        K, J, b, db, _ = self._zfun(z)
        return (
            np.array(K).ravel(),
            np.array(J).reshape(4, self.nz),
            np.array(b).ravel(),
            np.array(db).reshape(-1, self.nz),
        )

    def gains_of(self, z: np.ndarray) -> CLGains | None:
        """The CL gains at z (None for the unstructured family or at an invalid z)."""
        if self._zfun is None:
            return None
        try:
            return CLGains.from_vector(np.array(self._zfun(z)[4]).ravel())
        except GainsError:  # round-off at the edge of (40): not a result
            return None

    def z_of_gains(self, gains: CLGains) -> np.ndarray:
        """z for CL gains (their a1 must be the start's in mode all)."""
        if self._zfun is None:
            raise ConfigError("z_of_gains: the unstructured family has no CL gains")
        return self.map.from_gains(gains)

    def match(self, K_target: np.ndarray) -> np.ndarray | None:
        """z whose K reproduces ``K_target`` (to 1e-6 relative), or None (least squares)."""
        from scipy.optimize import least_squares

        target = np.asarray(K_target, dtype=float).ravel()
        if self._zfun is None:
            return target.copy()
        scale = np.maximum(np.abs(target), 1.0)
        base = self.z_of_gains(self.cfg.start)
        rng = np.random.default_rng(self.cfg.seed)
        starts = [base] + [base + rng.normal(size=self.nz) * 2.0 for _ in range(6)]
        for s in starts:
            s = np.clip(s, self.zlo, self.zhi)
            r = least_squares(
                lambda z: (self.K_of(z)[0] - target) / scale,
                s,
                jac=lambda z: self.K_of(z)[1] / scale[:, None],
                bounds=(self.zlo, self.zhi),
            )
            if np.max(np.abs(r.fun)) < 1e-6:
                return r.x
        return None

    # ------------------------------------------------------------------ the NLP
    def _layout(self, objective: str, cap: bool = True) -> tuple[int, np.ndarray, np.ndarray]:
        """Number of variables and bounds: [z, T-block, (s)]; ``cap``: T <= settling_s_max."""
        cvar = self.cfg.aggregate == "cvar" and objective == "settling"
        nT = 2 * self.R + 1 if cvar else 1
        T_hi = self.T_hi if cap else self.spec.horizon_s - self.spec.settle_hold_s
        lo = np.concatenate([self.zlo, np.zeros(nT)])
        hi = np.concatenate([self.zhi, np.full(nT, T_hi)])
        if cvar:  # [T_r, eta, u_r]
            hi[self.nz + self.R + 1 :] = np.inf
        if objective != "settling":
            lo, hi = np.append(lo, -np.inf), np.append(hi, np.inf)
        return lo.size, lo, hi

    def constraints(
        self, x: np.ndarray, objective: str = "settling"
    ) -> tuple[np.ndarray, np.ndarray]:
        """c(x) <= 0 and its Jacobian (module docstring)."""
        spec, cfg, R, nz = self.spec, self.cfg, self.R, self.nz
        cvar = cfg.aggregate == "cvar" and objective == "settling"
        n = x.size
        z = x[:nz]
        T = x[nz : nz + R] if cvar else np.full(R, x[nz])
        K, J, b, db = self.K_of(z)
        vals, dK, dT = self.terms(K, T)
        rows: list[np.ndarray] = []
        jac: list[np.ndarray] = []

        def add(v: np.ndarray, dk: np.ndarray, extra: dict[int, np.ndarray] | None = None) -> None:
            jrow = np.zeros((v.size, n))
            jrow[:, :nz] = dk @ J
            for col, d in (extra or {}).items():
                jrow[:, col] += d
            rows.append(v)
            jac.append(jrow)

        # band: B_r(T_r) - 1 <= 0
        band_dT = np.zeros((R, n))
        if cvar:
            band_dT[np.arange(R), nz + np.arange(R)] = dT
        else:
            band_dT[:, nz] = dT
        rows.append(vals[0] - 1.0)
        jac.append(np.column_stack([dK[0] @ J, np.zeros((R, n - nz))]) + band_dT)
        os_scale = max(spec.overshoot_pct_max, 1.0)
        relax = {"overshoot": 1, "peak_alpha": 2}.get(objective)
        for i in (1, 2, 3):
            if i == 1:
                v, d = (vals[1] - spec.overshoot_pct_max) / os_scale, dK[1] / os_scale
            else:
                v, d = vals[i] - 1.0, dK[i]
            extra = None
            if relax is not None and (i == relax or (relax == 2 and i == 3)):
                # the relaxed item: value <= s (s is the last variable)
                v = v - x[-1]
                extra = {n - 1: -np.ones(v.size)}
            add(v, d, extra)
        for pl in self.rate_plants.values():
            # smooth upper bound on ln(rho) / T_s = -(decay rate), and its K-gradient
            growth, dgrowth = smooth_decay_rate(K, pl)
            add(cfg.sigma_min + growth, dgrowth)
        if self.margins.size:
            add(*self.margins(K))
        if b.size:
            rows.append(b)
            jac.append(np.column_stack([db, np.zeros((b.size, n - nz))]))
        if cvar:  # T_r - eta - u_r <= 0
            e = np.zeros((R, n))
            e[np.arange(R), nz + np.arange(R)] = 1.0
            e[:, nz + R] = -1.0
            e[np.arange(R), nz + R + 1 + np.arange(R)] = -1.0
            rows.append(x[nz : nz + R] - x[nz + R] - x[nz + R + 1 :])
            jac.append(e)
        return np.concatenate(rows), np.vstack(jac)

    def _objective(self, objective: str) -> tuple[Callable, Callable]:
        nz, R = self.nz, self.R
        if objective != "settling":
            return (lambda x: x[-1]), (lambda x: np.eye(x.size)[-1])
        if self.cfg.aggregate == "cvar":
            w = 1.0 / ((1.0 - self.cfg.cvar_beta) * R)

            def f(x: np.ndarray) -> float:
                return float(x[nz + R] + w * np.sum(x[nz + R + 1 :]))

            def g(x: np.ndarray) -> np.ndarray:
                out = np.zeros(x.size)
                out[nz + R] = 1.0
                out[nz + R + 1 :] = w
                return out

            return f, g
        return (lambda x: float(x[nz])), (lambda x: np.eye(x.size)[nz])

    def _x0(self, z0: np.ndarray, T0: float, objective: str) -> np.ndarray:
        _, lo, hi = self._layout(objective)
        T0 = float(np.clip(T0, 0.0, self.T_hi))
        if self.cfg.aggregate == "cvar" and objective == "settling":
            x = np.concatenate([z0, np.full(self.R, T0), [T0], np.zeros(self.R)])
        else:
            x = np.concatenate([z0, [T0]])
        if objective != "settling":
            x = np.append(x, 1.0)
        return np.clip(x, lo, hi)

    def solve(
        self,
        z0: np.ndarray,
        T0: float | None = None,
        *,
        objective: str = "settling",
        max_iter: int = 100,
        settling_cap: bool = True,
        max_evaluations: int | None = None,
    ) -> SpecSolve:
        """SLSQP from z0 and the exact check of the result.

        ``objective``: ``settling`` (the spec problem), or ``overshoot`` / ``peak_alpha`` to
        find the least value of that item (relative to its limit, 0 = at the limit) with
        the rest of the spec enforced (what an infeasible spec reports).
        ``settling_cap = False`` drops T <= settling_s_max (the settling time reachable).
        ``max_evaluations``: stop after the iteration at which the constraint evaluations
        (line searches included) exceed it (the result is checked like any other; a sweep
        uses it to bound a start that wanders). A count, not a wall time, so that the result
        does not depend on how busy the machine is.
        """
        if objective not in ("settling", "overshoot", "peak_alpha"):
            raise ConfigError(f"objective: unknown {objective!r}")
        z0 = np.clip(np.asarray(z0, dtype=float), self.zlo, self.zhi)
        if T0 is None:
            T0 = self.T_hi
        t0 = time.perf_counter()
        _, lo, hi = self._layout(objective, settling_cap)
        cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
        count = [0]

        def cons(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            key = x.tobytes()
            if key not in cache:
                cache.clear()
                with np.errstate(over="ignore", invalid="ignore"):
                    c, jc = self.constraints(x, objective)
                # a loop that blows up (far from a stable K) gives no usable numbers:
                # report a large violation with no direction rather than NaN
                c = np.where(np.isfinite(c), c, 1e6)
                jc = np.where(np.isfinite(jc), jc, 0.0)
                cache[key] = (c, jc)
                count[0] += 1
            return cache[key]

        f, g = self._objective(objective)

        def budget(_: np.ndarray) -> None:
            if max_evaluations is not None and count[0] > max_evaluations:
                raise StopIteration

        res = minimize(
            f,
            self._x0(z0, T0, objective),
            jac=g,
            method="SLSQP",
            bounds=list(zip(lo, hi, strict=True)),
            constraints=[
                {"type": "ineq", "fun": lambda x: -cons(x)[0], "jac": lambda x: -cons(x)[1]}
            ],
            options={"maxiter": max_iter, "ftol": 1e-7},
            callback=budget,
        )
        x = res.x
        c, _ = cons(x)
        z = x[: self.nz]
        K = self.K_of(z)[0]
        exact = self.exact(K)
        return SpecSolve(
            z=z,
            K=K,
            gains=self.gains_of(z),
            objective=objective,
            value=float(f(x)),
            status=str(res.message),
            success=bool(res.success),
            iterations=int(res.nit),
            evaluations=count[0],
            time_s=time.perf_counter() - t0,
            exact=exact,
            max_violation=float(max(0.0, np.max(c))),
        )

    def exact(self, K: np.ndarray) -> dict[str, Any]:
        """Exact spec summary of K on this problem's scenarios (experiment duration), plus
        the slowest decay rate over both readings [1/s]."""
        summary = spec_check(K, self.plants, self.cfg)
        summary["slowest_decay_per_s"] = self.slowest_rate(K)
        if summary["slowest_decay_per_s"] < self.cfg.sigma_min - 1e-6:
            summary["met"] = False
            summary["violations"].append(
                f"decay {summary['slowest_decay_per_s']:+.3f} 1/s < sigma_min "
                f"{self.cfg.sigma_min:g} 1/s"
            )
        if self.margins.size:
            check = self.margin_check(K)
            summary["margins"] = check["worst"]
            lines = self.margin_lines(check)
            if lines:
                summary["met"] = False
                summary["violations"] += lines
        return summary

    def margin_check(self, K: np.ndarray) -> dict[str, Any]:
        """Exact disk and delay margins of K on the scenarios and the corners exchanged in,
        both readings (:func:`tuner.tuning.margin_terms.margin_check`)."""
        return margin_check(
            K,
            {"tuning": self.rate_plants},
            disk_min=self.spec.disk_margin_min,
            delay_min_s=self.spec.delay_margin_s_min,
        )

    def margin_lines(self, check: dict[str, Any]) -> list[str]:
        """The margins of ``check`` below the spec's limits, one line each."""
        return margin_violations(
            check["worst"],
            disk_min=self.spec.disk_margin_min,
            delay_min_s=self.spec.delay_margin_s_min,
            dt=self.cfg.loop.dt,
        )

    def slowest_rate(self, K: np.ndarray) -> float:
        """Smallest exact decay rate -ln(rho)/T_s over the scenarios, both readings [1/s]."""
        rho = max(float(np.max(closed_loop_radius(K, pl))) for pl in self.rate_plants.values())
        return -math.log(rho) / self.cfg.loop.dt if rho > 0 else math.inf
