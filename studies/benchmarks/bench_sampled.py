"""Benchmark: tuning on the sampled 3-mode loop against the continuous design RK4 loop.

Prints, measured in this one run (these machines are noisy: compare the ratios):

1. one objective + gradient over the default study's 32 scenarios x 4 s, mode ``all``:
   the sampled loop (exact ZOH, 12 states with filters, forward sensitivities, JIT) and the
   design model's RK4 loop (4 states, CasADi AD through the NLP, JIT), same starting z;
2. the whole ``cltune tune --objective weighted`` job on each model (``[loop] model``), with
   its verdict (the spec objective's benchmark is ``bench_spec.py``).

It asserts nothing; the targets (whole default job <= 60 s) are printed as PASS/FAIL.

    python studies/benchmarks/bench_sampled.py            # ~4 min on an idle 2-core machine
"""

from __future__ import annotations

import platform
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from tuner.tuning.config import load_tune_config
from tuner.tuning.job import run_tune_job
from tuner.tuning.optimiser import build_problem


def _objective_and_gradient(model: str, repeats: int = 5) -> float:
    """Median seconds of one (objective vector, Jacobian) evaluation at the start's z."""
    cfg = load_tune_config(overrides={"loop": {"model": model}, "tune": {"objective": "weighted"}})
    scenarios = cfg.box.sample_scenarios(cfg.scenarios, seed=cfg.seed)
    problem = build_problem(cfg, scenarios, mode="all")
    z = ca.MX.sym("z", problem.nz)
    J = problem.J_fn(z)
    f = ca.Function("J_and_grad", [z], [J, ca.jacobian(J, z)])
    z0 = problem.map.from_gains(cfg.start)
    times = []
    for k in range(repeats):
        zk = z0 + 1e-6 * k  # a fresh point each time (the sampled blocks cache per K)
        t0 = time.perf_counter()
        f(zk)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _job(model: str) -> tuple[float, int, str]:
    cfg = load_tune_config(overrides={"loop": {"model": model}, "tune": {"objective": "weighted"}})
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        outcome = run_tune_job(cfg, Path(d) / "out")
        return time.perf_counter() - t0, outcome.shipped, outcome.summary.splitlines()[0][:140]


def main() -> None:
    print(
        f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, Python "
        f"{platform.python_version()}, casadi {ca.__version__}, numpy {np.__version__}"
    )
    t_s = _objective_and_gradient("sampled")
    t_d = _objective_and_gradient("design")
    print(
        f"objective + gradient, 32 scenarios x 4 s: sampled 3-mode loop {t_s * 1e3:.0f} ms, "
        f"design RK4 loop {t_d * 1e3:.0f} ms, ratio sampled/design {t_s / t_d:.2f}"
    )
    job_s, code_s, _ = _job("sampled")
    job_d, code_d, _ = _job("design")
    print(
        f"default tune job: sampled {job_s:.1f} s (shipped {code_s}), design {job_d:.1f} s "
        f"(shipped {code_d}), ratio {job_s / job_d:.2f}"
    )
    print(f"[{'PASS' if job_s <= 60.0 else 'FAIL'}] default tune on the sampled loop <= 60 s")


if __name__ == "__main__":
    main()
