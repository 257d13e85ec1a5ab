"""Benchmark: the spec-driven tuner against differential evolution and the weighted objective.

One problem for every method: the default study's 32 tuning scenarios at both step sizes
(50 and 30 deg) on the sampled 3-mode loop with the 4.2 V clamp; minimise the worst exact
settling time subject to overshoot <= 5 %, peak deflection <= 6 deg (gauge and true) and
every loop decaying at >= sigma_min, over the CL gains (a2, a3, ln eps, ln c0; a1 = 108).
No scenario exchange (the set stays fixed, so the values compare).

Prints, measured in this one run (these machines are noisy: compare the ratios):

1. **SLSQP on the smooth spec problem** (tuner.tuning.spec_tuning, from the LQR-matched start, the
   build of the compiled sensitivities included): its exact worst settling time and wall time;
2. **differential evolution on the exact metrics** (scipy, same scenarios, same loop; a
   violated spec or an unstable loop is penalised above any feasible value): its trace of
   best value against time, and the time it first came within 0.5 % of its own best;
3. the **time-to-quality ratio**: DE's time to within 0.5 % of its best over the spec
   tuner's time to within 0.5 % of DE's best (target >= 5);
4. the **weighted objective** (the previous default: surrogate terms by IPOPT, on its one
   model, the design model) on the same scenarios: its exact worst settling on the sampled
   loop and whether it meets the spec;
5. **CL structure against an unstructured K** tuned on the same problem;
6. the **whole default job**: ``cltune tune`` (spec) against the previous default
   (``objective = "weighted"`` on the design model), wall time and ratio, each with its
   result.

It asserts nothing; the targets are printed as PASS/FAIL.

    python studies/benchmarks/bench_spec.py            # ~8 min on an idle 2-core machine
"""

from __future__ import annotations

import argparse
import math
import platform
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.optimize import differential_evolution

from tuner.control.baselines import lqr_law
from tuner.control.cl_gains import positivity_violations
from tuner.sim.sampled_loop import discretise
from tuner.tuning.config import load_tune_config
from tuner.tuning.job import run_tune_job
from tuner.tuning.optimiser import build_problem, tune
from tuner.tuning.spec_tuning import SpecProblem
from tuner.tuning.specification import spec_rows, spec_summary

WEIGHTED = {"tune": {"objective": "weighted"}, "loop": {"model": "design"}}
"""The weighted objective's overrides: it tunes the design model (one tuning path per model)."""
PENALTY = 10.0
"""Added to a DE candidate that breaks the spec or is unstable [s] (above any settling)."""


def _exact_objective(problem: SpecProblem, cfg, plants):
    """Worst exact settling time over the records, penalised when the spec (or the decay
    limit, or (40)) does not hold: what DE minimises."""
    spec = cfg.specification

    def f(z: np.ndarray) -> float:
        gains = problem.gains_of(z)
        if gains is None or positivity_violations(*gains.to_vector(), margin=cfg.margin):
            return 2 * PENALTY  # breaks (40)
        K = problem.K_of(z)[0]
        rate = problem.slowest_rate(K)
        if rate < cfg.sigma_min:
            return 2 * PENALTY + max(0.0, -rate)
        rows = spec_rows(K, plants, spec, duration=spec.horizon_s, v_max=cfg.spec.v_max)
        s = spec_summary(rows, spec)
        t = s["worst"]["settling_time_s"]
        if s["met"]:
            return float(t)
        w = s["worst"]
        excess = (
            max(0.0, w["overshoot_pct"] - spec.overshoot_pct_max) / spec.overshoot_pct_max
            + max(
                0.0,
                max(w["peak_tip_deflection_deg"], w["peak_alpha_read_deg"])
                - spec.peak_alpha_deg_max,
            )
            / spec.peak_alpha_deg_max
        )
        return PENALTY + min(excess, PENALTY) + (0.0 if math.isfinite(t) else 1.0)

    return f


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--de-maxiter", type=int, default=40, help="DE generations (40)")
    ap.add_argument("--de-popsize", type=int, default=10, help="DE population per dim (10)")
    ap.add_argument("--skip-jobs", action="store_true", help="skip the whole-job comparison")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, Python "
        f"{platform.python_version()}, casadi {ca.__version__}, numpy {np.__version__}"
    )
    cfg = load_tune_config(None)
    spec = cfg.specification
    scenarios = cfg.box.sample_scenarios(cfg.scenarios, seed=cfg.seed)
    plants = discretise(scenarios, cfg.loop)
    print(
        f"problem: {len(scenarios)} scenarios x steps {spec.steps_deg} deg, {cfg.loop.label}; "
        f"overshoot <= {spec.overshoot_pct_max:g} %, peak deflection <= "
        f"{spec.peak_alpha_deg_max:g} deg; records {spec.horizon_s:g} s"
    )

    # 1. the spec tuner (build included)
    t0 = time.perf_counter()
    problem = SpecProblem(cfg, scenarios, friction="compensate")
    z0 = problem.match(lqr_law(cfg.nominal).K)
    sol = problem.solve(z0)
    t_ours = time.perf_counter() - t0
    f_exact = _exact_objective(problem, cfg, plants)
    v_ours = f_exact(sol.z)
    print(
        f"\n1. spec tuner (SLSQP): exact worst settling {v_ours:.4f} s, spec "
        f"{'met' if sol.met else 'NOT met'}, {sol.iterations} iterations, {sol.evaluations} "
        f"evaluations, {t_ours:.1f} s (solve {sol.time_s:.1f} s)"
    )

    # 2. differential evolution on the exact metrics
    lo2 = -cfg.start.a1 + 1.0
    bounds = [
        (lo2, 100.0),
        (1.0, 1000.0),
        (math.log(0.01), math.log(100.0)),
        (math.log(0.01), math.log(100.0)),
    ]
    trace: list[tuple[float, float]] = []
    evals = [0]
    best = [math.inf]

    def counted(z: np.ndarray) -> float:
        evals[0] += 1
        v = f_exact(z)
        if v < best[0]:
            best[0] = v
            trace.append((time.perf_counter() - t_de, v))
        return v

    t_de = time.perf_counter()
    res = differential_evolution(
        counted,
        bounds,
        maxiter=args.de_maxiter,
        popsize=args.de_popsize,
        seed=1,
        tol=0,
        polish=False,
        init="sobol",
    )
    t_de_total = time.perf_counter() - t_de
    v_de = float(res.fun)
    t_de_best = next(t for t, v in trace if v <= v_de * 1.005)
    print(
        f"2. differential evolution: best {v_de:.4f} s after {evals[0]} evaluations, "
        f"{t_de_total:.1f} s in all; within 0.5 % of its best after {t_de_best:.1f} s"
    )
    marks = [trace[0]] + [trace[i] for i in range(1, len(trace), max(1, len(trace) // 6))]
    print(
        "   DE trace (s, best exact worst settling): "
        + ", ".join(f"({t:.0f}, {v:.3f})" for t, v in [*marks, trace[-1]])
    )

    # 3. time to quality
    if v_ours <= v_de * 1.005:
        ratio = t_de_best / t_ours
        print(
            f"3. time to within 0.5 % of DE's best: spec tuner {t_ours:.1f} s, DE "
            f"{t_de_best:.1f} s: ratio {ratio:.1f}x "
            f"[{'PASS' if ratio >= 5 else 'FAIL'} >= 5x]"
        )
    else:
        print(f"3. the spec tuner did not reach DE's best ({v_ours:.4f} > {v_de:.4f} s): FAIL")

    # 4. the weighted objective (previous default), exact spec metrics of its result
    wcfg = load_tune_config(overrides=WEIGHTED)
    t0 = time.perf_counter()
    wprob = build_problem(wcfg, scenarios, mode="all")
    wres = tune(wcfg, scenarios, mode="all", problem=wprob)
    t_w = time.perf_counter() - t0
    if wres.gains is not None:
        from tuner.control.cl_law import cl_law

        Kw = cl_law(wres.gains, cfg.nominal, wcfg.friction).K
        sw = spec_summary(
            spec_rows(Kw, plants, spec, duration=spec.horizon_s, v_max=cfg.spec.v_max), spec
        )
        w = sw["worst"]
        print(
            f"4. weighted objective (IPOPT, surrogates): {t_w:.1f} s; exact worst settling "
            f"{sw['worst']['settling_time_s']:.3f} s, overshoot "
            f"{sw['worst']['overshoot_pct']:.2f} %, peak deflection "
            f"{max(w['peak_tip_deflection_deg'], w['peak_alpha_read_deg']):.2f} deg: "
            f"spec {'met' if sw['met'] else 'NOT met'}"
        )
    else:
        print(f"4. weighted objective: no result ({wres.message}), {t_w:.1f} s")

    # 5. CL structure against a free K
    t0 = time.perf_counter()
    free = SpecProblem(cfg, scenarios, friction="compensate", structure="unstructured")
    fsol = free.solve(lqr_law(cfg.nominal).K)
    print(
        f"5. unstructured K: exact worst settling {fsol.worst_settling_s:.4f} s "
        f"({time.perf_counter() - t0:.1f} s) against the CL structure's "
        f"{sol.worst_settling_s:.4f} s: the structure costs "
        f"{sol.worst_settling_s - fsol.worst_settling_s:+.4f} s"
    )

    # 6. the whole default job against the previous default
    if args.skip_jobs:
        return
    times = {}
    for name, over in (
        ("spec (default)", {}),
        ("weighted (previous)", WEIGHTED),
    ):
        c = load_tune_config(overrides=over)
        with tempfile.TemporaryDirectory() as d:
            t0 = time.perf_counter()
            out = run_tune_job(c, Path(d) / "out")
            times[name] = time.perf_counter() - t0
        print(f"6. cltune tune, objective {name}: {times[name]:.1f} s, shipped {out.shipped}")
    r = times["spec (default)"] / times["weighted (previous)"]
    print(
        f"   ratio spec / weighted job: {r:.2f}; default job {times['spec (default)']:.1f} s "
        f"[{'PASS' if times['spec (default)'] <= 60 else 'FAIL'} <= 60 s]"
    )


if __name__ == "__main__":
    main()
