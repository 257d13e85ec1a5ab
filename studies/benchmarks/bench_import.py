"""What the runtime controller costs to import and to step (docs/performance.md, "Runtime
controller").

1. Import time: a fresh interpreter runs ``import X`` for the baseline ``numpy`` and for
   ``tuner.controller`` (numpy only), against ``tuner.control.gains_file`` (the full loader,
   which loads CasADi); runs alternate, and the medians are printed with their ratios to the
   numpy baseline measured in the same run. The modules each import pulls in are listed.
2. Per step: ``Controller.step`` against the ``SampledController`` it wraps (velocities and
   command), over the same 20 000 samples, and ``Controller.from_file`` against
   ``load_gains_file``.

Run from the repository root: ``python studies/benchmarks/bench_import.py [--runs 7]``.
It prints figures and never asserts.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MODULES = ("numpy", "tuner.controller", "tuner.control.gains_file")
HEAVY = ("casadi", "scipy", "cvxpy", "matplotlib")


def _import_seconds(module: str) -> tuple[float, list[str]]:
    code = (
        "import sys, time\n"
        "t = time.perf_counter()\n"
        f"import {module}\n"
        "dt = time.perf_counter() - t\n"
        f"print(dt, *[m for m in {HEAVY!r} if m in sys.modules])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    dt, *heavy = out.stdout.split()
    return float(dt), heavy


def import_times(runs: int) -> None:
    times: dict[str, list[float]] = {m: [] for m in MODULES}
    heavy: dict[str, list[str]] = {}
    for _ in range(runs):
        for m in MODULES:
            dt, heavy[m] = _import_seconds(m)
            times[m].append(dt)
    base = statistics.median(times["numpy"])
    print(f"import time, median of {runs} fresh interpreters (ratio to `import numpy`):")
    for m in MODULES:
        med = statistics.median(times[m])
        loads = ", ".join(heavy[m]) or "none of " + "/".join(HEAVY)
        print(f"  {m:28s} {med * 1e3:8.1f} ms  x{med / base:6.2f}   loads: {loads}")


def per_step(n: int = 20000) -> None:
    from plant.parameters import FlexibleLinkParams
    from tuner.control.cl_gains import CLGains
    from tuner.control.gains_file import load_gains_file, write_gains_file
    from tuner.controller import Controller

    gains = CLGains(a1=108.0, a2=-75.33, a3=104.08, epsilon=0.3463, c0=0.9606)
    with tempfile.TemporaryDirectory() as tmp:
        path = write_gains_file(
            Path(tmp) / "gains.json", gains, FlexibleLinkParams(), validation={"verdict": "pass"}
        )
        t = time.perf_counter()
        for _ in range(20):
            load_gains_file(path)
        full = (time.perf_counter() - t) / 20
        t = time.perf_counter()
        for _ in range(20):
            ctl = Controller.from_file(path)
        light = (time.perf_counter() - t) / 20
    rng = np.random.default_rng(0)
    theta = np.cumsum(rng.normal(0, 1e-3, n)).tolist()
    alpha = rng.normal(0, 1e-2, n).tolist()
    td = math.radians(50)
    law = ctl._law  # the SampledController the Controller steps
    law.reset()
    t = time.perf_counter()
    for th, al in zip(theta, alpha, strict=True):
        thd, ald = law.velocities(th, al)
        law.command(th, al, thd, ald, theta_d=td)
    base = (time.perf_counter() - t) / n
    ctl.reset()
    t = time.perf_counter()
    for th, al in zip(theta, alpha, strict=True):
        ctl.step(th, al, td)
    step = (time.perf_counter() - t) / n
    print(f"per step over {n} samples:")
    print(f"  SampledController velocities + command  {base * 1e6:7.2f} us (baseline)")
    print(f"  Controller.step                         {step * 1e6:7.2f} us  x{step / base:.3f}")
    print("reading the file (mean of 20):")
    print(f"  load_gains_file (CasADi law, checks)    {full * 1e3:7.2f} ms (baseline)")
    print(f"  Controller.from_file (format checks)    {light * 1e3:7.2f} ms  x{light / full:.3f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=7, help="fresh interpreters per module")
    args = p.parse_args()
    print(f"{platform.machine()} {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"load average {os.getloadavg()[0]:.2f}")
    import_times(args.runs)
    per_step()


if __name__ == "__main__":
    main()
