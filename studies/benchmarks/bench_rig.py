"""What streaming log.csv costs the rig loop (docs/performance.md, "Rig loop").

Two measurements, each against a baseline run in the same process:

1. Per tick: the loop's extra work for the stream (format the row, hand it to the writer
   thread) against the law's own work per tick (velocities, command, clamp of
   ``SampledController``), over the same 20 000 samples.
2. Whole runs: ``cltune rig --backend sim --real-time`` runs of 2 s at 1 kHz, alternating
   with and without the stream (the baseline keeps the rows in memory only, as before the
   stream existed): missed deadlines, loop time and period. These depend on the machine's
   load; the script prints the load average next to them.

Run from the repository root: ``python studies/benchmarks/bench_rig.py [--runs 3]``.
It prints figures and never asserts.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from plant.parameters import FlexibleLinkParams
from plant.rig import SimulatedRig
from tuner.control.cl_gains import CLGains
from tuner.control.gains_file import load_gains_file, write_gains_file
from tuner.hardware import log as log_module
from tuner.hardware import loop, runner
from tuner.hardware.experiment import RunSpec

GAINS = CLGains(a1=108.0, a2=-75.33, a3=104.08, epsilon=0.3463, c0=0.9606)


def per_tick(folder: Path, n: int = 20000) -> None:
    loaded = load_gains_file(folder / "gains.json")
    ctrl = RunSpec().controller(loaded.K, loaded.voltage_limit_V)  # the runner's law
    theta = np.sin(np.arange(n) * 1e-3)
    t0 = time.perf_counter()
    for k in range(n):
        td, ad = ctrl.velocities(float(theta[k]), 0.01)
        ctrl.command(float(theta[k]), 0.01, td, ad)
    law = (time.perf_counter() - t0) / n
    buf = log_module.LogBuffer(n + 1)
    stream = log_module.LogStream(folder / "bench_log.csv", {"run": {"rate_hz": 1000.0}})
    row = (0.0, 0.1, 0.01, 1.0, 1.0, 1e-4, 0.2, 0.1, 123, 0.01, 0)
    t0 = time.perf_counter()
    for k in range(n):
        buf.add((k * 1e-3, *row[1:]), "control")
    memory = (time.perf_counter() - t0) / n
    buf = log_module.LogBuffer(n + 1)
    t0 = time.perf_counter()
    for k in range(n):
        buf.add((k * 1e-3, *row[1:]), "control")
        stream.put(log_module.format_row((k * 1e-3, *row[1:]), "control"))
    streamed = (time.perf_counter() - t0) / n
    stream.close({"status": {"status": "completed"}})
    print(f"per tick, {n} samples:")
    print(f"  law (SampledController velocities + command)  {law * 1e6:8.2f} us  (baseline)")
    print(f"  log row kept in memory (before)               {memory * 1e6:8.2f} us")
    print(
        f"  log row in memory + streamed (now)            {streamed * 1e6:8.2f} us  "
        f"= {streamed / law:.2f} x the law, +{(streamed - memory) * 1e6:.2f} us per tick"
    )
    print(f"  rows dropped by the writer: {stream.dropped}")


def whole_runs(folder: Path, runs: int) -> None:
    loaded = load_gains_file(folder / "gains.json")
    original = loop.run_paced

    def memory_only(*args, stream=None, **kwargs):
        return original(*args, stream=None, **kwargs)

    spec = RunSpec(duration=2.0, max_deadline_misses=10**6)
    results: dict[str, list[tuple[int, float, float]]] = {"memory only": [], "streamed": []}
    for i in range(runs):
        for mode in results:
            runner.run_paced = memory_only if mode == "memory only" else original
            rig = SimulatedRig(loaded.params, real_time=True)
            r = runner.run_rig(rig, loaded, spec, folder / f"{mode.replace(' ', '_')}{i}")
            tm = r.timing
            results[mode].append(
                (tm["deadline_misses"], tm["loop_time_p99_ms"], tm["period_max_ms"])
            )
    runner.run_paced = original
    print(f"\nwhole runs, 2 s at 1 kHz, real time, {runs} each, load {os.getloadavg()[0]:.2f}:")
    print(f"  {'':12s} {'misses':>16s} {'loop p99 [ms]':>24s} {'period max [ms]':>24s}")
    for mode, rows in results.items():
        m, p99, pmax = zip(*rows, strict=True)
        print(
            f"  {mode:12s} {' '.join(f'{x:4d}' for x in m):>16s} "
            f"{' '.join(f'{x:6.3f}' for x in p99):>24s} {' '.join(f'{x:6.2f}' for x in pmax):>24s}"
        )
    base = sum(r[0] for r in results["memory only"])
    now = sum(r[0] for r in results["streamed"])
    print(f"  misses streamed / memory only: {now} / {base} = {now / max(base, 1):.2f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3, help="real-time runs of each kind")
    args = p.parse_args()
    print(f"{platform.platform()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        write_gains_file(
            folder / "gains.json", GAINS, FlexibleLinkParams(), validation={"verdict": "pass"}
        )
        per_tick(folder)
        whole_runs(folder, args.runs)


if __name__ == "__main__":
    main()
