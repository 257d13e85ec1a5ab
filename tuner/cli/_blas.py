"""One BLAS thread for the command line, unless the user chose a thread count.

Imported by :mod:`tuner.cli` before anything imports numpy (OpenBLAS reads its thread count
once, when numpy loads it). cltune's linear algebra works on thousands of small matrices at
once (stacked 8x8 to 20x20 matrix exponentials, eigenvalues, solves), where a second BLAS
thread costs far more than it gains: a stacked ``scipy.linalg.expm`` of the 2048 box corners'
plants took 0.22 s with two OpenBLAS threads and 0.027 s with one on this 2-core machine,
and the default ``cltune tune`` was about 15 % faster with one (docs/performance.md).
Parallel work in cltune goes through processes (:mod:`tuner.sim.parallel`), which inherit
the setting. A user who sets ``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS`` or
``MKL_NUM_THREADS`` keeps it; ``import tuner`` from Python changes nothing.
"""

from __future__ import annotations

import os

THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

if not any(os.environ.get(name) for name in THREAD_VARIABLES):
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
