"""The inner loop of :func:`tuner.sim.sampled_loop.simulate_sampled`: many plants at once.

Per scenario s and sample k (module docstring of :mod:`tuner.sim.sampled_loop`)

    v_k = H xi_k - offset,   y_k = R xi_k,   xi_(k+1) = F xi_k + G clip(v_k, +-v_max),

with H = K^T Ce (1 x m), R = [c_alpha; c_theta; c_meas] (3 x m). Two implementations of the
same arithmetic, one selected automatically:

- a small C kernel: :data:`LANES` plants at a time through all their samples (state and
  matrices in registers and L1), y = W xi accumulated column by column of W = [F; H; R];
  built once per state size with :func:`tuner.sim.native.cached_library` (a warm cache
  costs no compiler call) and split over :data:`THREADS` threads (ctypes releases the GIL);
- numpy (no compiler, or ``CLTUNE_NO_NATIVE=1``): the state as (m, S) rows, y = W xi as one
  ``einsum`` over the plant axis per sample, in chunks of :data:`CHUNK` plants so the
  matrices stay in cache.

Both give the records of the previous stacked-``matmul`` loop to rounding (the summation
order differs; tests/test_sampled_kernel.py checks 1e-12 relative against a copy of it).
"""

from __future__ import annotations

import ctypes
import os
import threading
from functools import cache

import numpy as np

__all__ = [
    "CHUNK",
    "NO_NATIVE_VARIABLE",
    "THREADS",
    "backend_label",
    "native_kernel",
    "step_plants",
]

NO_NATIVE_VARIABLE = "CLTUNE_NO_NATIVE"
"""Set to 1 to force the numpy path (tests, or a machine whose compiler misbehaves)."""
CHUNK = 1024
"""Plants per numpy chunk (their [F; H; R] columns, ~1.6 MB for m = 12, stay in cache)."""
THREADS = min(2, os.cpu_count() or 1)
"""Threads the C kernel splits the plants over (at most 2: the reference machine's cores;
parallel work beyond that goes through processes, :mod:`tuner.sim.parallel`)."""

LANES = 2
"""Plants stepped together by the C kernel (its innermost loop, which the compiler vectorises
without reordering any sum)."""

_SOURCE = r"""
/* cltune sampled loop: S plants of M states from rest, n samples each, L plants at a time.
   Per plant W is the (M+4) x M matrix [F; H; R] (y = W x: F x, then v + offset, then R x),
   stored per group of L plants as W[j][i][lane]; G as G[i][lane]; outputs (S, n). */
int cltune_sampled_steps(long groups, long m_, long n, const double *W, const double *G,
                         double offset, double vmax,
                         double *v_out, double *a_out, double *b_out, double *c_out,
                         double *t_out)
{
    enum { m = M, r = M + 4 };
    double x[M][L], y[M + 4][L];
    long q, k, i, j, l;
    if (m_ != M) return 1;
    for (q = 0; q < groups; ++q) {
        const double *w = W + q * m * r * L, *g = G + q * m * L;
        long o = q * L * n;
        for (i = 0; i < m; ++i)
            for (l = 0; l < L; ++l) x[i][l] = 0.0;
        for (k = 0; k < n; ++k) {
            for (i = 0; i < r; ++i)
                for (l = 0; l < L; ++l) y[i][l] = 0.0;
            for (j = 0; j < m; ++j)
                for (i = 0; i < r; ++i)
                    for (l = 0; l < L; ++l) y[i][l] += w[(j * r + i) * L + l] * x[j][l];
            for (l = 0; l < L; ++l) {
                double v = y[m][l] - offset;
                double u = v > vmax ? vmax : (v < -vmax ? -vmax : v); /* NaN stays NaN */
                v_out[o + l * n + k] = v;
                a_out[o + l * n + k] = y[m + 1][l];
                b_out[o + l * n + k] = y[m + 2][l];
                c_out[o + l * n + k] = y[m + 3][l];
                t_out[o + l * n + k] = y[m + 1][l] + y[m + 2][l]; /* tip = alpha + theta */
                for (i = 0; i < m; ++i) x[i][l] = y[i][l] + g[i * L + l] * u;
            }
        }
    }
    return 0;
}
"""


KERNEL_FLAGS = ("-O3", "-ffp-contract=off")
"""The kernel's flags: -O3 vectorises across the lanes (each sum in the same order as -O2,
so the same numbers), no fused multiply-adds (GCC contracts them by default where the
machine has them) and no machine-specific flags: the same numbers on every machine."""


def backend_label() -> str:
    """What runs the sampled loop, for the reports: ``"C kernel"`` when a working compiler is
    there (:func:`tuner.sim.native.jit_available`) and ``CLTUNE_NO_NATIVE`` is unset (a build
    that then fails falls back to numpy), else ``"numpy"``; in this process (a Dask worker
    elsewhere may differ)."""
    from tuner.sim.native import jit_available

    if os.environ.get(NO_NATIVE_VARIABLE, "") not in ("", "0") or not jit_available():
        return "numpy"
    return "C kernel"


@cache
def native_kernel(m: int) -> ctypes._CFuncPtr | None:  # type: ignore[name-defined]
    """The kernel compiled for m states, or None (no compiler, the build failed, or
    ``CLTUNE_NO_NATIVE=1``)."""
    if os.environ.get(NO_NATIVE_VARIABLE, "") not in ("", "0"):
        return None
    from tuner.sim.native import cached_library

    source = f"#define M {int(m)}\n#define L {LANES}\n{_SOURCE}"
    lib = cached_library(source, f"cltune_sampled_{m}", KERNEL_FLAGS)
    if lib is None:
        return None
    fn = lib.cltune_sampled_steps
    dp = ctypes.POINTER(ctypes.c_double)
    cl = ctypes.c_long
    fn.argtypes = [cl, cl, cl, dp, dp, ctypes.c_double, ctypes.c_double, dp, dp, dp, dp, dp]
    fn.restype = ctypes.c_int
    return fn


def step_plants(
    F: np.ndarray, G: np.ndarray, H: np.ndarray, R: np.ndarray, offset: float, v_max: float, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """``n`` samples from rest of every plant: (v, y) of shapes (S, n) and (4, S, n), v the
    commanded voltage before the clamp and y = [R xi_k; y_0 + y_1] (with R = [c_alpha;
    c_theta; c_meas]: alpha, theta, alpha read, tip). F (S, m, m), G and H (S, m), R
    (S, 3, m)."""
    S, m = G.shape
    W = np.concatenate([F, H[:, None, :], R], axis=1).transpose(0, 2, 1)  # (S, m, m+4)
    fn = native_kernel(m)
    if fn is not None:
        return _native(fn, W, G, float(offset), float(v_max), n)
    v = np.empty((S, n))
    y = np.empty((4, S, n))
    for a in range(0, S, CHUNK):
        b = min(a + CHUNK, S)
        _numpy(W[a:b], G[a:b], float(offset), float(v_max), v[a:b], y[:, a:b])
    return v, y


def _native(fn, W, G, offset, v_max, n):  # type: ignore[no-untyped-def]
    """The C kernel on the plants in groups of :data:`LANES` (zero plants pad the last), the
    groups split over :data:`THREADS` threads."""
    S, m = G.shape
    groups = -(-S // LANES)
    pad = groups * LANES - S
    Wg = np.pad(W, ((0, pad), (0, 0), (0, 0))).reshape(groups, LANES, m, m + 4)
    Wg = np.ascontiguousarray(Wg.transpose(0, 2, 3, 1))  # (groups, m, m+4, LANES)
    Gg = np.pad(G, ((0, pad), (0, 0))).reshape(groups, LANES, m)
    Gg = np.ascontiguousarray(Gg.transpose(0, 2, 1))  # (groups, m, LANES)
    out = np.empty((5, groups * LANES, n))  # v, then R xi, then tip
    dp = ctypes.POINTER(ctypes.c_double)
    bounds = np.linspace(0, groups, min(THREADS, groups) + 1).astype(int)
    codes = [0] * (len(bounds) - 1)

    def run(t: int) -> None:
        a, b = int(bounds[t]), int(bounds[t + 1])
        ins = [arr[a:b].ctypes.data_as(dp) for arr in (Wg, Gg)]
        outs = [part[a * LANES : b * LANES].ctypes.data_as(dp) for part in out]
        codes[t] = fn(b - a, m, n, *ins, offset, v_max, *outs)

    workers = [threading.Thread(target=run, args=(t,)) for t in range(1, len(codes))]
    for w in workers:
        w.start()
    run(0)
    for w in workers:
        w.join()
    if any(codes):
        raise RuntimeError("cltune_sampled_steps: built for another state size")
    return out[0, :S], out[1:, :S]


def _numpy(W, G, offset, v_max, v, y) -> None:  # type: ignore[no-untyped-def]
    """The numpy loop on one chunk of plants: the same sums over the columns of W."""
    S, m = G.shape
    Wt = np.ascontiguousarray(W.transpose(1, 2, 0))  # (m, m+4, S): column j of every W
    Gt = np.ascontiguousarray(G.T)
    xi = np.zeros((m, S))
    acc = np.empty((m + 4, S))
    u = np.empty(S)
    n = v.shape[1]
    vv = np.empty((n, S))
    yy = np.empty((n, 4, S))
    with np.errstate(over="ignore", invalid="ignore"):
        for k in range(n):
            np.einsum("jis,js->is", Wt, xi, out=acc)  # sum_j W[:, j] xi_j, per plant
            np.subtract(acc[m], offset, out=vv[k])
            yy[k, :3] = acc[m + 1 :]
            np.add(acc[m + 1], acc[m + 2], out=yy[k, 3])
            np.clip(vv[k], -v_max, v_max, out=u)
            np.multiply(Gt, u, out=xi)
            xi += acc[:m]
    v[:] = vv.T
    y[:] = yy.transpose(1, 2, 0)
