"""Benchmark: the sampled loop's Monte Carlo pieces, old code against new, in one session.

On ``--samples`` iid plants of the default box (seed 1) and the default loop (3 modes, 1 kHz,
gauge), with the gains of tests/_shared.GOOD: ``discretise``, ``simulate_sampled`` (a 50 deg
step of ``--duration`` s, 4.2 V clamp) and ``spectral_radius``, each timed (wall and CPU) in a
fresh process per code tree, one BLAS thread as on the command line. The trees: ``--base``
(a worktree of the old code, e.g. ``git worktree add /tmp/base a14dc33``), this tree with its
C kernel, and this tree with ``CLTUNE_NO_NATIVE=1`` (numpy). The machine is shared and noisy:
compare the ratios. The compiled kernel is built before the timing (a warm cache).

    python studies/benchmarks/bench_sampled.py --base /tmp/base   # ~2 min (the old loop: ~40 s)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[2]


def measure(samples: int, duration: float) -> dict[str, float]:
    """Time the three pieces in this process."""
    import numpy as np

    from plant.parameters import ACTUATOR_LIMIT_V, FlexibleLinkParams
    from plant.uncertainty import UncertaintyBox
    from tuner.control.cl_gains import CLGains
    from tuner.control.cl_law import cl_law
    from tuner.sim import sampled_loop as sl
    from tuner.sim.validation_cases import iid_unit_samples

    box = UncertaintyBox.default(FlexibleLinkParams())
    scenarios = box.scenarios_at_unit(iid_unit_samples(box.dimension, samples, 1))
    gains = CLGains(a1=108.0, a2=-75.33, a3=104.08, epsilon=0.3463, c0=0.9606)
    K = cl_law(gains, FlexibleLinkParams()).K
    loop = sl.LoopModel()
    args = {"theta_d": np.radians(50.0), "duration": duration, "v_max": ACTUATOR_LIMIT_V}
    sl.simulate_sampled(K, sl.discretise(scenarios[:2], loop), **args)  # build / load once
    out: dict[str, float] = {}

    def timed(name, fn):
        w, c = time.perf_counter(), time.process_time()
        result = fn()
        out[f"{name}_wall"] = time.perf_counter() - w
        out[f"{name}_cpu"] = time.process_time() - c
        return result

    plants = timed("discretise", lambda: sl.discretise(scenarios, loop))
    rec = timed("simulate", lambda: sl.simulate_sampled(K, plants, **args))
    rho = timed("spectral_radius", lambda: sl.spectral_radius(K, plants))
    out["tip_checksum"] = float(np.sum(rec.tip[:, -1]))
    out["rho_max"] = float(np.max(rho))
    return out


def run_tree(path: Path, samples: int, duration: float, extra: dict[str, str]) -> dict:
    env = {**os.environ, "PYTHONPATH": str(path), "OPENBLAS_NUM_THREADS": "1", **extra}
    cmd = [sys.executable, __file__, "--worker", "--samples", str(samples)]
    r = subprocess.run(
        [*cmd, "--duration", str(duration)], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(r.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, help="worktree of the old code")
    ap.add_argument("--samples", type=int, default=10000)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        print(json.dumps(measure(a.samples, a.duration)))
        return
    trees = {"new (C kernel)": (HERE, {}), "new (numpy)": (HERE, {"CLTUNE_NO_NATIVE": "1"})}
    if a.base:
        trees = {"old": (a.base, {}), **trees}
    res = {name: run_tree(p, a.samples, a.duration, env) for name, (p, env) in trees.items()}
    print(f"{a.samples} default-box plants x {a.duration:g} s, one BLAS thread, wall (CPU) [s]")
    for piece in ("discretise", "simulate", "spectral_radius"):
        cells = []
        for name, r in res.items():
            cell = f"{name} {r[piece + '_wall']:.2f} ({r[piece + '_cpu']:.2f})"
            if "old" in res and name != "old":
                cell += f" = {res['old'][piece + '_cpu'] / r[piece + '_cpu']:.1f}x CPU"
            cells.append(cell)
        print(f"  {piece:16s} " + "; ".join(cells))
    for name, r in res.items():
        tip, rho = r["tip_checksum"], r["rho_max"]
        print(f"  {name}: sum of final tip angles {tip:.12g}, max spectral radius {rho:.9f}")


if __name__ == "__main__":
    main()
