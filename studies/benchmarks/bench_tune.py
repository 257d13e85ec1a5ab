"""Benchmarks of the cltune tuner: ratios measured in one run (docs/design.md section 10).

Run from the repository root (about 3-4 minutes on an idle 2-core machine)::

    python studies/benchmarks/bench_tune.py

Three benchmarks, printed in this order after the machine and library versions:

1. Global quality: the weighted job's robust tune on the design model (mode ``epsilon,c0``,
   then mode ``all`` warm-started from it, as :func:`tuner.tuning.job.run_tune_job` does) against
   ``scipy.optimize.differential_evolution`` on the same robust objective, the same
   scenarios, the same z coordinates and the same constraints (as a penalty).
2. Speed of one objective + gradient evaluation over 64 scenarios x 4 s at 1 ms: a CasADi
   function built from :class:`tuner.tuning.optimiser.TuneProblem` (JIT and virtual machine)
   against what a user would write without cltune (``scipy.integrate.solve_ivp`` per
   scenario, the objective in numpy, forward finite differences over z).
3. The whole default job, ``run_tune_job(load_tune_config(), out)``, end to end in a fresh
   interpreter, and its hold-out comparison of the tuned gains with the paper's.

Outputs (the job's folder, ``bench_tune.json`` with every figure printed, CasADi's JIT
scratch files) go to ``runs/bench_tune/`` (git-ignored), or ``--out``.
"""

from __future__ import annotations

import argparse
import inspect
import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import scipy
from scipy.integrate import solve_ivp
from scipy.optimize import differential_evolution

from plant.parameters import FlexibleLinkParams
from tuner.control.cl_gains import GAIN_NAMES, positivity_violations
from tuner.sim.native import jit_available, jit_options
from tuner.tuning.config import TuneConfig, load_tune_config
from tuner.tuning.job import run_tune_job
from tuner.tuning.objective import ABS_SMOOTHING, TERM_NAMES
from tuner.tuning.optimiser import TuneProblem, build_problem, tune

WEIGHTED = {"tune": {"objective": "weighted"}, "loop": {"model": "design"}}
"""The study's overrides for the weighted objective (its one model, the design model)."""

REPO = Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO / "runs" / "bench_tune"
QUALITY_TOL = 0.05
"""cltune passes benchmark 1 when its objective is <= (1 + QUALITY_TOL) x DE's."""
SPEED_TARGET = 50.0
"""Target of benchmark 2: baseline time / cltune (JIT) time."""
JOB_TARGET_S = 60.0
"""Target of benchmark 3: the whole default job [s]."""
AGREE_TOL = 1e-3
"""Largest relative difference between the two implementations' scenario objectives."""
PENALTY = 1e3
"""Value added to the constraint violation of an infeasible point in the DE objective; the
feasible objective values are O(0.1..10), so every feasible point beats every infeasible one."""
FD_STEP = 1e-3
"""Forward-difference step in z (log coordinates: a 0.1% change of the gain combination);
about sqrt(rtol) of the baseline integrator, so truncation and integration noise balance."""


# --------------------------------------------------------------------------- helpers
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _header(title: str) -> None:
    print()
    print("=" * 88)
    print(title)
    print(f"({_load()}: other processes on this machine distort the timings)")
    print("=" * 88, flush=True)


def _gains_text(g: np.ndarray) -> str:
    return ", ".join(f"{n}={v:.6g}" for n, v in zip(GAIN_NAMES, g, strict=True))


def _load() -> str:
    try:
        return "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "load average unavailable"


class Timing:
    """Wall-clock and process CPU time of repeated calls (median and min of each).

    CPU time counts every thread of this process: for a single-threaded call it is the wall
    time without contention from other processes; for a 2-thread call up to twice it.
    """

    def __init__(self, fn: Any, repeats: int) -> None:
        self.wall: list[float] = []
        self.cpu: list[float] = []
        for _ in range(repeats):
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            self.wall.append(time.perf_counter() - w0)
            self.cpu.append(time.process_time() - c0)

    @property
    def median(self) -> float:
        return statistics.median(self.wall)

    @property
    def cpu_median(self) -> float:
        return statistics.median(self.cpu)

    def text(self, scale: float = 1e3, unit: str = "ms", digits: int = 1) -> str:
        d = digits
        return (
            f"{scale * self.median:.{d}f} {unit} wall (median of {len(self.wall)}, min "
            f"{scale * min(self.wall):.{d}f}; CPU {scale * self.cpu_median:.{d}f} {unit})"
        )


# --------------------------------------------------------------------------- benchmark 1
class PenalisedObjective:
    """The NLP of mode ``all`` as one scalar for DE: the robust aggregate
    ``problem.aggregate_value(problem.objectives(z))`` at feasible z; PENALTY + the total
    constraint violation elsewhere (Deb's feasibility rule folded into one number; the
    objective is not even simulated at an infeasible point).

    The constraints are those of :class:`TuneProblem` in mode ``all``: every scenario's
    Routh-Hurwitz conditions (poles with Re s < -sigma_min and |s| < pole_speed_max), the
    bounds on a2, a3, epsilon, c0, and (40) with the margin.
    """

    def __init__(self, problem: TuneProblem, cfg: TuneConfig) -> None:
        self.problem, self.cfg = problem, cfg
        m = cfg.margin
        (lo2, hi2), (lo3, hi3) = cfg.bounds["a2"], cfg.bounds["a3"]
        (lo_e, hi_e), (lo_c, hi_c) = cfg.bounds["epsilon"], cfg.bounds["c0"]
        self.lo = np.array([lo2, max(lo3, m), math.log(max(lo_e, m)), math.log(max(lo_c, m))])
        self.hi = np.array([hi2, hi3, math.log(hi_e), math.log(hi_c)])
        self.scale = np.maximum(np.abs(self.hi - self.lo), 1.0)
        self.nfev = 0
        self.n_feasible = 0
        self.time_s = 0.0

    def violation(self, z: np.ndarray) -> float:
        """Total violation (0 when feasible), each constraint in O(1) units."""
        rh = (
            np.array(self.problem.rh_fn(z)).ravel()
            if self.problem.rh_fn is not None
            else np.zeros(0)
        )
        v = float(np.sum(np.maximum(-rh, 0.0)) + np.count_nonzero(rh <= 0) * 1e-6)
        g = self.problem.map.to_vector(z)
        if not np.all(np.isfinite(g)) or g[3] <= 0 or g[4] <= 0:
            return v + 1.0
        c = np.array([g[1], g[2], math.log(g[3]), math.log(g[4])])
        v += float(np.sum((np.maximum(self.lo - c, 0) + np.maximum(c - self.hi, 0)) / self.scale))
        if positivity_violations(*g, margin=self.cfg.margin):
            v += 1.0
        return v

    def __call__(self, z: np.ndarray) -> float:
        t0 = time.perf_counter()
        self.nfev += 1
        v = self.violation(z)
        if v > 0:
            out = PENALTY + v
        else:
            J = self.problem.objectives(z)
            self.n_feasible += 1
            out = self.problem.aggregate_value(J) if np.all(np.isfinite(J)) else 10 * PENALTY
        self.time_s += time.perf_counter() - t0
        return out


def bench_quality(cfg: TuneConfig, args: argparse.Namespace) -> dict[str, Any]:
    _header("1. Global quality: cltune (multistart IPOPT) vs differential evolution")
    scenarios = cfg.box.sample(
        cfg.scenarios, seed=cfg.seed, method=cfg.sampler, corners=cfg.corners
    )
    print(
        f"default study: {len(scenarios)} scenarios ({cfg.sampler}, seed {cfg.seed}), "
        f"aggregate {cfg.aggregate!r}, multistart {cfg.multistart}, "
        f"sigma_min {cfg.sigma_min:g}, pole_speed_max {cfg.pole_speed_max:g}",
        flush=True,
    )
    t0 = time.perf_counter()
    p_ec = build_problem(cfg, scenarios, mode="epsilon,c0")
    r_ec = tune(cfg, scenarios, mode="epsilon,c0", problem=p_ec)
    problem = build_problem(cfg, scenarios, mode="all")
    warm = [r_ec.gains] if r_ec.gains is not None else []
    r_all = tune(cfg, scenarios, mode="all", problem=problem, warm_starts=warm)
    t_cltune = time.perf_counter() - t0
    if r_all.gains is None:
        print(f"cltune FAILED: {r_all.message}")
        return {"cltune_success": False, "message": r_all.message}
    z_cl = problem.map.from_gains(r_all.gains)
    J_cl = problem.aggregate_value(problem.objectives(z_cl))
    print(
        f"cltune: epsilon,c0 then all: {r_all.message}; "
        f"{r_ec.iterations + r_all.iterations} IPOPT iterations over "
        f"{len(r_ec.starts) + len(r_all.starts)} starts, {t_cltune:.1f} s with the two builds "
        f"({'JIT' if problem.use_jit else 'VM'})",
        flush=True,
    )

    lo, hi = problem.map.multistart_box(cfg.bounds, cfg.margin)
    fobj = PenalisedObjective(problem, cfg)
    pop = args.de_popsize * problem.nz
    print(
        f"DE: best1bin, popsize {args.de_popsize} (x {problem.nz} = {pop}), "
        f"maxiter {args.de_maxiter}, tol = atol = 0 (the whole budget, "
        f"{pop * (args.de_maxiter + 1)} evaluations), polish off, seed {args.de_seed}; "
        "bounds: GainMap.multistart_box (start z +- ln 100 per coordinate); "
        "constraints as a penalty",
        flush=True,
    )
    seed_kw = "rng" if "rng" in inspect.signature(differential_evolution).parameters else "seed"
    t0 = time.perf_counter()
    de = differential_evolution(
        fobj,
        bounds=list(zip(lo, hi, strict=True)),
        maxiter=args.de_maxiter,
        popsize=args.de_popsize,
        tol=0.0,
        atol=0.0,
        polish=False,
        init="latinhypercube",
        **{seed_kw: args.de_seed},
    )
    t_de = time.perf_counter() - t0
    z_de = np.array(de.x, dtype=float)
    feasible_de = fobj.violation(z_de) == 0
    J_de = problem.aggregate_value(problem.objectives(z_de)) if feasible_de else math.inf
    at_edge = [
        i
        for i in range(problem.nz)
        if min(z_de[i] - lo[i], hi[i] - z_de[i]) < 1e-3 * (hi[i] - lo[i])
    ]
    print(
        f"DE: {de.message.strip()} {fobj.nfev} evaluations ({fobj.n_feasible} feasible, "
        f"simulated), {t_de:.1f} s ({1e3 * fobj.time_s / max(fobj.nfev, 1):.1f} ms each on "
        f"average); best {'feasible' if feasible_de else 'INFEASIBLE'}"
        + (f"; at the box edge in z[{at_edge}]" if at_edge else "; inside the box"),
        flush=True,
    )
    # IPOPT from DE's point: is DE's basin a better local optimum the multistart missed?
    r_pol = problem.solve_from(z_de, index=99)
    z_pol = problem.map.from_gains(r_pol.gains) if r_pol.gains is not None else None

    rows = [("cltune (tune, mode all)", z_cl, J_cl), ("DE", z_de, J_de)]
    if z_pol is not None and r_pol.feasible:
        rows.append(("IPOPT from DE's best", z_pol, r_pol.objective))
    print()
    print(f"{'':26s} {'objective':>10s}  {'max Re(pole)':>12s}  gains")
    for name, z, J in rows:
        print(
            f"{name:26s} {J:10.5f}  {problem.max_real_part(z):12.4f}  "
            f"{_gains_text(problem.map.to_vector(z))}"
        )
    ratio = J_cl / J_de if math.isfinite(J_de) else math.nan  # nan: DE found no feasible point
    ok = J_cl <= (1 + QUALITY_TOL) * J_de
    print()
    print(f"objective cltune = {J_cl:.6f}, DE = {J_de:.6f}, ratio cltune/DE = {ratio:.4f}")
    print(
        f"[{'PASS' if ok else 'FAIL'}] cltune within {100 * QUALITY_TOL:.0f}% of DE (or better)",
        flush=True,
    )
    return {
        "cltune_objective": J_cl,
        "cltune_z": z_cl.tolist(),
        "cltune_gains": problem.map.to_vector(z_cl).tolist(),
        "cltune_time_s": t_cltune,
        "cltune_iterations": r_ec.iterations + r_all.iterations,
        "de_objective": J_de,
        "de_gains": problem.map.to_vector(z_de).tolist(),
        "de_evaluations": fobj.nfev,
        "de_feasible_evaluations": fobj.n_feasible,
        "de_time_s": t_de,
        "de_at_box_edge": at_edge,
        "ipopt_from_de_objective": r_pol.objective if r_pol.feasible else None,
        "ipopt_from_de_gains": problem.map.to_vector(z_pol).tolist() if z_pol is not None else None,
        "ratio_cltune_over_de": ratio,
        "pass": bool(ok),
    }


# --------------------------------------------------------------------------- benchmark 2
class NumpyBaseline:
    """The robust objective as a user would write it without cltune: the CL law (23) and the
    design model (28)-(33) in numpy, ``solve_ivp`` (RK45) per scenario, the objective terms of
    :mod:`tuner.tuning.objective` from the samples on the 1 ms grid, gradient by forward differences
    over z (5 solves per scenario)."""

    def __init__(self, cfg: TuneConfig, rtol: float = 1e-6, atol: float = 1e-9) -> None:
        self.cfg, self.rtol, self.atol = cfg, rtol, atol
        self.k, self.v_max, self.theta_d = cfg.smoothness, cfg.spec.v_max, cfg.spec.theta_d
        self.dt, self.n = cfg.spec.dt, cfg.spec.n_steps
        self.nfev = 0
        # normalisation: the start gains on the nominal plant (one solve, once)
        ref = self.terms(self.gain_row(cfg.start.to_vector()), cfg.nominal)
        w = cfg.weights.vector()
        self.reference = ref
        self.scale = np.where(w > 0, w / np.where(ref > 0, ref, 1.0), 0.0)

    @staticmethod
    def _model(p: FlexibleLinkParams) -> tuple[float, np.ndarray, np.ndarray, float]:
        J_link = p.m_link * p.L_link**2 / 3.0
        M = np.array([[J_link, J_link], [J_link, J_link + p.J_hub]])
        beta = p.eta_m * p.eta_g * p.K_t * p.K_g / p.R_m
        D_eq = p.B_eq + p.eta_m * p.eta_g * p.K_t * p.K_g**2 * p.K_m / p.R_m
        return J_link, M, np.array([0.0, beta]), D_eq

    def gains(self, z: np.ndarray) -> np.ndarray:
        """z -> (a1, a2, a3, eps, c0) of mode ``all`` (a1 fixed at the start's)."""
        a1 = self.cfg.start.a1
        a2 = math.exp(z[0]) - a1
        a3 = (a2**2 + math.exp(z[1])) / a1
        return np.array([a1, a2, a3, math.exp(z[2] + z[0] - z[1]), math.exp(z[3] + z[1] - z[0])])

    def gain_row(self, g: np.ndarray) -> np.ndarray:
        """K of eq. (23) for gains g on the nominal plant (compensate friction), by
        evaluating the (linear) law at the unit error states."""
        a1, a2, a3, eps, c0 = g
        p = self.cfg.nominal
        J_link, M, W, D_eq = self._model(p)
        M_hat_inv = np.array([[a1, a2], [a2, a3]])
        W_hat = np.linalg.inv(M_hat_inv) @ np.linalg.solve(M, W)
        r = (a2 + a3) / (a1 + a2)
        MMi = M @ M_hat_inv
        K = np.empty(4)
        for i, e in enumerate(np.eye(4)):
            q, qd = e[:2], e[2:]
            grad_U = np.array([p.K_st * q[0], 0.0])
            s = q[1] - r * q[0]
            grad_U_hat = np.array([p.K_st * q[0] / ((a1 + a2) * J_link) - eps * r * s, eps * s])
            F = np.array([0.0, -D_eq * qd[1]]) if self.cfg.friction == "compensate" else 0.0
            u_hat = -c0 * (W_hat @ qd)
            K[i] = W @ ((grad_U - F) - MMi @ grad_U_hat + MMi @ W_hat * u_hat) / (W @ W)
        return K

    def _ab(self, p: FlexibleLinkParams) -> tuple[np.ndarray, np.ndarray]:
        _, M, W, D_eq = self._model(p)
        Mi = np.linalg.inv(M)
        A = np.zeros((4, 4))
        A[0, 2] = A[1, 3] = 1.0
        A[2:, :2] = -Mi @ np.array([[p.K_st, 0.0], [0.0, 0.0]])
        A[2:, 2:] = -Mi @ np.array([[0.0, 0.0], [0.0, D_eq]])
        return A, np.concatenate([[0.0, 0.0], Mi @ W])

    def terms(self, K: np.ndarray, p: FlexibleLinkParams) -> np.ndarray:
        """(itae, alpha_peak, alpha_ise, effort) of one scenario, one solve_ivp."""
        A, B = self._ab(p)
        k, vm = self.k, self.v_max
        xd = np.array([0.0, self.theta_d, 0.0, 0.0])

        def softplus(u: float) -> float:
            return (max(k * u, 0.0) + math.log1p(math.exp(-abs(k * u)))) / k

        def rhs(_t: float, x: np.ndarray) -> np.ndarray:
            v = float(K @ (x - xd))
            return A @ x + B * (v - softplus(v - vm) + softplus(-v - vm))

        T = self.n * self.dt
        t = np.linspace(0.0, T, self.n + 1)
        sol = solve_ivp(
            rhs, (0.0, T), np.zeros(4), method="RK45", t_eval=t, rtol=self.rtol, atol=self.atol
        )
        self.nfev += sol.nfev
        X = sol.y
        alpha, err = X[0, 1:], X[0, 1:] + X[1, 1:] - self.theta_d
        v_cmd = K @ (X[:, :-1] - xd[:, None])
        pp = self.cfg.weights.peak_p
        return np.array(
            [
                np.sum(t[1:] * np.sqrt(err**2 + ABS_SMOOTHING**2)) * self.dt,
                (np.sum(alpha**pp) * self.dt / T) ** (1.0 / pp),
                np.sum(alpha**2) * self.dt,
                np.sum(v_cmd**2) * self.dt / T,
            ]
        )

    def objectives(self, z: np.ndarray, scenarios: list[FlexibleLinkParams]) -> np.ndarray:
        K = self.gain_row(self.gains(z))
        return np.array([self.scale @ self.terms(K, p) for p in scenarios])

    def value_and_gradient(
        self, z: np.ndarray, scenarios: list[FlexibleLinkParams]
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """Mean objective, its forward-difference gradient, and the scenario objectives."""
        J = self.objectives(z, scenarios)
        f = float(np.mean(J))
        grad = np.empty(z.size)
        for i in range(z.size):
            zp = np.array(z, dtype=float)
            zp[i] += FD_STEP
            grad[i] = (float(np.mean(self.objectives(zp, scenarios))) - f) / FD_STEP
        return f, grad, J


def bench_speed(cfg: TuneConfig, args: argparse.Namespace, z_tuned: Any) -> dict[str, Any]:
    _header("2. One objective + gradient over 64 scenarios x 4 s at 1 ms")
    n_scen = 64
    scenarios = cfg.box.sample(n_scen, seed=cfg.seed, method=cfg.sampler)
    spec = cfg.spec
    print(
        f"{n_scen} scenarios ({cfg.sampler}, seed {cfg.seed}), {spec.duration:g} s at "
        f"{spec.dt * 1e3:g} ms ({spec.n_steps} RK4 steps each), smooth clamp k = "
        f"{cfg.smoothness:g}/V, mean of the normalised scenario objectives, gradient in z (4)",
        flush=True,
    )
    t0 = time.perf_counter()
    prob = TuneProblem(cfg, scenarios, mode="all", aggregate="mean", use_jit=False)
    z = ca.MX.sym("z", prob.nz)
    f = ca.sum2(prob.J_fn(z)) / prob.N
    outs = [f, ca.gradient(f, z)]
    fg_vm = ca.Function("mean_objective_and_gradient", [z], outs, ["z"], ["f", "grad"])
    t_build = time.perf_counter() - t0
    fg_jit, t_jit_build = None, math.nan
    if jit_available():
        t0 = time.perf_counter()
        fg_jit = ca.Function(
            "mean_objective_and_gradient", [z], outs, ["z"], ["f", "grad"], jit_options()
        )
        t_jit_build = time.perf_counter() - t0
    print(
        f"cltune: ca.Function(z -> mean J, gradient) from TuneProblem(64 scenarios, mode all) "
        f"built in {t_build:.2f} s; JIT compile (-O2) "
        + (f"{t_jit_build:.2f} s" if fg_jit is not None else "unavailable (no C compiler)")
        + "; TuneProblem maps the scenarios over 2 threads (VM and JIT code alike), the "
        "baseline is serial Python: the wall ratio is what a user waits, the CPU-time ratio "
        "the per-core comparison",
        flush=True,
    )
    base = NumpyBaseline(cfg)
    ref_err = max(
        abs(base.reference[i] / prob.reference_terms[n] - 1) for i, n in enumerate(TERM_NAMES)
    )
    subset = scenarios[: args.baseline_scenarios]
    z_sub = ca.MX.sym("z", prob.nz)
    f_sub = ca.sum1(prob.J_fn(z_sub).T[: len(subset)]) / len(subset)
    g_sub_fn = ca.Function("subset_gradient", [z_sub], [ca.gradient(f_sub, z_sub)])
    base.objectives(prob.map.from_gains(cfg.start), subset[:1])  # warm-up (imports, caches)
    print(
        f"baseline: solve_ivp RK45 (rtol {base.rtol:g}, atol {base.atol:g}, t_eval on the "
        f"{spec.dt * 1e3:g} ms grid), numpy law/objective, forward differences (step "
        f"{FD_STEP:g} in z, 5 solves per scenario), timed on {len(subset)} scenarios "
        f"(median of {args.baseline_repeats}) and scaled x {n_scen}/{len(subset)}; "
        f"its normalisation matches cltune's to {ref_err:.1e} (relative)",
        flush=True,
    )

    points = {"start (paper gains)": prob.map.from_gains(cfg.start)}
    if z_tuned is not None:
        points["tuned (benchmark 1)"] = np.asarray(z_tuned, dtype=float)
    out: dict[str, Any] = {
        "build_s": t_build,
        "jit_compile_s": t_jit_build,
        "baseline_subset": len(subset),
        "points": {},
    }
    for name, zp in points.items():
        fg_vm(zp)  # warm-up
        tm_vm = Timing(lambda zp=zp: fg_vm(zp), args.vm_repeats)
        tm_jit = None
        if fg_jit is not None:
            fg_jit(zp)
            tm_jit = Timing(lambda zp=zp: fg_jit(zp), args.jit_repeats)
        t_vm = tm_vm.median
        t_jit = tm_jit.median if tm_jit is not None else math.nan
        f_cas, g_cas = (np.array(v).ravel() for v in fg_vm(zp))
        J_cas = prob.objectives(zp)[: len(subset)]
        g_cas_sub = np.array(g_sub_fn(zp)).ravel()
        nfev0 = base.nfev
        res: list[Any] = []
        tm_base = Timing(
            lambda zp=zp, res=res: res.append(base.value_and_gradient(zp, subset)),
            args.baseline_repeats,
        )
        t_sub = tm_base.median
        _, g_b, J_b = res[-1]
        nfev_solve = (base.nfev - nfev0) / (args.baseline_repeats * 5 * len(subset))
        t_base = t_sub * n_scen / len(subset)
        agree = float(np.max(np.abs(J_b / J_cas - 1)))
        g_err = float(np.linalg.norm(g_b - g_cas_sub) / np.linalg.norm(g_cas_sub))
        best = tm_jit or tm_vm
        ratio = t_base / best.median
        ratio_cpu = tm_base.cpu_median / best.cpu_median * n_scen / len(subset)
        print()
        print(f"at {name}: z = {np.array2string(zp, precision=4)}")
        print(f"  mean objective over 64 (cltune) = {f_cas[0]:.6f}; gradient {g_cas}")
        print(
            f"  scenario objectives, {len(subset)} subset scenarios: max |baseline/cltune - 1|"
            f" = {agree:.2e} [{'PASS' if agree <= AGREE_TOL else 'FAIL'}: <= {AGREE_TOL:g}]; "
            f"FD gradient vs CasADi gradient (subset mean): relative error {g_err:.2e}"
        )
        print(f"  cltune JIT:          {tm_jit.text() if tm_jit else 'unavailable'}")
        print(f"  cltune VM (jit off): {tm_vm.text()}; VM/JIT wall = {t_vm / t_jit:.1f}x")
        print(
            f"  baseline: {len(subset)} scenarios x 5 solves: {tm_base.text(1.0, 's', 3)}; "
            f"{1e3 * t_sub / (5 * len(subset)):.1f} ms and {nfev_solve:.0f} RHS calls per "
            f"solve -> {t_base:.2f} s wall scaled to 64"
        )
        print(
            f"  ratio baseline / cltune {'JIT' if tm_jit else 'VM'} = {ratio:.1f}x wall "
            f"[{'PASS' if ratio >= SPEED_TARGET else 'FAIL'}: target >= {SPEED_TARGET:g}x] "
            f"({ratio_cpu:.1f}x in CPU time);  baseline / cltune VM = {t_base / t_vm:.1f}x wall",
            flush=True,
        )
        out["points"][name] = {
            "z": zp.tolist(),
            "cltune_jit_s": t_jit,
            "cltune_jit_cpu_s": tm_jit.cpu_median if tm_jit else math.nan,
            "cltune_vm_s": t_vm,
            "cltune_vm_cpu_s": tm_vm.cpu_median,
            "baseline_subset_s": t_sub,
            "baseline_subset_cpu_s": tm_base.cpu_median,
            "ratio_cpu_baseline_over_jit": ratio_cpu,
            "baseline_64_s": t_base,
            "ratio_baseline_over_jit": ratio,
            "ratio_baseline_over_vm": t_base / t_vm,
            "max_rel_objective_difference": agree,
            "fd_gradient_rel_error": g_err,
            "baseline_rhs_calls_per_solve": nfev_solve,
        }
    return out


# --------------------------------------------------------------------------- benchmark 3
def _job_child(out: Path) -> None:
    """Run the default job in this (fresh) interpreter and print its timing as JSON."""
    t0, c0 = time.perf_counter(), time.process_time()
    outcome = run_tune_job(load_tune_config(), out)
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
    info = {"elapsed_s": elapsed, "cpu_s": cpu, "shipped": outcome.shipped}
    print("BENCH_JOB " + json.dumps(info))


def _change(new: float, old: float) -> str:
    if math.isinf(old) and math.isfinite(new):
        return "the other never settles on some plants (worst = inf), no finite ratio"
    if not (math.isfinite(old) and math.isfinite(new)) or new <= 0:
        return "no finite ratio"
    return f"{old / new:.1f}x smaller ({100 * (new / old - 1):+.0f}%)"


def bench_job(cfg: TuneConfig, out_dir: Path) -> dict[str, Any]:
    _header("3. The whole default job: run_tune_job(load_tune_config(), out)")
    job_out = out_dir / "job"
    shutil.rmtree(job_out, ignore_errors=True)  # a fresh folder: no existing gains.json
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--job-child", str(job_out)],
        capture_output=True,
        text=True,
        check=False,
    )
    wall = time.perf_counter() - t0
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("BENCH_JOB ")]
    if proc.returncode or not lines:
        print(f"job FAILED (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
        return {"success": False}
    info = json.loads(lines[-1].split(" ", 1)[1])
    ok = info["elapsed_s"] < JOB_TARGET_S
    print(
        f"run_tune_job: {info['elapsed_s']:.1f} s wall (shipped {info['shipped']}; "
        f"{info['cpu_s']:.1f} s CPU over its threads); {wall:.1f} s with interpreter start and "
        f"imports, in a fresh process  [{'PASS' if ok else 'FAIL'}: target < {JOB_TARGET_S:g} s]"
    )
    failed = job_out / "failed-metrics.json"  # a tune that exits 4 writes its run under this
    doc = json.loads((failed if failed.exists() else job_out / "metrics.json").read_text())
    table = doc["comparison"]
    solver = doc["solver"]["all"]
    print(f"job's tuned objective (mode all): {solver['objective']:.6f}; {solver['message']}")
    n_hold = table["tuned all"]["holdout"]["count"]
    print()
    print(f"hold-out set ({n_hold} fresh plants), exact metrics with the exact clamp:")
    print(f"{'controller':14s} {'worst settling [s]':>19s} {'settled':>8s} {'worst peak α':>13s}")
    rows = {}
    for key in ("tuned all", "paper eps=20", "paper eps=30"):
        h = table[key]["holdout"]
        rows[key] = {  # metrics.json writes inf as the string "inf"
            "worst_settling_s": float(h["settling_time_s"]["worst"]),
            "settled_fraction": float(h["settled_fraction"]),
            "worst_peak_tip_deflection_deg": float(h["peak_tip_deflection_deg"]["worst"]),
        }
        r = rows[key]
        print(
            f"{key:14s} {r['worst_settling_s']:19.3f} {100 * r['settled_fraction']:7.0f}% "
            f"{r['worst_peak_tip_deflection_deg']:9.2f} deg"
        )
    t = rows["tuned all"]
    for key in ("paper eps=20", "paper eps=30"):
        r = rows[key]
        print(
            f"tuned all vs {key}:\n"
            f"  worst settling time {t['worst_settling_s']:.3f} s vs "
            f"{r['worst_settling_s']:.3f} s "
            f"({_change(t['worst_settling_s'], r['worst_settling_s'])}"
            f"; settled within {cfg.spec.duration:g} s: {100 * t['settled_fraction']:.0f}% vs "
            f"{100 * r['settled_fraction']:.1f}% of the plants)\n"
            f"  worst peak tip deflection {t['worst_peak_tip_deflection_deg']:.2f} vs "
            f"{r['worst_peak_tip_deflection_deg']:.2f} deg "
            f"({_change(t['worst_peak_tip_deflection_deg'], r['worst_peak_tip_deflection_deg'])})"
        )
    return {
        "job_s": info["elapsed_s"],
        "job_cpu_s": info["cpu_s"],
        "job_wall_with_startup_s": wall,
        "pass": bool(ok),
        "job_objective": solver["objective"],
        "holdout": rows,
    }


# --------------------------------------------------------------------------- main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output folder (git-ignored)")
    ap.add_argument("--de-popsize", type=int, default=15, help="DE population per dimension")
    ap.add_argument("--de-maxiter", type=int, default=70, help="DE generations")
    ap.add_argument("--de-seed", type=int, default=0)
    ap.add_argument("--baseline-scenarios", type=int, default=8)
    ap.add_argument("--baseline-repeats", type=int, default=3)
    ap.add_argument("--jit-repeats", type=int, default=15)
    ap.add_argument("--vm-repeats", type=int, default=5)
    ap.add_argument("--job-child", type=Path, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.job_child is not None:
        _job_child(args.job_child)
        return 0

    out_dir = args.out.resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    os.chdir(out_dir)  # CasADi's shell JIT writes its scratch files to the working directory
    t_start = time.perf_counter()
    print("cltune tuner benchmarks (python studies/benchmarks/bench_tune.py)")
    print(f"platform: {platform.platform()}")
    print(f"cpu: {_cpu_model()}, {os.cpu_count()} logical cores")
    print(
        f"python {platform.python_version()}, casadi {ca.__version__}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}; C compiler for CasADi's JIT: "
        f"{'yes' if jit_available() else 'no'}"
    )
    # the weighted objective's one model: the design model (the default job is the spec job)
    cfg = load_tune_config(overrides=WEIGHTED)
    results: dict[str, Any] = {
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "casadi": ca.__version__,
    }
    results["quality"] = bench_quality(cfg, args)
    results["speed"] = bench_speed(cfg, args, results["quality"].get("cltune_z"))
    results["job"] = bench_job(cfg, out_dir)
    total = time.perf_counter() - t_start
    results["total_s"] = total
    (out_dir / "bench_tune.json").write_text(json.dumps(results, indent=2) + "\n")
    print()
    print(f"total benchmark time {total:.0f} s; figures in {out_dir / 'bench_tune.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
