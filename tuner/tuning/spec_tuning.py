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

The tuning scenarios cover the box only as well as 32 samples can; :func:`tune_to_spec`
therefore exchanges scenarios: it checks the result on a pool of fresh box samples (never
the hold-out set), adds the worst offenders to the tuning set and re-solves from the last
result, until the pool meets the spec or a few rounds have passed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import casadi as ca
import numpy as np
from scipy.optimize import minimize

from plant.errors import ConfigError, GainsError
from plant.uncertainty import Scenario
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_gain_function
from tuner.progress import counting
from tuner.sim.sampled_loop import (
    ALPHA_SOURCES,
    LoopRecords,
    SampledPlants,
    discretise,
    smooth_decay_rate,
    spectral_radius,
)
from tuner.tuning.gain_map import GainMap
from tuner.tuning.margin_terms import (
    MarginTerms,
    margin_check,
    margin_offenders,
    margin_violations,
)
from tuner.tuning.shipping import CORNERS_PER_ROUND, slow_corners
from tuner.tuning.spec_terms import SpecTerms
from tuner.tuning.specification import Specification, spec_rows, spec_summary

__all__ = [
    "SpecProblem",
    "SpecSolve",
    "SpecTerms",
    "SpecTuneResult",
    "spec_check",
    "tune_to_spec",
]

Progress = Callable[[str], None]

EXCHANGE_ROUNDS = 4
"""Most re-solves of the scenario exchange of :func:`tune_to_spec`."""
EXCHANGE_PER_CRITERION = 2
"""Pool scenarios added per criterion (settling, overshoot, each deflection) and round."""
MARGIN_WORDS = ("disk margin", "delay margin")
"""How the lines of :func:`tuner.tuning.margin_terms.margin_violations` begin."""
SETTLING_SLACK_S = 0.002
"""A pool record counts as slower than the tuning set's worst only beyond this [s]."""


def spec_check(
    K: np.ndarray, plants: SampledPlants, cfg: Any, largest: LoopRecords | None = None
) -> dict[str, Any]:
    """The study's exact spec check of K on ``plants``: :func:`tuner.tuning.specification.spec_rows`
    for the experiment's duration and clamp (``largest``: the records of the largest step,
    when already simulated), summarised by :func:`tuner.tuning.specification.spec_summary`."""
    spec = cfg.specification
    rows = spec_rows(
        K, plants, spec, duration=cfg.spec.duration, v_max=cfg.spec.v_max, largest=largest
    )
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
        self.plants = discretise(self.scenarios, cfg.loop)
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
            src: discretise(self.scenarios + self.stability_extra, cfg.loop.reading(src))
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
        time_budget_s: float = math.inf,
    ) -> SpecSolve:
        """SLSQP from z0 and the exact check of the result.

        ``objective``: ``settling`` (the spec problem), or ``overshoot`` / ``peak_alpha`` to
        find the least value of that item (relative to its limit, 0 = at the limit) with
        the rest of the spec enforced (what an infeasible spec reports).
        ``settling_cap = False`` drops T <= settling_s_max (the settling time reachable).
        ``time_budget_s``: stop after the iteration that exceeds it (the result is checked
        like any other; a sweep uses it to bound a start that wanders).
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
            if time.perf_counter() - t0 > time_budget_s:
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
        rho = max(float(np.max(spectral_radius(K, pl))) for pl in self.rate_plants.values())
        return -math.log(rho) / self.cfg.loop.dt if rho > 0 else math.inf


# --------------------------------------------------------------------------- the driver
@dataclass
class SpecTuneResult:
    """What :func:`tune_to_spec` found for one family of K."""

    friction: str
    structure: str
    best: SpecSolve | None
    problem: SpecProblem
    solves: list[SpecSolve] = field(default_factory=list)
    exchange: list[str] = field(default_factory=list)
    pool: dict[str, Any] | None = None
    diagnosis: list[str] = field(default_factory=list)
    time_s: float = 0.0
    closest: dict[str, Any] | None = None
    """Without a stable start (``best`` None): the exact summary (:meth:`SpecProblem.exact`)
    of the start whose loop is nearest to stable, for the report's limit table."""

    @property
    def evidence(self) -> dict[str, Any] | None:
        """The exact summary the report's limit table reads: the best result's, else the
        closest start's (None: no start at all)."""
        return self.best.exact if self.best is not None else self.closest

    @property
    def met(self) -> bool:
        """The spec holds (exact) on the final tuning set and on the exchange pool."""
        return (
            self.best is not None
            and self.best.met
            and (self.pool is None or bool(self.pool["met"]))
        )


def _better(a: SpecSolve, b: SpecSolve | None) -> bool:
    """a beats b: meeting the spec first, then shorter worst settling, then less violation."""
    if b is None:
        return True
    if a.met != b.met:
        return a.met
    if a.met:
        return a.worst_settling_s < b.worst_settling_s
    return a.max_violation < b.max_violation


def _pool_offenders(rows: np.ndarray, S: int, spec: Specification, target: float) -> list[int]:
    """Pool scenarios (indices) to add: the worst few per criterion that breaks the spec or
    settles slower than ``target`` (the tuning set's worst)."""
    n_steps = rows.shape[0] // S
    per = rows.reshape(n_steps, S, -1).max(axis=0)  # worst over the step sizes
    crit = [
        per[:, 0] - max(target, 0.0) - SETTLING_SLACK_S,
        per[:, 1] - spec.overshoot_pct_max,
        per[:, 2] - spec.peak_alpha_deg_max,
        per[:, 3] - spec.peak_alpha_deg_max,
    ]
    if math.isfinite(spec.settling_s_max):
        crit.append(per[:, 0] - spec.settling_s_max)
    picks: set[int] = set()
    for c in crit:
        c = np.where(np.isnan(c), np.inf, c)
        order = np.argsort(-c, kind="stable")
        picks |= {int(i) for i in order[:EXCHANGE_PER_CRITERION] if c[i] > 0}
    return sorted(picks)


def _excess(summary: dict[str, Any], cfg: Any) -> float:
    """How far an exact summary is from the spec: the largest ratio of overshoot or peak
    deflection (either reading) to its limit, plus 1 if not settled (<= 1: met)."""
    spec, w = cfg.specification, summary["worst"]
    ratio = max(
        w["overshoot_pct"] / max(spec.overshoot_pct_max, 1e-3),
        max(w["peak_alpha_deg"], w["peak_alpha_read_deg"]) / spec.peak_alpha_deg_max,
    )
    return float(ratio + (0.0 if math.isfinite(w["settling_time_s"]) else 1.0))


def _pool_record(cfg: Any, settling_s: float) -> float:
    """Length of the pool's records [s]: the optimiser's horizon, or longer when the tuning
    set's worst settling time plus the hold (and 0.5 s) needs it; at most the experiment."""
    spec = cfg.specification
    need = settling_s + spec.settle_hold_s + 0.5 if math.isfinite(settling_s) else math.inf
    return min(cfg.spec.duration, max(spec.horizon_s, need))


def _diagnose(problem: SpecProblem, z: np.ndarray, progress: Progress) -> list[str]:
    """Why no gains meet the spec: for each limit, the best value reachable with the other
    limits enforced (a relaxed solve from z, checked with the exact metrics), and what the
    exact check of that result still breaks. A limit that cannot be met that way is
    marked BINDING."""
    spec, tol = problem.spec, 1e-3
    lim = {
        "overshoot": spec.overshoot_pct_max,
        "peak_alpha": spec.peak_alpha_deg_max,
        "settling": spec.settling_s_max,
    }
    units = {"overshoot": "%", "peak_alpha": "deg", "settling": "s"}
    names = {
        "overshoot": "overshoot",
        "peak_alpha": "peak deflection (gauge and true)",
        "settling": "settling time",
    }
    record_end = spec.horizon_s - spec.settle_hold_s

    def values(sol: SpecSolve) -> dict[str, float]:
        w = sol.exact["worst"]
        return {
            "overshoot": w["overshoot_pct"],
            "peak_alpha": max(w["peak_alpha_deg"], w["peak_alpha_read_deg"]),
            "settling": w["settling_time_s"],
        }

    items = ["peak_alpha", "overshoot"] + (["settling"] if math.isfinite(lim["settling"]) else [])
    lines = []
    for item in items:
        if item == "settling":
            sol = problem.solve(z, settling_cap=False)
        else:
            sol = problem.solve(z, objective=item)
        v = values(sol)
        others = [k for k in items if k != item]
        held = " and ".join(f"{k.replace('_', ' ')} <= {lim[k]:g} {units[k]}" for k in others)
        line = f"{names[item]} {v[item]:.3g} {units[item]} at best with {held}"
        broken = [
            f"{k.replace('_', ' ')} {v[k]:.3g} {units[k]}"
            for k in others
            if v[k] > lim[k] * (1 + tol) + tol
        ]
        if not math.isfinite(v["settling"]) or v["settling"] > record_end + tol:
            broken.append(f"the move does not settle within {record_end:g} s")
        if broken:
            line += " - but even then " + ", ".join(broken)
        line += f" (limit {lim[item]:g} {units[item]})"
        if v[item] > lim[item] * (1 + tol) + tol or broken:
            line += ": BINDING"
        lines.append(line)
        progress(f"tune: diagnosis: {line}")
    return lines


def tune_to_spec(
    cfg: Any,
    scenarios: list[Scenario],
    pool: list[Scenario],
    *,
    friction: str,
    structure: str = "cl",
    starts: list[np.ndarray] | None = None,
    start_K: list[np.ndarray] | None = None,
    corners: list[Scenario] | None = None,
    corner_plants: dict[str, SampledPlants] | None = None,
    stability_extra: list[Scenario] | None = None,
    progress: Progress = lambda _: None,
    max_iter: int = 100,
    diagnose: bool = True,
    exchange_rounds: int = EXCHANGE_ROUNDS,
    time_budget_s: float = math.inf,
) -> SpecTuneResult:
    """Solve the spec problem for one family of K, then exchange scenarios from ``pool``.

    Starts: the given z (``starts``), z reproducing each gain row of ``start_K`` (e.g. the
    LQR baseline's, which is stable on the loop), and the study's start gains; the best
    result (meeting the spec, then fastest) continues. The pool (fresh box samples, not
    the hold-out set) is checked with the exact metrics after each solve; the worst
    offenders join the tuning set and the problem is re-solved from the last result, at
    most ``exchange_rounds - 1`` times (default :data:`EXCHANGE_ROUNDS` = 4 checks).
    Likewise the box ``corners`` (``corner_plants``: their discretised loops per alpha
    reading): those whose loop decays slower than
    sigma_min join the decay constraints only (the corners are far outside what the
    samples cover, and stability, not the spec, is what must hold there).
    """
    t_start = time.perf_counter()
    search = _Exchange(
        cfg=cfg,
        friction=friction,
        structure=structure,
        pool=pool,
        corners=corners or [],
        corner_plants=corner_plants or {},
        extra=list(stability_extra or []),
        solve_kw={"max_iter": max_iter, "time_budget_s": time_budget_s},
        progress=progress,
    )
    problem = search.problem(scenarios)
    result = SpecTuneResult(friction=friction, structure=structure, best=None, problem=problem)
    search.solve_starts(result, _start_points(problem, cfg, starts, start_K, structure))
    if result.best is None:
        result.diagnosis = ["no start gives a stable loop on every tuning scenario"]
        result.closest = _closest_start(
            problem, _start_points(problem, cfg, starts, start_K, structure)
        )
        result.time_s = time.perf_counter() - t_start
        return result
    for round_ in range(1, exchange_rounds + 1):
        if not search.exchange_round(result, round_, exchange_rounds):
            break
    if search.pool_plants is not None and search.pool_checked is not result.best:
        search.check_pool(result, result.best)
    if result.pool is not None and result.best.met:
        search.check_pool_margins(result)
    if not result.best.met and diagnose:
        result.diagnosis = _diagnose(result.problem, result.best.z, progress)
        # a margin the best result still breaks on its own tuning set binds as well
        for line in result.best.exact["violations"]:
            if line.startswith(MARGIN_WORDS):
                result.diagnosis.append(f"{line}, with the step spec enforced: BINDING")
                progress(f"tune: diagnosis: {result.diagnosis[-1]}")
    result.time_s = time.perf_counter() - t_start
    return result


def _closest_start(problem: SpecProblem, zs: list[np.ndarray]) -> dict[str, Any] | None:
    """The exact summary of the start in ``zs`` whose loop decays fastest (none is stable:
    the least unstable one), or None without starts."""
    if not zs:
        return None
    Ks = [problem.K_of(z)[0] for z in zs]
    K = max(Ks, key=problem.slowest_rate)
    with np.errstate(over="ignore", invalid="ignore"):
        return problem.exact(K)


def _start_points(
    problem: SpecProblem,
    cfg: Any,
    starts: list[np.ndarray] | None,
    start_K: list[np.ndarray] | None,
    structure: str,
) -> list[np.ndarray]:
    """The given z, the z that reproduce the gain rows ``start_K``, the study's start gains."""
    zs = [np.asarray(z, dtype=float) for z in (starts or [])]
    for K in start_K or []:
        z = problem.match(K)
        if z is not None:
            zs.append(z)
    if structure == "cl":
        zs.append(problem.z_of_gains(cfg.start))
    return zs


@dataclass
class _Exchange:
    """The settings of one family's search (:func:`tune_to_spec`) and its steps: the solves
    from the starts, and the rounds of the scenario exchange (``extra``: the box corners
    exchanged in so far, for the decay constraints only)."""

    cfg: Any
    friction: str
    structure: str
    pool: list[Scenario]
    corners: list[Scenario]
    corner_plants: dict[str, SampledPlants]
    extra: list[Scenario]
    solve_kw: dict[str, Any]
    progress: Progress

    def __post_init__(self) -> None:
        self.label = self.friction if self.structure == "cl" else "unstructured K"
        self.pool_checked: SpecSolve | None = None  # the solve result.pool summarises

    @cached_property
    def pool_plants(self) -> SampledPlants | None:
        """The pool's discretised loops (None without a pool)."""
        return discretise(self.pool, self.cfg.loop) if self.pool else None

    def problem(self, scenarios: list[Scenario]) -> SpecProblem:
        """The spec problem over ``scenarios`` and the corners exchanged in so far."""
        return SpecProblem(
            self.cfg,
            scenarios,
            friction=self.friction,
            structure=self.structure,
            stability_extra=self.extra,
        )

    def _report(self, what: str, sol: SpecSolve) -> None:
        self.progress(
            f"tune [{self.label}]: {what}: {sol.status.lower()} after {sol.iterations} "
            f"iterations ({sol.time_s:.1f} s): exact worst settling {sol.worst_settling_s:.3f} "
            f"s, spec {'met' if sol.met else 'NOT met'}"
        )

    def solve_starts(self, result: SpecTuneResult, zs: list[np.ndarray]) -> None:
        """Solve from the stable starts, nearest-to-the-spec first (the exact worst excess
        over the limits), until one meets the spec; the best goes to ``result.best``."""
        problem = result.problem
        # unstable starts teach nothing; a start that meets the spec ends the search
        Ks = [problem.K_of(z)[0] for z in zs]
        checked = [
            (z, problem.exact(K))
            for z, K in zip(zs, Ks, strict=True)
            if problem.slowest_rate(K) > 0
        ]
        desc = f"tune [{self.label}] starts"
        with counting(self.progress, len(checked), desc) as advance:
            ordered = sorted(checked, key=lambda c: _excess(c[1], self.cfg))
            for k, (z0, ex) in enumerate(ordered, 1):
                # T starts at the start's own exact worst settling time (where it is feasible)
                t0 = ex["worst"]["settling_time_s"]
                sol = problem.solve(z0, t0 if math.isfinite(t0) else None, **self.solve_kw)
                result.solves.append(sol)
                self._report(f"start {len(result.solves)}", sol)
                if _better(sol, result.best):
                    result.best = sol
                # a start that meets the spec ends the search: the rest are not needed
                advance(len(ordered) - k + 1 if sol.met else 1)
                if sol.met:
                    break

    def check_pool(self, result: SpecTuneResult, best: SpecSolve) -> np.ndarray:
        """Spec rows of the pool for ``best`` (records of the optimiser's length: the pool
        picks offenders; the hold-out set, full records, is the independent check); their
        summary becomes ``result.pool``."""
        rows = spec_rows(
            best.K,
            self.pool_plants,
            self.cfg.specification,
            duration=_pool_record(self.cfg, best.worst_settling_s),
            v_max=self.cfg.spec.v_max,
        )
        result.pool = spec_summary(rows, self.cfg.specification)
        self.pool_checked = best
        return rows

    @cached_property
    def pool_readings(self) -> list[SampledPlants]:
        """The pool's loops for both alpha readings (the margins' exchange)."""
        loop = self.cfg.loop
        return [
            self.pool_plants if s == loop.alpha_source else discretise(self.pool, loop.reading(s))
            for s in ALPHA_SOURCES
        ]

    def _margin_limits(self) -> dict[str, float]:
        spec = self.cfg.specification
        return {"disk_min": spec.disk_margin_min, "delay_min_s": spec.delay_margin_s_min}

    def _margins_on(self) -> bool:
        return any(v > 0 for v in self._margin_limits().values())

    def pool_margin_offenders(self, K: np.ndarray) -> list[int]:
        """Pool scenarios whose margins break the constraints (either reading)."""
        if self.pool_plants is None or not self._margins_on():
            return []
        return margin_offenders(
            K, self.pool_readings, per=EXCHANGE_PER_CRITERION, **self._margin_limits()
        )

    def check_pool_margins(self, result: SpecTuneResult) -> None:
        """The exact margins of the best result on the pool, both readings (the exchange
        read them fast); a margin below its limit there breaks ``result.pool``."""
        if not self._margins_on():
            return
        check = margin_check(
            result.best.K,
            {"pool": dict(zip(ALPHA_SOURCES, self.pool_readings, strict=True))},
            **self._margin_limits(),
        )
        lines = margin_violations(check["worst"], dt=self.cfg.loop.dt, **self._margin_limits())
        result.pool["margins_met"] = not lines
        if lines:
            result.pool["met"] = False
            result.pool["violations"] = result.pool["violations"] + lines

    def slow_corners(self, K: np.ndarray) -> list[Scenario]:
        """Box corners not yet exchanged in whose loop decays slower than sigma_min or
        whose margins break the constraints."""
        slow = slow_corners(K, self.corners, self.corner_plants, self.cfg, self.extra)
        if self.corner_plants and self._margins_on():
            idx = margin_offenders(
                K,
                list(self.corner_plants.values()),
                per=CORNERS_PER_ROUND,
                **self._margin_limits(),
            )
            slow += [
                self.corners[i]
                for i in idx
                if self.corners[i] not in self.extra and self.corners[i] not in slow
            ]
        return slow

    def exchange_round(self, result: SpecTuneResult, round_: int, rounds: int) -> bool:
        """Check the best result on the pool and the corners; add the offenders and re-solve
        from it. False when the exchange ends (nothing to add, the last round, or a re-solve
        that no longer meets the spec: the previous result is kept)."""
        best = result.best
        if not best.met:
            return False
        picks: list[int] = []
        if self.pool_plants is not None:
            rows = self.check_pool(result, best)
            picks = _pool_offenders(
                rows, len(self.pool), self.cfg.specification, best.worst_settling_s
            )
            picks = sorted(set(picks) | set(self.pool_margin_offenders(best.K)))
        new_corners = self.slow_corners(best.K)
        if not picks and not new_corners:
            return False
        if round_ == rounds:
            result.exchange.append(
                f"after {rounds - 1} exchanges {len(picks)} pool scenarios and "
                f"{len(new_corners)} box corners still exceed the tuning set's worst case, the "
                "spec or the decay limit"
            )
            return False
        scenarios = result.problem.scenarios + [self.pool[i] for i in picks]
        self.extra += new_corners
        result.exchange.append(
            f"round {round_}: {_exchange_reason(result, len(picks), len(new_corners))}; "
            f"re-solving on {len(scenarios)} scenarios (+ {len(self.extra)} corners for "
            "stability)"
        )
        self.progress(f"tune [{self.label}]: exchange {result.exchange[-1]}")
        problem = self.problem(scenarios)
        sol = problem.solve(best.z, best.worst_settling_s, **self.solve_kw)
        result.solves.append(sol)
        self._report("re-solve", sol)
        if not sol.met:
            result.exchange.append("the re-solve did not meet the spec; kept the previous result")
            return False
        result.best, result.problem = sol, problem
        return True


def _exchange_reason(result: SpecTuneResult, n_added: int, n_corners: int) -> str:
    """Why a round of the exchange re-solves: the pool offenders, the slow corners."""
    why = []
    if n_added:
        why.append(
            f"{n_added} pool scenarios exceed the tuning worst case or the spec ("
            + ("; ".join(result.pool["violations"]) or "slower settling")
            + ")"
        )
    if n_corners:
        why.append(f"{n_corners} box corners decay slower than sigma_min or break a margin")
    return " and ".join(why)
