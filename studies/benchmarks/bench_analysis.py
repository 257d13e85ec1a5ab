"""Benchmarks of the analysis side: ratios measured in one run (docs/design.md section 10).

Run from the repository root (about 4-6 minutes on an idle 2-core machine)::

    python studies/benchmarks/bench_analysis.py

1. **Monte Carlo throughput.** 10,000 iid plants of the default box x 4 s at 1 ms (the
   tuned-like gains eps = 2.2, c0 = 2.8), exact metrics from ``tuner.sim.metrics.step_metrics``,
   on the default local process pool (2 workers here): once cold (pool start-up, imports
   and the C compilation of the closed loop in each worker included) and once warm (the
   same pool again). Target: < 10 s. Against a plain ``scipy.integrate.solve_ivp`` loop
   (RK45, rtol 1e-6, atol 1e-9, ``t_eval`` on the 1 ms grid, numpy right-hand side with the
   clamp, the same ``step_metrics``) timed on a subset in the same run and compared per
   scenario. Target: >= 100x. The two implementations must agree on the subset's metrics.
2. **Pareto sweep.** 15 points of the epsilon-constraint front, warm-started (each point
   from the previous solutions), against 15 cold solves (every point from the paper's
   gains) at the same bounds on the same prebuilt NLP, for both modes. Target: >= 3x.

Nothing is asserted: a missed target prints ``[FAIL]``. ``--out`` (default
``runs/bench_analysis/``) receives ``bench_analysis.json`` with every printed figure.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import scipy
from scipy.integrate import solve_ivp

from plant.design_model import linearise
from plant.parameters import FlexibleLinkParams
from plant.uncertainty import UncertaintyBox
from tuner.analysis.montecarlo import box_matrix
from tuner.analysis.pareto import ParetoConfig, build_sweep_problem, sweep
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.sim.closed_loop import SimulationSpec
from tuner.sim.metrics import METRIC_NAMES, step_metrics
from tuner.sim.native import jit_available
from tuner.sim.parallel import LocalPoolExecutor, default_workers, evaluate_metrics
from tuner.sim.validation_cases import iid_unit_samples
from tuner.tuning.config import load_tune_config

REPO = Path(__file__).resolve().parents[2]
MC_TARGET_S = 10.0
MC_RATIO_TARGET = 100.0
PARETO_TARGET = 3.0


def _load() -> str:
    try:
        return "load average " + " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "load average unavailable"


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


def _verdict(ok: bool) -> str:
    return "[PASS]" if ok else "[FAIL]"


# --------------------------------------------------------------------------- baseline
def _solve_ivp_metrics(K: np.ndarray, p: FlexibleLinkParams, spec: SimulationSpec) -> np.ndarray:
    """What a user would write: numpy right-hand side, solve_ivp, the same step_metrics."""
    A, B = linearise(p)
    b = B.ravel()
    target = np.array([0.0, spec.theta_d, 0.0, 0.0])

    def rhs(_t: float, x: np.ndarray) -> np.ndarray:
        v = min(max(float(K @ (x - target)), -spec.v_max), spec.v_max)
        return A @ x + b * v

    t = np.arange(spec.n_steps + 1) * spec.dt
    sol = solve_ivp(rhs, (0.0, t[-1]), np.zeros(4), t_eval=t, rtol=1e-6, atol=1e-9)
    x = sol.y.T
    v_cmd = (x - target) @ K
    m = step_metrics(
        t, x[:, 0] + x[:, 1], spec.theta_d, alpha=x[:, 0], v_cmd=v_cmd, v_max=spec.v_max
    )
    return np.array([getattr(m, k) for k in METRIC_NAMES])


# --------------------------------------------------------------------------- 1
def bench_montecarlo(n: int, subset: int, workers: int) -> dict[str, Any]:
    _header(f"1. Monte Carlo: {n} iid plants x 4 s at 1 ms, local pool of {workers} workers")
    spec = SimulationSpec()
    box = UncertaintyBox.default()
    K = cl_law(CLGains(epsilon=2.2, c0=2.8)).K
    P = box_matrix(box, iid_unit_samples(box.dimension, n, seed=2027))
    res: dict[str, Any] = {"samples": n, "workers": workers}
    with LocalPoolExecutor(workers) as pool:
        t0 = time.perf_counter()
        M = evaluate_metrics(K, P, spec, executor=pool)
        res["cold_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        M2 = evaluate_metrics(K, P, spec, executor=pool)
        res["warm_s"] = time.perf_counter() - t0
    assert np.array_equal(M, M2, equal_nan=True)
    ts = M[:, METRIC_NAMES.index("settling_time_s")]
    print(
        f"cold (pool start-up + per-worker compile included): {res['cold_s']:.2f} s "
        f"{_verdict(res['cold_s'] < MC_TARGET_S)} target < {MC_TARGET_S:g} s"
    )
    print(
        f"warm (same pool):                                    {res['warm_s']:.2f} s "
        f"{_verdict(res['warm_s'] < MC_TARGET_S)}"
    )
    print(
        f"per scenario (warm, wall): {1e3 * res['warm_s'] / n:.3f} ms; "
        f"settled {100 * np.mean(np.isfinite(ts)):.1f}% of plants"
    )

    # in-process single-core figure, for the per-core comparison (compiled here first)
    evaluate_metrics(K, P[:8], spec)
    t0 = time.perf_counter()
    c0 = time.process_time()
    M1 = evaluate_metrics(K, P[:2000], spec)
    res["serial_per_scenario_ms"] = 1e3 * (time.perf_counter() - t0) / 2000
    res["serial_cpu_per_scenario_ms"] = 1e3 * (time.process_time() - c0) / 2000
    assert np.array_equal(M1, M[:2000], equal_nan=True)
    print(f"in-process, one core: {res['serial_per_scenario_ms']:.3f} ms per scenario")

    # the baseline on a subset
    t0 = time.perf_counter()
    c0 = time.process_time()
    base = np.array(
        [_solve_ivp_metrics(K, FlexibleLinkParams.from_vector(P[i]), spec) for i in range(subset)]
    )
    res["baseline_per_scenario_ms"] = 1e3 * (time.perf_counter() - t0) / subset
    res["baseline_cpu_per_scenario_ms"] = 1e3 * (time.process_time() - c0) / subset
    ratio = res["baseline_per_scenario_ms"] / (1e3 * res["warm_s"] / n)
    ratio_cold = res["baseline_per_scenario_ms"] / (1e3 * res["cold_s"] / n)
    ratio_core = res["baseline_per_scenario_ms"] / res["serial_per_scenario_ms"]
    res.update(ratio_warm=ratio, ratio_cold=ratio_cold, ratio_per_core=ratio_core)
    print(
        f"solve_ivp loop ({subset} scenarios): {res['baseline_per_scenario_ms']:.1f} ms per "
        "scenario"
    )
    print(
        f"ratio solve_ivp / cltune per scenario: warm pool {ratio:.0f}x "
        f"{_verdict(ratio >= MC_RATIO_TARGET)}, cold pool {ratio_cold:.0f}x "
        f"{_verdict(ratio_cold >= MC_RATIO_TARGET)} (target >= {MC_RATIO_TARGET:g}x); "
        f"one core vs one core {ratio_core:.0f}x"
    )
    # agreement: RK4 at 1 ms vs RK45 at rtol 1e-6 (the settling time is a sample time)
    sub = M[:subset]
    d_ts = np.abs(sub[:, 0] - base[:, 0])
    fin = np.isfinite(sub[:, 0]) & np.isfinite(base[:, 0])
    same_settle = bool(np.array_equal(np.isfinite(sub[:, 0]), np.isfinite(base[:, 0])))
    pa = METRIC_NAMES.index("peak_tip_deflection_deg")
    d_pa = float(np.max(np.abs(sub[:, pa] - base[:, pa])))
    res["agreement"] = {
        "max_settling_difference_s": float(d_ts[fin].max()) if fin.any() else 0.0,
        "same_settled_set": same_settle,
        "max_peak_alpha_difference_deg": d_pa,
    }
    print(
        f"agreement on the subset: settling times within "
        f"{res['agreement']['max_settling_difference_s'] * 1e3:.1f} ms, peak alpha within "
        f"{d_pa:.2e} deg, same settled set: {same_settle}"
    )

    # the same comparison for the paper's gains (saturating, lightly damped: solve_ivp
    # takes many more steps, cltune the same 4000)
    Kp = cl_law(CLGains()).K
    evaluate_metrics(Kp, P[:8], spec)
    t0 = time.perf_counter()
    evaluate_metrics(Kp, P[:2000], spec)
    paper_core = 1e3 * (time.perf_counter() - t0) / 2000
    t0 = time.perf_counter()
    for i in range(subset):
        _solve_ivp_metrics(Kp, FlexibleLinkParams.from_vector(P[i]), spec)
    paper_base = 1e3 * (time.perf_counter() - t0) / subset
    est_pool = paper_core * res["warm_s"] * 1e3 / n / res["serial_per_scenario_ms"]
    res["paper_gains"] = {
        "baseline_per_scenario_ms": paper_base,
        "serial_per_scenario_ms": paper_core,
        "ratio_per_core": paper_base / paper_core,
        "ratio_pool_estimate": paper_base / est_pool,
    }
    print(
        f"paper's gains: solve_ivp {paper_base:.1f} ms per scenario, cltune one core "
        f"{paper_core:.3f} ms: {paper_base / paper_core:.0f}x per core, about "
        f"{paper_base / est_pool:.0f}x on the pool (scaled by the tuned run's pool speed-up)"
    )
    return res


# --------------------------------------------------------------------------- 2
def bench_pareto(scenarios: int, points: int) -> dict[str, Any]:
    _header(
        f"2. Pareto sweep: {points} points warm-started vs {points} cold solves "
        f"({scenarios} scenarios x 4 s)"
    )
    cfg = load_tune_config(overrides={"tune": {"scenarios": scenarios}})
    sc = cfg.box.sample(cfg.scenarios, seed=cfg.seed)
    out: dict[str, Any] = {"scenarios": scenarios, "points": points}
    for mode in ("epsilon,c0", "all"):
        pc = ParetoConfig(points=points, modes=(mode,), grid=0, optimum="none")
        t0 = time.perf_counter()
        problem = build_sweep_problem(cfg, sc, pc, mode)
        build = time.perf_counter() - t0
        warm = sweep(cfg, sc, pc, mode, problem=problem, warm=True)
        cold = sweep(cfg, sc, pc, mode, problem=problem, warm=False, epsilons=warm.epsilons)
        ratio = cold.solve_time_s / warm.solve_time_s
        it_ratio = cold.iterations / max(warm.iterations, 1)
        bad_w = sum(not p.feasible for p in warm.points)
        bad_c = sum(not p.feasible for p in cold.points)
        worse = sum(
            1
            for a, b in zip(warm.points, cold.points, strict=True)
            if a.feasible and b.feasible and a.f1 > b.f1 * 1.01
        )
        out[mode] = {
            "build_s": build,
            "warm_s": warm.solve_time_s,
            "cold_s": cold.solve_time_s,
            "warm_iterations": warm.iterations,
            "cold_iterations": cold.iterations,
            "ratio": ratio,
            "iteration_ratio": it_ratio,
            "warm_infeasible": bad_w,
            "cold_infeasible": bad_c,
            "warm_worse_than_cold": worse,
        }
        print(f"mode {mode}: NLP built in {build:.1f} s (not counted)")
        print(
            f"  warm sweep: {warm.solve_time_s:.1f} s, {warm.iterations} IPOPT iterations, "
            f"{bad_w} infeasible point(s)"
        )
        print(
            f"  cold solves: {cold.solve_time_s:.1f} s, {cold.iterations} iterations, "
            f"{bad_c} infeasible point(s)"
        )
        print(
            f"  ratio cold / warm: {ratio:.2f}x in time {_verdict(ratio >= PARETO_TARGET)} "
            f"(target >= {PARETO_TARGET:g}x), {it_ratio:.2f}x in iterations; points where "
            f"the warm f1 is > 1% worse than the cold one: {worse}"
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--subset", type=int, default=40, help="solve_ivp scenarios (40)")
    ap.add_argument("--workers", type=int, default=default_workers())
    ap.add_argument("--pareto-scenarios", type=int, default=16)
    ap.add_argument("--points", type=int, default=15)
    ap.add_argument("--only", choices=("montecarlo", "pareto"), default=None)
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench_analysis")
    args = ap.parse_args(argv)
    print(f"cltune analysis benchmarks (python {' '.join(sys.argv)})")
    print(f"platform: {platform.platform()}")
    print(f"cpu: {_cpu_model()}, {os.cpu_count()} logical cores")
    print(
        f"python {platform.python_version()}, casadi {ca.__version__}, numpy {np.__version__}, "
        f"scipy {scipy.__version__}; C compiler for the compiled closed loop: "
        f"{'yes' if jit_available() else 'no (CasADi VM)'}"
    )
    results: dict[str, Any] = {}
    if args.only in (None, "montecarlo"):
        results["montecarlo"] = bench_montecarlo(args.samples, args.subset, args.workers)
    if args.only in (None, "pareto"):
        results["pareto"] = bench_pareto(args.pareto_scenarios, args.points)
    results["load_average_end"] = _load()
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_analysis.json").write_text(json.dumps(results, indent=2, default=float))
    print(f"\nwrote {args.out / 'bench_analysis.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
