"""The weighted objective on the design model: robust tuning of the CL gains with IPOPT
(``casadi.nlpsol``), multistarted (the paper's reproduction; the product, the spec tuner on the
sampled loop, is :mod:`tuner.tuning.spec_tuning`).

Decision variables are the log coordinates z of :class:`tuner.tuning.gain_map.GainMap`, in
which the inequalities (40) hold strictly by construction (mode ``epsilon,c0``: z = (log eps,
log c0); mode ``all``: z = (log s, log d, log kappa_theta, log kappa_d), a1 fixed).

The margin of (40) and the bounds are NLP constraints. Every scenario's linear closed loop
(the continuous one-mode design model) must have its poles left of -sigma_min and inside
|s| < pole_speed_max (Routh-Hurwitz conditions, smooth in z).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import casadi as ca
import numpy as np
from scipy.stats import qmc

from plant.errors import ConfigError, GainsError
from plant.parameters import FlexibleLinkParams
from plant.uncertainty import Scenario
from tuner.control.cl_gains import CLGains, positivity_violations
from tuner.control.cl_law import cl_gain_function
from tuner.progress import counting
from tuner.sim.closed_loop import pole_extremes
from tuner.sim.native import jit_available, jit_options, jit_workdir
from tuner.tuning.config import WEIGHTED_ON_DESIGN, TuneConfig
from tuner.tuning.gain_map import GainMap
from tuner.tuning.objective import (
    TERM_NAMES,
    ObjectiveWeights,
    routh_hurwitz_function,
    scenario_terms_function,
)

__all__ = [
    "StartResult",
    "TuneProblem",
    "TuneResult",
    "as_params",
    "build_problem",
    "tune",
]


def as_params(scenarios: list) -> list[FlexibleLinkParams]:
    """Design parameters of scenarios given as Scenario or FlexibleLinkParams."""
    return [s.params if isinstance(s, Scenario) else s for s in scenarios]


Progress = Callable[[str], None]
FEAS_TOL = 1e-6
"""Largest constraint violation (scaled units) for an IPOPT result to count as feasible."""


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class StartResult:
    """One IPOPT run of the multistart.

    Attributes
    ----------
    index : int
        0 for the start gains, then the quasi-random starts.
    start_gains : dict
    gains : CLGains or None
        The result, or None when its gains are invalid.
    objective : float
        The robust aggregate of the scenario objectives at the result (``inf`` if invalid).
    status : str
        IPOPT's return status.
    feasible : bool
        Constraint violation <= FEAS_TOL and (40) with the margin.
    iterations : int
    time_s : float
    max_violation : float
    """

    index: int
    start_gains: dict[str, float]
    gains: CLGains | None
    objective: float
    status: str
    feasible: bool
    iterations: int
    time_s: float
    max_violation: float
    max_real_part: float


@dataclass(frozen=True)
class TuneResult:
    """Outcome of :func:`tune`, like ``scipy.optimize.OptimizeResult``.

    The best feasible start's gains, with the record of every start.

    Attributes
    ----------
    success : bool
        A feasible result was found.
    status : str
        IPOPT status of the chosen start (or ``"no feasible start"``).
    message : str
        One-line human summary.
    gains : CLGains or None
        Best feasible gains; None when ``success`` is False.
    objective : float
        Robust aggregate of the normalised scenario objectives at ``gains``.
    start_objective : float
        The same at the start gains.
    iterations : int
        IPOPT iterations summed over starts.
    time_s : float
        Wall time of the solves, compilation included [s].
    starts : list of StartResult
    jit : bool
        Whether CasADi's JIT compiled the NLP.
    mode, aggregate : str
    """

    success: bool
    status: str
    message: str
    gains: CLGains | None
    objective: float
    start_objective: float
    iterations: int
    time_s: float
    starts: list[StartResult] = field(default_factory=list)
    jit: bool = False
    mode: str = ""
    aggregate: str = ""


# --------------------------------------------------------------------------- problem
class _Epigraph(NamedTuple):
    """One robust aggregate of the scenario objectives J (1 x N) as NLP pieces: the extra
    variables (and their bounds), the aggregate's value, and the rows ``rows <= 0`` that
    tie the variables to J (mean: no variables, no rows)."""

    variables: list[ca.MX]
    value: ca.MX
    rows: ca.MX | None
    lo: np.ndarray
    hi: np.ndarray


def ipopt_options(cfg: TuneConfig) -> dict[str, Any]:
    """The ``casadi.nlpsol`` options of the study's IPOPT solves: ``tune.max_iter``,
    ``tune.hessian`` and every ``[tune.ipopt]`` option (prefixed ``ipopt.``)."""
    opts: dict[str, Any] = {
        "print_time": False,
        "ipopt.max_iter": cfg.max_iter,
        "ipopt.hessian_approximation": cfg.hessian,
    }
    opts.update({f"ipopt.{name}": value for name, value in cfg.ipopt.items()})
    return opts


def check_ipopt_options(opts: dict[str, Any]) -> None:
    """Build a one-variable IPOPT solver with ``opts``: an option IPOPT does not know, or a
    value of the wrong type, raises :class:`ConfigError` naming ``tune.ipopt.<name>``,
    before any expensive build (and before it could pass for a JIT compilation error)."""
    if _ipopt_refusal(opts) is None:
        return
    for name, value in opts.items():
        reason = _ipopt_refusal({name: value})
        if reason is not None:
            raise ConfigError(f"tune.{name}: IPOPT refuses {value!r} ({reason})")
    raise ConfigError(f"tune.ipopt: IPOPT refuses the options ({_ipopt_refusal(opts)})")


def _ipopt_refusal(opts: dict[str, Any]) -> str | None:
    """Why IPOPT refuses ``opts`` (CasADi's message without its source locations), or None."""
    x = ca.MX.sym("x")
    try:
        ca.nlpsol("cltune_options", "ipopt", {"x": x, "f": x**2}, opts)
    except RuntimeError as exc:
        lines = str(exc).strip().splitlines()
        return " ".join(lines[1:] or lines).split(": ", 1)[-1]
    return None


class TuneProblem:
    """The robust NLP of the weighted objective over a fixed set of design-model scenarios
    (built once, solved from many starts).

    Epsilon-constraint hook (for Pareto sweeps): with ``secondary`` weights, a second
    normalised objective J2_i = sum_k w2_k term_k / ref_k is aggregated the same way
    (mean / worst / cvar) into f2, the NLP objective becomes w_1 f1 + w_2 f2 with the
    weights an NLP parameter, and one constraint row f2 <= epsilon is added; both are set
    per solve (:meth:`solve_from`), so one compiled NLP serves a whole sweep. Without
    ``secondary`` the problem is exactly the plain one.

    The NLP's variables are x = [z, epigraph of f1, epigraph of f2]; its rows are the law's
    core constraints (:attr:`law_fn`), the epigraph rows of f1, those of f2, then f2.
    """

    def __init__(
        self,
        cfg: TuneConfig,
        scenarios: list[FlexibleLinkParams],
        *,
        mode: str | None = None,
        aggregate: str | None = None,
        use_jit: bool | None = None,
        secondary: ObjectiveWeights | None = None,
    ) -> None:
        t0 = time.perf_counter()
        if cfg.loop_model != "design":
            raise ConfigError(WEIGHTED_ON_DESIGN)
        self.cfg = cfg
        self.secondary = secondary
        self.mode = mode or cfg.mode
        self.aggregate = aggregate or cfg.aggregate
        self.scenarios = as_params(scenarios)
        self.map = GainMap(self.mode, cfg.start)
        if use_jit is None:
            use_jit = cfg.jit == "on" or (cfg.jit == "auto" and jit_available())
        self.use_jit = use_jit
        opts = ipopt_options(cfg)
        check_ipopt_options(opts)
        self.nz, self.N = self.map.size, len(scenarios)

        z = ca.MX.sym("z", self.nz)
        gains = self.map.gains_expr(z)
        p_nom = cfg.nominal.to_vector()
        K = cl_gain_function(cfg.friction)(gains, p_nom).T  # 4 x 1
        K0 = np.array(cl_gain_function(cfg.friction)(cfg.start.to_vector(), p_nom))
        # the normalising terms: the start gains on the nominal plant
        terms_fn = scenario_terms_function(cfg.smooth_spec, cfg.weights.peak_p)
        ref = np.array(terms_fn(K0.T, p_nom)[0]).ravel()
        J, J2 = self._law_functions(z, gains, K, ref, terms_fn)
        self.J_fn = ca.Function("scenario_objectives", [z], [J])
        self.K_fn = ca.Function("gain_row", [z], [K])
        x, f, g, nlp_p = self._assemble(z, J, J2)
        self.g_fn = ca.Function("constraints", [x], [g])
        self._build_solver({"x": x, "f": f, "g": g, **nlp_p}, opts, z, J, J2)
        self.build_time_s = time.perf_counter() - t0

    # ------------------------------------------------------------------ the build
    def _law_functions(
        self,
        z: ca.MX,
        gains: ca.MX,
        K: ca.MX,
        ref: np.ndarray,
        terms_fn: ca.Function,
    ) -> tuple[ca.MX, ca.MX | None]:
        """Everything that depends on the law, as a function of (gains, K): the normalised
        scenario objectives and the "core" constraints a result must meet (pole region, gain
        bounds, voltage), :attr:`law_fn`, used by the NLP, for feasibility checks and for
        loaded files. Returns J (1 x N) and, with a secondary objective, J2 at z."""
        cfg, secondary = self.cfg, self.secondary
        w = cfg.weights.vector()
        scale = np.where(w > 0, w / np.where(ref > 0, ref, 1.0), 0.0)
        self.reference_terms = dict(zip(TERM_NAMES, ref.tolist(), strict=True))
        if secondary is not None and secondary.peak_p != cfg.weights.peak_p:
            raise ConfigError(
                f"secondary objective: peak_p must equal objective.peak_p "
                f"({cfg.weights.peak_p}), got {secondary.peak_p}"
            )
        gs = ca.MX.sym("g", 5)
        Ks = ca.MX.sym("K", 4)
        terms, rows = self._core_rows(z, K, gs, Ks, terms_fn)
        core = [r[0] for r in rows]
        self.core_lo = np.concatenate([r[1] for r in rows]) if rows else np.zeros(0)
        self.core_hi = np.concatenate([r[2] for r in rows]) if rows else np.zeros(0)
        self.law_fn = ca.Function(
            "law_terms",
            [gs, Ks],
            [ca.mtimes(ca.DM(scale).T, terms), ca.vertcat(*core) if core else ca.MX(0, 1)],
        )
        J, self._core_z = self.law_fn(gains, K)  # J: 1 x N normalised objectives
        if secondary is None:
            return J, None
        w2 = secondary.vector()
        scale2 = np.where(w2 > 0, w2 / np.where(ref > 0, ref, 1.0), 0.0)
        self.secondary_law_fn = ca.Function(
            "secondary_terms", [gs, Ks], [ca.mtimes(ca.DM(scale2).T, terms)]
        )
        return J, self.secondary_law_fn(gains, K)

    def _core_rows(
        self, z: ca.MX, K: ca.MX, gs: ca.MX, Ks: ca.MX, terms_fn: ca.Function
    ) -> tuple[ca.MX, list[tuple[ca.MX, np.ndarray, np.ndarray]]]:
        """The scenario terms (4 x N) as expressions of ``Ks`` and the core constraint rows
        (expression of ``gs``/``Ks``, lower, upper bounds); sets :attr:`rh_fn` (the pole
        region at z, all > 0 inside) where there is one."""
        cfg, N = self.cfg, self.N
        rows: list[tuple[ca.MX, np.ndarray, np.ndarray]] = []
        self.rh_fn = None
        P = ca.DM(np.column_stack([p.to_vector() for p in self.scenarios]))
        terms, v_cmd = terms_fn.map(N, "thread", 2)(ca.repmat(Ks, 1, N), P)
        if cfg.sigma_min > 0 or math.isfinite(cfg.pole_speed_max):
            rh = routh_hurwitz_function(cfg.sigma_min, cfg.pole_speed_max).map(N)(
                ca.repmat(Ks, 1, N), P
            )
            rows.append((ca.vec(rh), np.zeros(rh.numel()), np.full(rh.numel(), np.inf)))
            self.rh_fn = ca.Function("rh_z", [z], [ca.Function("rh", [Ks], [rh])(K)])
        if self.mode == "all":  # the bounds are constant in mode epsilon,c0 (z bounds)
            rows.append(self.map.bound_rows(gs, cfg.bounds, cfg.margin))
        if cfg.voltage == "no_saturation":
            n = N * cfg.spec.n_steps
            rows.append((ca.vec(v_cmd) / cfg.spec.v_max, -np.ones(n), np.ones(n)))
        return terms, rows

    def _epigraph(self, J: ca.MX, suffix: str) -> _Epigraph:
        """The aggregate of J (1 x N) as NLP pieces: mean; worst (min tau with J_i <= tau);
        cvar (Rockafellar-Uryasev: min eta + sum s_i / ((1 - beta) N), J_i - eta <= s_i,
        s_i >= 0)."""
        N = self.N
        if self.aggregate == "mean":
            return _Epigraph([], ca.sum2(J) / N, None, np.zeros(0), np.zeros(0))
        if self.aggregate == "worst":
            tau = ca.MX.sym("tau" + suffix)
            return _Epigraph([tau], tau, J.T - tau, np.array([-np.inf]), np.array([np.inf]))
        eta = ca.MX.sym("eta" + suffix)
        s = ca.MX.sym("s" + suffix, N)
        return _Epigraph(
            [eta, s],
            eta + ca.sum1(s) / ((1.0 - self.cfg.cvar_beta) * N),
            J.T - eta - s,
            np.concatenate([[-np.inf], np.zeros(N)]),
            np.concatenate([[np.inf], np.full(N, np.inf)]),
        )

    def _assemble(
        self, z: ca.MX, J: ca.MX, J2: ca.MX | None
    ) -> tuple[ca.MX, ca.MX, ca.MX, dict[str, ca.MX]]:
        """x, f, g and the parameters of the NLP (class docstring); sets the bounds
        ``xlo``/``xhi``, ``glo``/``ghi`` and, with a secondary objective, :attr:`J2_fn`."""
        parts = [self._epigraph(J, "")]
        if J2 is not None:
            parts.append(self._epigraph(J2, "2"))
        variables = [z] + [v for p in parts for v in p.variables]
        x = ca.vertcat(*variables) if len(variables) > 1 else z
        zlo, zhi = self.map.box(self.cfg.bounds, self.cfg.margin)
        self.xlo = np.concatenate([zlo, *(p.lo for p in parts)])
        self.xhi = np.concatenate([zhi, *(p.hi for p in parts)])
        cons, cons_lo, cons_hi = [self._core_z], [self.core_lo], [self.core_hi]
        for p in parts:
            if p.rows is not None:
                cons.append(p.rows)
                cons_lo.append(np.full(self.N, -np.inf))
                cons_hi.append(np.full(self.N, 0.0))
        f, nlp_p = parts[0].value, {}
        if J2 is not None:
            # the parametric objective w_1 f1 + w_2 f2 and the row f2 <= epsilon (last row)
            weights_p = ca.MX.sym("objective_weights", 2)
            f = weights_p[0] * f + weights_p[1] * parts[1].value
            nlp_p = {"p": weights_p}
            self.J2_fn = ca.Function("secondary_objectives", [z], [J2])
            cons.append(parts[1].value)
            cons_lo.append(np.array([-np.inf]))
            cons_hi.append(np.array([np.inf]))
        self.glo, self.ghi = np.concatenate(cons_lo), np.concatenate(cons_hi)
        return x, f, ca.vertcat(*cons), nlp_p

    def _build_solver(
        self, nlp: dict[str, ca.MX], opts: dict[str, Any], z: ca.MX, J: ca.MX, J2: ca.MX | None
    ) -> None:
        """The IPOPT solver; with JIT, the objectives and the solver's functions compiled."""
        if not self.use_jit:
            self.solver = ca.nlpsol("cltune", "ipopt", nlp, opts)
            return
        opts = {**opts, **jit_options()}
        with jit_workdir():
            self.J_fn = ca.Function("scenario_objectives", [z], [J], jit_options())
            if J2 is not None:
                self.J2_fn = ca.Function("secondary_objectives", [z], [J2], jit_options())
            self.solver = ca.nlpsol("cltune", "ipopt", nlp, opts)

    def aggregate_value(self, J: np.ndarray) -> float:
        """The robust aggregate of normalised scenario objectives ``J`` (shape (N,)).

        ``cvar`` is the Rockafellar-Uryasev value min_eta eta + sum((J - eta)+)/((1-beta) N),
        the quantity the NLP minimises (the mean of the worst (1-beta) N values when that
        is a whole number).
        """
        J = np.asarray(J, dtype=float).ravel()
        if self.aggregate == "mean":
            return float(np.mean(J))
        if self.aggregate == "worst":
            return float(np.max(J))
        if not np.all(np.isfinite(J)):
            return math.inf
        denom = (1.0 - self.cfg.cvar_beta) * J.size
        # convex and piecewise linear in eta: the minimum sits at one of the J values
        return float(min(eta + np.sum(np.maximum(J - eta, 0.0)) / denom for eta in J))

    def objectives_of_law(self, K: np.ndarray, gains: CLGains | None = None) -> np.ndarray:
        """Normalised objective of every scenario for any gain row K (e.g. a loaded file)."""
        g = (gains or self.cfg.start).to_vector()
        return np.array(self.law_fn(g, np.asarray(K, dtype=float))[0]).ravel()

    def law_violation(self, gains: CLGains, K: np.ndarray) -> float:
        """Largest violation of this problem's constraints by (gains, K); 0 when feasible.

        Covers the pole region (Routh-Hurwitz and, exactly, eigenvalues), the gain bounds,
        the (40) margin and, with ``no_saturation``, the voltage limit.
        """
        g = gains.to_vector()
        c = np.array(self.law_fn(g, np.asarray(K, dtype=float))[1]).ravel()
        viol = float(np.max(np.concatenate([[0.0], self.core_lo - c, c - self.core_hi])))
        for name in ("a2", "a3", "epsilon", "c0"):
            lo_b, hi_b = self.cfg.bounds[name]
            v = getattr(gains, name)
            viol = max(viol, lo_b - v, v - hi_b)
        if positivity_violations(*g, margin=self.cfg.margin):
            viol = max(viol, 1.0)
        re, radius = pole_extremes(K, self.scenarios)
        viol = max(viol, re + self.cfg.sigma_min if re >= -self.cfg.sigma_min else 0.0)
        if radius > self.cfg.pole_speed_max * (1 + 1e-6):
            viol = max(viol, radius / self.cfg.pole_speed_max - 1)
        return viol

    def objectives(self, z: np.ndarray) -> np.ndarray:
        """Normalised objective of every scenario at z, shape (N,)."""
        return np.array(self.J_fn(z)).ravel()

    def max_real_part(self, z: np.ndarray) -> float:
        """Largest real part of the linear closed-loop poles over the scenarios at z [1/s]."""
        K = np.array(self.K_fn(z)).ravel()
        return pole_extremes(K, self.scenarios)[0]

    def secondary_objectives(self, z: np.ndarray) -> np.ndarray:
        """Normalised second objective of every scenario at z, shape (N,) (needs
        ``secondary``)."""
        if self.secondary is None:
            raise ConfigError("secondary_objectives: this problem has no secondary objective")
        return np.array(self.J2_fn(z)).ravel()

    def evaluate(
        self,
        z: np.ndarray,
        *,
        epsilon: float = math.inf,
        weights: tuple[float, float] = (1.0, 0.0),
    ) -> tuple[CLGains | None, float, float]:
        """(gains, robust objective, constraint violation) at z; (None, inf, inf) if invalid.

        With a secondary objective the objective is w_1 f1 + w_2 f2 and the violation
        includes f2 - epsilon.
        """
        try:
            gains = self.map.to_gains(z)
        except GainsError:
            return None, math.inf, math.inf
        K = np.array(self.K_fn(z)).ravel()
        obj = self.aggregate_value(self.objectives(z))
        viol = self.law_violation(gains, K)
        if self.secondary is not None:
            f2 = self.aggregate_value(self.secondary_objectives(z))
            obj = weights[0] * obj + weights[1] * f2
            viol = max(viol, f2 - epsilon if f2 > epsilon else 0.0)
        return gains, (obj if math.isfinite(obj) else math.inf), viol

    def _aux0(self, J: np.ndarray) -> np.ndarray:
        """Start values of the epigraph variables of one aggregate of J."""
        if self.aggregate == "mean":
            return np.zeros(0)
        if self.aggregate == "worst":
            return np.array([J.max()])
        eta = float(np.quantile(J, self.cfg.cvar_beta))
        return np.concatenate([[eta], np.maximum(J - eta, 0.0)])

    def _x0(self, z0: np.ndarray) -> np.ndarray:
        parts = [z0, self._aux0(self.objectives(z0))]
        if self.secondary is not None:
            parts.append(self._aux0(self.secondary_objectives(z0)))
        return np.concatenate(parts)

    def solve_from(
        self,
        z0: np.ndarray,
        index: int = 0,
        *,
        epsilon: float = math.inf,
        weights: tuple[float, float] = (1.0, 0.0),
    ) -> StartResult:
        """Run IPOPT from z0; keep the start itself if it is feasible and IPOPT's end is not
        (or is worse), so a feasible warm start is never lost to an early stop.

        ``epsilon`` and ``weights`` apply only with a secondary objective: minimise
        w_1 f1 + w_2 f2 subject to f2 <= epsilon.
        """
        z0 = np.clip(np.asarray(z0, dtype=float), self.xlo[: self.nz], self.xhi[: self.nz])
        t0 = time.perf_counter()
        ubg, extra_args = self.ghi, {}
        if self.secondary is not None:
            ubg = self.ghi.copy()
            ubg[-1] = epsilon
            extra_args = {"p": np.asarray(weights, dtype=float)}
        sol = self.solver(
            x0=self._x0(z0), lbx=self.xlo, ubx=self.xhi, lbg=self.glo, ubg=ubg, **extra_args
        )
        elapsed = time.perf_counter() - t0
        stats = self.solver.stats()
        status = str(stats["return_status"])
        z = np.array(sol["x"]).ravel()[: self.nz]
        gains, obj, viol = self.evaluate(z, epsilon=epsilon, weights=weights)
        feasible = gains is not None and viol <= FEAS_TOL and math.isfinite(obj)
        g0, obj0, viol0 = self.evaluate(z0, epsilon=epsilon, weights=weights)
        if (
            g0 is not None
            and viol0 <= FEAS_TOL
            and math.isfinite(obj0)
            and (not feasible or obj0 < obj)
        ):
            z, gains, obj, viol, feasible = z0, g0, obj0, viol0, True
            status = f"{status} (start kept: feasible and better)"
        start = self.map.to_vector(z0)
        return StartResult(
            index=index,
            start_gains=dict(zip(("a1", "a2", "a3", "epsilon", "c0"), start.tolist(), strict=True)),
            gains=gains,
            objective=obj,
            status=status,
            feasible=bool(feasible),
            iterations=int(stats.get("iter_count", 0)),
            time_s=elapsed,
            max_violation=viol,
            max_real_part=self.max_real_part(z),
        )


def _starts(problem: TuneProblem, cfg: TuneConfig, warm: list[CLGains]) -> list[np.ndarray]:
    """The start gains, the warm starts (e.g. the epsilon,c0 optimum for mode ``all``), then
    quasi-random starts (Sobol, seeded) at which every scenario simulates to finite numbers
    and, where pole constraints are on, meets them: a start the integrator cannot follow, or
    deep in the infeasible region, wastes IPOPT's time."""
    starts = [problem.map.from_gains(cfg.start)]
    starts += [problem.map.from_gains(g) for g in warm]
    n_fixed = len(starts)
    if cfg.multistart:
        lo, hi = problem.map.multistart_box(cfg.bounds, cfg.margin)
        with warnings.catch_warnings():  # Sobol balance warning for counts not 2^k
            warnings.simplefilter("ignore", UserWarning)
            u = qmc.Sobol(problem.nz, scramble=True, seed=cfg.seed).random(16 * cfg.multistart)
        for ui in u:
            z = lo + ui * (hi - lo)
            # the cheap stability test first: the objectives simulate every scenario
            if problem.rh_fn is not None and not np.all(np.array(problem.rh_fn(z)) > 0):
                continue
            if not np.all(np.isfinite(problem.objectives(z))):
                continue
            starts.append(z)
            if len(starts) == cfg.multistart + n_fixed:
                break
    return starts


def build_problem(
    cfg: TuneConfig,
    scenarios: list[FlexibleLinkParams],
    *,
    mode: str | None = None,
    aggregate: str | None = None,
    use_jit: bool | None = None,
    progress: Progress = lambda _: None,
    secondary: ObjectiveWeights | None = None,
) -> TuneProblem:
    """A :class:`TuneProblem`, JIT-compiled when possible, falling back to the VM on failure.

    ``secondary`` adds the epsilon-constraint hook (see :class:`TuneProblem`).
    """
    kw = {"mode": mode, "aggregate": aggregate, "secondary": secondary}
    try:
        return TuneProblem(cfg, scenarios, use_jit=use_jit, **kw)
    except RuntimeError as exc:
        if use_jit is False or cfg.jit == "on":
            raise
        progress(
            f"tune: JIT compilation failed ({str(exc).splitlines()[0][:120]}); "
            "falling back to CasADi's virtual machine"
        )
        return TuneProblem(cfg, scenarios, use_jit=False, **kw)


def tune(
    cfg: TuneConfig,
    scenarios: list[FlexibleLinkParams],
    *,
    mode: str | None = None,
    aggregate: str | None = None,
    progress: Progress = lambda _: None,
    use_jit: bool | None = None,
    problem: TuneProblem | None = None,
    warm_starts: list[CLGains] | None = None,
) -> TuneResult:
    """Tune the CL gains robustly over ``scenarios`` (multistart IPOPT, best feasible kept).

    Starts: the config's start gains, then ``warm_starts`` (gains with the start's a1; an
    epsilon,c0 result is a point of mode ``all``, so mode ``all`` can only improve on it),
    then ``cfg.multistart`` quasi-random starts. Pass a prebuilt ``problem`` to reuse it.
    """
    t0 = time.perf_counter()
    mode = mode or cfg.mode
    aggregate = aggregate or cfg.aggregate
    if problem is None:
        progress(f"tune [{mode}, {aggregate}]: building the NLP over {len(scenarios)} scenarios")
        problem = build_problem(
            cfg, scenarios, mode=mode, aggregate=aggregate, use_jit=use_jit, progress=progress
        )
    progress(
        f"tune [{mode}, {aggregate}]: NLP over {problem.N} scenarios "
        f"({'JIT-compiled' if problem.use_jit else 'VM'}, built in {problem.build_time_s:.1f} s)"
    )
    start_obj = problem.aggregate_value(problem.objectives(problem.map.from_gains(cfg.start)))
    results = []
    starts = _starts(problem, cfg, [g for g in (warm_starts or []) if g.a1 == cfg.start.a1])
    with counting(progress, len(starts), f"tune [{mode}] starts") as advance:
        for i, z0 in enumerate(starts):
            r = problem.solve_from(z0, index=i)
            results.append(r)
            progress(_start_line(r, len(starts), mode))
            advance()
    common = {
        "start_objective": start_obj,
        "iterations": sum(r.iterations for r in results),
        "time_s": time.perf_counter() - t0,
        "starts": results,
        "jit": problem.use_jit,
        "mode": mode,
        "aggregate": aggregate,
    }
    return _best_of(results, common)


def _start_line(r: StartResult, n_starts: int, mode: str) -> str:
    """The progress line of one start: objective, feasibility, status, the gains found."""
    g = r.gains
    if g is None:
        desc = "-"
    else:
        desc = f"eps={g.epsilon:.4g}, c0={g.c0:.4g}"
        if mode == "all":
            desc += f", a2={g.a2:.4g}, a3={g.a3:.4g}"
    return (
        f"  start {r.index + 1}/{n_starts}: objective {r.objective:.4f} "
        f"({'feasible' if r.feasible else 'INFEASIBLE'}, {r.status}, "
        f"{r.iterations} it, {r.time_s:.1f} s) {desc}"
    )


def _best_of(results: list[StartResult], common: dict) -> TuneResult:
    """The TuneResult of the multistart: the best feasible start, or the failure naming the
    closest start's violation."""
    feasible = [r for r in results if r.feasible]
    if not feasible:
        closest = min(results, key=lambda r: r.max_violation)
        return TuneResult(
            success=False,
            status="no feasible start",
            gains=None,
            objective=math.inf,
            message=f"no start reached a feasible point in {len(results)} starts "
            f"(best violation {closest.max_violation:.3g})",
            **common,
        )
    best = min(feasible, key=lambda r: r.objective)
    return TuneResult(
        success=True,
        status=best.status,
        gains=best.gains,
        objective=best.objective,
        message=f"best of {len(results)} starts: start {best.index + 1}, "
        f"objective {best.objective:.4f} (start gains {common['start_objective']:.4f})",
        **common,
    )
