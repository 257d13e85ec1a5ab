"""The closed loop (design plant + linear law + voltage clamp), built once in CasADi.

The loop is ``xdot = f(x, sat(K . e), p)`` with e = x - [0, theta_d, 0, 0], f the design
model of :mod:`plant.design_model` and ``sat`` the clamp at +-V_max (exact, or a smooth
version for gradient-based tuning). It is integrated with classic RK4 on a fixed grid
(default 1 ms) by ``mapaccum``, and batched over parameter scenarios by ``Function.map``.
"""

from __future__ import annotations

import atexit
import ctypes
import dataclasses
import math
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from functools import cache
from typing import Any

import casadi as ca
import numpy as np

from plant.design_model import design_jacobians, linearise
from plant.errors import ConfigError, SolverError
from plant.parameters import ACTUATOR_LIMIT_V, FlexibleLinkParams
from plant.resources import require_memory
from plant.validation import choice, is_real, positive, real
from tuner.control.linear_law import LinearLaw, gain_row
from tuner.sim.metrics import METRIC_NAMES, StepMetrics, step_metrics, step_metrics_batch

__all__ = [
    "CLAMPS",
    "DEFAULT_DT",
    "DESIGN_MODEL_LABEL",
    "MAX_RK4_SUBSTEPS",
    "RK4_REAL_LIMIT",
    "RK4_SECTOR_POINTS",
    "SIMULATE_BYTES_PER_STEP",
    "Poles",
    "SimulationResult",
    "SimulationSpec",
    "batch_backend",
    "check_rk4_step",
    "closed_loop_poles",
    "closed_loop_rhs",
    "max_real_part",
    "pole_extremes",
    "record_function",
    "require_simulation_memory",
    "rk4_amplification",
    "rk4_stable_step",
    "rk4_substeps",
    "saturate",
    "simulate",
    "simulate_batch",
    "simulate_metrics",
    "simulate_records",
    "smooth_clamp_error_bound",
    "trajectory_function",
]

DESIGN_MODEL_LABEL = "design model (continuous, one link mode, eqs. 28-33)"
"""How results of this module's simulations name their model (``simulate``, ``validate``,
the design-model certificate)."""

CLAMPS: tuple[str, ...] = ("exact", "smooth")
DEFAULT_SMOOTHNESS = 50.0
"""Sharpness k [1/V] of the smooth clamp; its worst error is ln(2)/k = 0.0139 V."""
DEFAULT_DT = 1e-3
"""Default integration step of :class:`SimulationSpec` [s]."""
SIMULATE_BYTES_PER_STEP = 3200
"""Memory of :func:`simulate` per RK4 step of one record [bytes] (the CasADi ``mapaccum``
evaluation, its 20-number input per step, the outputs and the result arrays).

Measured once as the peak RSS of one :func:`simulate` above the bare interpreter, for
1e4 to 4e6 steps (1 ms and 0.1 ms): 61 MiB at 1e4, 584 MiB at 1e5 to 3e5, 674 MiB at 8e5,
5.6 GiB at 2e6 and at 4e6 steps. It is not linear (the allocator and CasADi's evaluation
grow in jumps); the largest per-step figure at a size where the jumps dominate the fixed
cost is 3.0 kB (2e6 steps), rounded up to 3.2 kB. A default record (4000 steps) needs 13 MB.
"""
METRICS_BLOCK = 8
"""Records per :func:`tuner.sim.metrics.step_metrics_batch` call in :func:`simulate_metrics`
(measured: 8 rows of 4001 samples are twice as fast per record as 1 or 128)."""


@dataclass(frozen=True, kw_only=True)
class SimulationSpec:
    """A step-response experiment.

    Attributes
    ----------
    theta_d : float
        Hub/tip set-point step [rad] (default 50 deg, the paper's figures).
    duration : float
        Length of the record [s] (default 4).
    dt : float
        Integration and sampling step [s] (default 1 ms).
    v_max : float
        Actuator limit: the commanded voltage is clamped to +-v_max [V] (default
        :data:`~plant.parameters.ACTUATOR_LIMIT_V`, 4.2).
    clamp : str
        ``"exact"`` (min/max) or ``"smooth"`` (softplus, for gradients).
    smoothness : float
        Sharpness k of the smooth clamp [1/V]; worst error ln(2)/k.
    """

    theta_d: float = math.radians(50.0)
    duration: float = 4.0
    dt: float = DEFAULT_DT
    v_max: float = ACTUATOR_LIMIT_V
    clamp: str = "exact"
    smoothness: float = DEFAULT_SMOOTHNESS

    def __post_init__(self) -> None:
        if not is_real(self.theta_d) or not math.isfinite(self.theta_d) or self.theta_d == 0:
            raise ConfigError(f"theta_d: must be a finite non-zero step, got {self.theta_d!r}")
        object.__setattr__(self, "theta_d", float(self.theta_d))
        for name in ("duration", "dt", "v_max", "smoothness"):
            object.__setattr__(self, name, positive(name, getattr(self, name)))
        choice("clamp", self.clamp, CLAMPS)
        if self.dt > self.duration:
            raise ConfigError(f"dt: must be <= duration ({self.duration} s), got {self.dt}")

    @property
    def n_steps(self) -> int:
        """Number of integration steps, round(duration / dt)."""
        return round(self.duration / self.dt)


def saturate(
    v: ca.SX, v_max: ca.SX, clamp: str = "exact", smoothness: float = DEFAULT_SMOOTHNESS
) -> ca.SX:
    """Clamp ``v`` to [-v_max, v_max], exactly or smoothly.

    The smooth clamp is v - s(v - v_max) + s(-v - v_max) with s(z) = softplus(k z) / k,
    which differs from the exact clamp by at most ln(2)/k (attained at |v| = v_max).
    """
    if clamp == "exact":
        return ca.fmin(ca.fmax(v, -v_max), v_max)
    k = smoothness

    def softplus(z: ca.SX) -> ca.SX:
        return (ca.fmax(k * z, 0) + ca.log1p(ca.exp(-ca.fabs(k * z)))) / k

    return v - softplus(v - v_max) + softplus(-v - v_max)


def smooth_clamp_error_bound(smoothness: float = DEFAULT_SMOOTHNESS) -> float:
    """Largest |smooth clamp - exact clamp| over all inputs [V]: ln(2)/k."""
    return math.log(2.0) / smoothness


def _linear_loop(
    x: ca.SX,
    K: ca.SX,
    A: ca.SX,
    B: ca.SX,
    theta_d: ca.SX,
    v_max: ca.SX,
    clamp: str,
    smoothness: float,
) -> tuple[ca.SX, ca.SX, ca.SX]:
    """xdot = A x + B sat(K . e): the design model is exactly linear, so the loop is this
    with (A, B) from :func:`plant.design_model.design_jacobians` (derived, not retyped)."""
    e = x - ca.vertcat(0, theta_d, 0, 0)
    v_cmd = ca.dot(K, e)
    v_app = saturate(v_cmd, v_max, clamp, smoothness)
    return A @ x + B * v_app, v_cmd, v_app


@cache
def closed_loop_rhs(clamp: str = "exact", smoothness: float = DEFAULT_SMOOTHNESS) -> ca.Function:
    """``cl_rhs(x, K[4], p[11], theta_d, v_max) -> (xdot, V_cmd, V_applied)``."""
    x, K, p, theta_d, v_max = args = _loop_symbols(ca.SX)
    A, B = design_jacobians()(p)
    outputs = _linear_loop(x, K, A, B, theta_d, v_max, clamp, smoothness)
    return ca.Function("cl_rhs", args, outputs, LOOP_INPUTS, ["xdot", "V_cmd", "V_applied"])


LOOP_INPUTS = ["x", "K", "p", "theta_d", "v_max"]
"""Input names of :func:`closed_loop_rhs` and :func:`trajectory_function` (x is x0 there)."""


def _loop_symbols(kind: type[ca.SX] | type[ca.MX]) -> list[ca.SX | ca.MX]:
    """Symbols x[4], K[4], p[11], theta_d, v_max of ``kind`` (SX or MX)."""
    sizes = {"x": 4, "K": 4, "p": 11, "theta_d": 1, "v_max": 1}
    return [kind.sym(name, size) for name, size in sizes.items()]


def _jacobian_sparsity() -> tuple[ca.Sparsity, ca.Sparsity]:
    J = design_jacobians()
    return J.sparsity_out(0), J.sparsity_out(1)


@cache
def _rk4_step(dt: float, clamp: str, smoothness: float) -> ca.Function:
    """One RK4 step; the non-accumulated input u = [K, nz(A), nz(B), theta_d, v_max]."""
    spA, spB = _jacobian_sparsity()
    nA, nB = spA.nnz(), spB.nnz()
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 4 + nA + nB + 2)
    K = u[:4]
    A = ca.SX(spA, u[4 : 4 + nA])
    B = ca.SX(spB, u[4 + nA : 4 + nA + nB])
    th, vm = u[4 + nA + nB], u[5 + nA + nB]

    def f(xx: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX]:
        return _linear_loop(xx, K, A, B, th, vm, clamp, smoothness)

    k1, v_cmd, v_app = f(x)
    k2 = f(x + dt / 2 * k1)[0]
    k3 = f(x + dt / 2 * k2)[0]
    k4 = f(x + dt * k3)[0]
    x_next = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("rk4", [x, u], [x_next, v_cmd, v_app])


@cache
def trajectory_function(
    n_steps: int, dt: float, clamp: str = "exact", smoothness: float = DEFAULT_SMOOTHNESS
) -> ca.Function:
    """``traj(x0[4], K[4], p[11], theta_d, v_max) -> (X[4 x n], V_cmd[1 x n], V_app[1 x n])``.

    ``X[:, k]`` is the state at t = (k+1) dt; ``V_cmd[k]`` the commanded voltage at t = k dt.
    """
    step = _rk4_step(dt, clamp, smoothness)
    acc = step.mapaccum("rk4_acc", n_steps)
    x0, K, p, th, vm = args = _loop_symbols(ca.MX)
    A, B = design_jacobians()(p)  # once per trajectory, outside the time loop
    u = ca.repmat(ca.vertcat(K, A.nz[:], B.nz[:], th, vm), 1, n_steps)
    names = ["x0", *LOOP_INPUTS[1:]]
    return ca.Function("trajectory", args, acc(x0, u), names, ["X", "V_cmd", "V_applied"])


# --------------------------------------------------------------------------- step size
RK4_SECTOR_POINTS = 5
"""Gain fractions s = 0, 0.25, .., 1 whose loops A + s B K the step-size check covers: the
clamp passes s K e with s in [0, 1] (saturated: s < 1), so these are the margin for it."""
RK4_REAL_LIMIT = 2.785293563405282
"""The RK4 stability limit on the negative real axis: |R(-x)| <= 1 for 0 <= x <= this, the
real root of x^3 - 4 x^2 + 12 x - 24 = 0 (R(-x) = 1)."""
_RK4_COEFFS = np.array([1.0, 1.0, 1.0 / 2, 1.0 / 6, 1.0 / 24])
"""Taylor coefficients of the RK4 amplification factor R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24."""


def rk4_amplification(z: Any) -> np.ndarray:
    """|R(z)| of classic RK4 for z = lambda dt (any shape): a mode grows per step iff > 1."""
    z = np.asarray(z, dtype=complex)
    with np.errstate(over="ignore", invalid="ignore"):  # a huge z: |R| = inf, unstable
        return np.abs(np.polynomial.polynomial.polyval(z, _RK4_COEFFS))


RK4_REGION_RADIUS = 7.0
"""No z with |z| >= 7 is in the RK4 region: there |z|^4/24 exceeds the other terms of R by > 1."""


def rk4_stable_step(pole: complex) -> float:
    """Largest step h [s] with |R(pole h')| <= 1 for every h' in (0, h] (RK4 integrates the
    mode ``pole`` [1/s] without growth); ``inf`` for a pole with Re > 0 or at 0 (the loop
    itself grows or stands: no step size is to blame).

    Found along the ray x pole / |pole|: the first x on a grid of 0.001 up to
    :data:`RK4_REGION_RADIUS` where |R| > 1, refined by bisection to 1e-12 relative; on the
    negative real axis this is :data:`RK4_REAL_LIMIT` / |pole|.
    """
    pole = complex(pole)
    size = abs(pole)
    if pole.real > 0 or size == 0:
        return math.inf
    u = pole / size
    x = np.linspace(0.0, RK4_REGION_RADIUS, 7001)[1:]
    outside = np.flatnonzero(rk4_amplification(u * x) > 1.0)
    if outside.size == 0:  # pragma: no cover - impossible by the radius
        return math.inf
    lo, hi = (x[outside[0] - 1] if outside[0] else 0.0), x[outside[0]]
    while hi - lo > 1e-12 * hi:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if rk4_amplification(u * mid) <= 1.0 else (lo, mid)
    return float(lo) / size


def _sector_poles(A: np.ndarray, B: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Poles of A_i + s B_i K_i for the gain fractions of :data:`RK4_SECTOR_POINTS`, shape
    (n, RK4_SECTOR_POINTS, 4), from stacked A (n, 4, 4), B (n, 4, 1), K (n, 4)."""
    s = np.linspace(0.0, 1.0, RK4_SECTOR_POINTS)
    BK = B[:, None, :, :] * K[:, None, None, :]  # (n, 1, 4, 4)
    loops = A[:, None] + s[None, :, None, None] * BK
    return np.linalg.eigvals(loops)


def _stacked_jacobians(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The design model's (A, B) of every parameter row of P (n, 11): (n, 4, 4), (n, 4, 1)."""
    n = P.shape[0]
    A, B = design_jacobians().map(n)(P.T)
    A = np.asarray(ca.densify(A), dtype=float).reshape(4, n, 4).transpose(1, 0, 2)
    return A, np.asarray(ca.densify(B), dtype=float).T[:, :, None]


MAX_RK4_SUBSTEPS = 16
"""Most RK4 sub-steps per sample :func:`simulate_records` and :func:`simulate_metrics` take
for a row whose poles need a smaller step (beyond: refused, as by :func:`check_rk4_step`)."""


def _loop_poles(K: Any, P: Any) -> np.ndarray:
    """Sector poles (n, RK4_SECTOR_POINTS, 4) of the gain rows K (4,) or (n, 4) on the
    parameter rows P (11,) or (n, 11)."""
    P = np.atleast_2d(np.asarray(P, dtype=float))
    K = np.broadcast_to(np.asarray(K, dtype=float), (P.shape[0], 4))
    return _sector_poles(*_stacked_jacobians(P), K)


def _unstable_rows(poles: np.ndarray, dt: float) -> np.ndarray:
    """Rows with a decaying or standing pole that RK4 at ``dt`` makes grow, shape (n,)."""
    bad = (rk4_amplification(poles * dt) > 1.0 + 1e-12) & (poles.real <= 0)
    return bad.any(axis=(1, 2))


def check_rk4_step(dt: float, K: Any, P: Any) -> None:
    """Refuse an integration step ``dt`` [s] at which RK4 is unstable for the loop's poles.

    The poles are those of the design model linearised by :func:`design_jacobians`, under the
    gains K (4,) or (n, 4) for the parameter rows P (11,) or (n, 11), at every gain fraction
    of :data:`RK4_SECTOR_POINTS` (the clamp's sector). Poles with Re > 0 are the loop's own
    instability and do not count.

    Raises
    ------
    ConfigError
        ``"dt: RK4 is unstable at 0.02 s for the pole -148.7 1/s; use dt <= 0.0187 s"``.
    """
    poles = _loop_poles(K, P)
    bad = np.flatnonzero(_unstable_rows(poles, dt))
    if bad.size:
        _refuse_step(dt, poles, int(bad[0]))


def rk4_substeps(dt: float, K: Any, P: Any) -> np.ndarray:
    """RK4 sub-steps per sample of ``dt`` [s] each row needs, shape (n,): 1 where RK4 is
    stable at ``dt`` (see :func:`check_rk4_step`), else the power of two k that makes
    ``dt / k`` stable.

    Raises
    ------
    ConfigError
        As :func:`check_rk4_step`, for a row that would need more than
        :data:`MAX_RK4_SUBSTEPS`.
    """
    poles = _loop_poles(K, P)
    k = np.ones(poles.shape[0], dtype=int)
    for i in np.flatnonzero(_unstable_rows(poles, dt)):
        h = float(np.min(np.vectorize(rk4_stable_step)(poles[i])))
        k[i] = 2 ** math.ceil(math.log2(dt / h))
        if k[i] > MAX_RK4_SUBSTEPS:
            _refuse_step(dt, poles, int(i))
    return k


def _refuse_step(dt: float, poles: np.ndarray, i: int) -> None:
    """The one-line refusal for row ``i``: its pole with the smallest stable step."""
    steps = np.vectorize(rk4_stable_step)(poles[i])
    fraction, which = np.unravel_index(int(np.argmin(steps)), steps.shape)
    pole = poles[i, fraction, which]
    where = [f"scenario {i}"] if poles.shape[0] > 1 else []
    if fraction < RK4_SECTOR_POINTS - 1:
        where.append(f"{100 * fraction / (RK4_SECTOR_POINTS - 1):.0f} % of K (saturated)")
    text = f"{pole.real:.4g}" + (f"{pole.imag:+.4g}j" if abs(pole.imag) > 0 else "")
    raise ConfigError(
        f"dt: RK4 is unstable at {dt:g} s for the pole {text} 1/s"
        + (f" ({', '.join(where)})" if where else "")
        + f"; use dt <= {_round_down(float(steps[fraction, which])):g} s"
    )


def _round_down(x: float) -> float:
    """x rounded down to 3 significant digits (a step that is surely inside the bound)."""
    scale = 10.0 ** (math.floor(math.log10(x)) - 2)
    return math.floor(x / scale) * scale


def require_simulation_memory(spec: SimulationSpec, records: int = 1) -> None:
    """Refuse ``records`` design-model records of ``spec`` that cannot fit in memory
    (:data:`SIMULATE_BYTES_PER_STEP` per step); the field named is ``dt`` when the step is
    below the default, else ``duration``.

    Raises
    ------
    ConfigError
        ``"duration: needs about 29.1 TiB for 1e+10 RK4 steps (1e+07 s at dt = 0.001 s), but
        only 21.3 GiB is available"``.
    """
    field = "dt" if spec.dt < DEFAULT_DT else "duration"
    what = f"{spec.n_steps:.3g} RK4 steps ({spec.duration:g} s at dt = {spec.dt:g} s)"
    if records > 1:
        what += f" x {records} records"
    require_memory(field, float(spec.n_steps) * records * SIMULATE_BYTES_PER_STEP, what)


def sampled_step(
    K: Any, theta_d: Any, duration: Any, v_max: Any, dt: float
) -> tuple[np.ndarray, float, float, float, int]:
    """The checked arguments of a sampled step response: (K, theta_d [rad], duration [s],
    v_max [V], n samples after t = 0 at the period ``dt`` [s])."""
    K = gain_row(K)
    theta_d = real("theta_d", theta_d)
    if theta_d == 0.0:
        raise ConfigError("theta_d: must be a finite non-zero step, got 0.0")
    duration = real("duration", duration, lo=0, lo_open=True)
    v_max = real("v_max", v_max, lo=0, lo_open=True)
    n = round(duration / dt)
    if n < 1:
        raise ConfigError(f"duration: must be at least one sample period ({dt} s), got {duration}")
    return K, theta_d, duration, v_max, n


class StateAngles:
    """The angles of a record whose state ``x`` starts [alpha, theta, ...] (rows = samples)."""

    x: np.ndarray

    @property
    def alpha(self) -> np.ndarray:
        """Tip deflection angle [rad]."""
        return self.x[:, 0]

    @property
    def theta(self) -> np.ndarray:
        """Hub angle [rad]."""
        return self.x[:, 1]

    @property
    def tip(self) -> np.ndarray:
        """Tip angle theta + alpha [rad]."""
        return self.x[:, 0] + self.x[:, 1]


@dataclass(frozen=True)
class SimulationResult(StateAngles):
    """A simulated step response on the grid t_k = k dt, k = 0..n.

    Attributes
    ----------
    t : ndarray, (n+1,)
        Time [s].
    x : ndarray, (n+1, 4)
        State [alpha, theta, alpha_dot, theta_dot] [rad, rad, rad/s, rad/s].
    v_cmd, v_applied : ndarray, (n+1,)
        Commanded (before the clamp) and applied voltage [V].
    spec : SimulationSpec
        The experiment.
    label : str
        Controller label.
    """

    t: np.ndarray
    x: np.ndarray
    v_cmd: np.ndarray
    v_applied: np.ndarray
    spec: SimulationSpec
    label: str = ""

    def metrics(self) -> StepMetrics:
        """Exact step-response metrics of this record (docs/design.md section 3)."""
        return step_metrics(
            self.t,
            self.tip,
            self.spec.theta_d,
            alpha=self.alpha,
            v_cmd=self.v_cmd,
            v_max=self.spec.v_max,
        )


def _assemble(
    X: np.ndarray, Vc: np.ndarray, Va: np.ndarray, K: np.ndarray, spec: SimulationSpec, label: str
) -> SimulationResult:
    """Prepend x0 = 0 and append the final-sample voltage so every array has n+1 rows."""
    x = np.vstack([np.zeros((1, 4)), np.asarray(X).T])
    e_end = x[-1] - np.array([0.0, spec.theta_d, 0.0, 0.0])
    v_end = float(e_end @ K)
    va_end = (
        float(np.clip(v_end, -spec.v_max, spec.v_max))
        if spec.clamp == "exact"
        else float(saturate(ca.DM(v_end), spec.v_max, "smooth", spec.smoothness))
    )
    v_cmd = np.append(np.asarray(Vc).ravel(), v_end)
    v_app = np.append(np.asarray(Va).ravel(), va_end)
    t = np.arange(x.shape[0]) * spec.dt
    return SimulationResult(t=t, x=x, v_cmd=v_cmd, v_applied=v_app, spec=spec, label=label)


def simulate(
    law: LinearLaw, params: FlexibleLinkParams | None = None, spec: SimulationSpec | None = None
) -> SimulationResult:
    """Step response of the design plant ``params`` under ``law`` from rest at the origin.

    Refuses (``ConfigError``) before any work a record that cannot fit in memory
    (:func:`require_simulation_memory`) and a step at which RK4 is unstable for the loop's
    poles (:func:`check_rk4_step`); :func:`simulate_batch` does the same.
    :func:`simulate_records` and :func:`simulate_metrics` (sweeps over many gains and
    plants) instead integrate a row that needs it with :func:`rk4_substeps` steps per sample.
    """
    params = params or FlexibleLinkParams()
    spec = spec or SimulationSpec()
    require_simulation_memory(spec)
    check_rk4_step(spec.dt, law.K, params.to_vector())
    traj = trajectory_function(spec.n_steps, spec.dt, spec.clamp, spec.smoothness)
    X, Vc, Va = traj(np.zeros(4), law.K, params.to_vector(), spec.theta_d, spec.v_max)
    return _assemble(np.array(X), np.array(Vc), np.array(Va), law.K, spec, law.label)


@cache
def _batch_function(spec: SimulationSpec, n: int, threads: int, jit: bool) -> ca.Function:
    traj = trajectory_function(spec.n_steps, spec.dt, spec.clamp, spec.smoothness)
    fmap = traj.map(n, "thread", threads)
    if not jit:
        return fmap
    from tuner.sim.native import jit_function  # local: compiling is optional

    return jit_function(fmap, "batch")


def simulate_batch(
    law: LinearLaw | list[LinearLaw],
    params: list[FlexibleLinkParams],
    spec: SimulationSpec | None = None,
    *,
    threads: int = 2,
    jit: bool = False,
) -> list[SimulationResult]:
    """Step responses of many plants (and optionally one law per plant) in one mapped call.

    ``jit=True`` compiles the mapped integrator with CasADi's JIT when a C compiler works
    (see :mod:`tuner.sim.native`), else it silently uses the virtual machine; results are the same.
    """
    spec = spec or SimulationSpec()
    if not params:
        raise ConfigError("params: expected at least one scenario, got none")
    laws = law if isinstance(law, list) else [law] * len(params)
    if len(laws) != len(params):
        raise ConfigError(f"law: expected 1 or {len(params)} laws, got {len(laws)}")
    n = len(params)
    K = np.column_stack([lw.K for lw in laws])
    P = np.column_stack([p.to_vector() for p in params])
    require_simulation_memory(spec, n)
    check_rk4_step(spec.dt, K.T, P.T)
    fmap = _batch_function(spec, n, threads, jit)
    X, Vc, Va = fmap(np.zeros((4, n)), K, P, spec.theta_d, spec.v_max)
    X, Vc, Va = X.full(), Vc.full(), Va.full()
    m = spec.n_steps
    return [
        _assemble(
            X[:, i * m : (i + 1) * m],
            Vc[:, i * m : (i + 1) * m],
            Va[:, i * m : (i + 1) * m],
            laws[i].K,
            spec,
            laws[i].label,
        )
        for i in range(n)
    ]


# --------------------------------------------------------------------------- batch path
RECORD_UNROLL = 10
"""RK4 steps per block of :func:`record_function` (straight-line code the C compiler can
schedule; measured 1.3-2x faster than one step per call, identical numbers)."""


@cache
def _rk4_block(dt: float, clamp: str, smoothness: float, steps: int) -> ca.Function:
    """``steps`` consecutive :func:`_rk4_step` calls as one SX function (same operations
    in the same order, hence the same numbers)."""
    step = _rk4_step(dt, clamp, smoothness)
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", step.size1_in(1))
    xs, vcs, vas = [], [], []
    xk = x
    for _ in range(steps):
        xk, vc, va = step(xk, u)
        xs.append(xk)
        vcs.append(vc)
        vas.append(va)
    return ca.Function("rk4_block", [x, u], [ca.horzcat(*xs), ca.horzcat(*vcs), ca.horzcat(*vas)])


@cache
def record_function(
    n_steps: int, dt: float, clamp: str = "exact", smoothness: float = DEFAULT_SMOOTHNESS
) -> ca.Function:
    """``record(K[4], p[11], theta_d, v_max) -> R[3 x (n+1)]``: a step response from rest.

    Rows of ``R`` are the tip angle theta + alpha [rad], the deflection alpha [rad] and the
    commanded voltage [V] on t_k = k dt, k = 0..n: exactly what :func:`step_metrics` needs,
    the same RK4 steps as :func:`trajectory_function` (same numbers; a test compares them
    with :func:`simulate`), grouped in blocks of up to :data:`RECORD_UNROLL` steps, without
    the other states. Used for large batches (Monte Carlo, grids), where copying whole
    trajectories into Python objects would cost more than integrating them.
    """
    unroll = max(u for u in range(1, RECORD_UNROLL + 1) if n_steps % u == 0)
    acc = _rk4_block(dt, clamp, smoothness, unroll).mapaccum("rk4_blocks", n_steps // unroll)
    K = ca.MX.sym("K", 4)
    p = ca.MX.sym("p", 11)
    th = ca.MX.sym("theta_d")
    vm = ca.MX.sym("v_max")
    A, B = design_jacobians()(p)  # once per record, outside the time loop
    u = ca.repmat(ca.vertcat(K, A.nz[:], B.nz[:], th, vm), 1, n_steps // unroll)
    X, Vc, _ = acc(ca.DM.zeros(4), u)
    e_end = X[:, -1] - ca.vertcat(0, th, 0, 0)
    zero = ca.MX.zeros(1, 1)  # x0 = 0: tip and alpha start at 0
    R = ca.vertcat(
        ca.horzcat(zero, X[0, :] + X[1, :]),
        ca.horzcat(zero, X[0, :]),
        ca.horzcat(Vc, ca.dot(K, e_end)),
    )
    # dense output: the compiled version writes it straight into a numpy array
    return ca.Function(
        "step_record", [K, p, th, vm], [ca.densify(R)], ["K", "p", "theta_d", "v_max"], ["R"]
    )


class _NativeRecord:
    """:func:`record_function` compiled to a shared library and called through ctypes.

    CasADi's own JIT returns ``DM`` objects whose conversion to numpy costs more than the
    integration for long records (about 60 ns per number). Here CasADi generates the C code
    of the same function, the C compiler builds it (``-O2``, no machine-specific flags, so
    every machine computes the same numbers) and each call writes its output straight into
    a numpy array. Work arrays are allocated per batch, so threads may call concurrently
    (ctypes releases the GIL during the call).
    """

    def __init__(self, fn: ca.Function, directory: str) -> None:
        name = fn.name()
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        gen.add(fn)
        gen.generate(directory + os.sep)
        src = os.path.join(directory, f"{name}.c")
        lib_path = os.path.join(directory, f"{name}.so")
        cc = os.environ.get("CC") or shutil.which("gcc") or "cc"
        subprocess.run(
            [cc, "-O2", "-shared", "-fPIC", "-o", lib_path, src],
            check=True,
            capture_output=True,
            timeout=300,
        )
        self._ct = ctypes
        self._lib = ctypes.CDLL(lib_path)
        self._fn = getattr(self._lib, name)
        ci = ctypes.c_longlong  # casadi_int
        sizes = [ci() for _ in range(4)]
        getattr(self._lib, f"{name}_work")(*[ctypes.byref(s) for s in sizes])
        self.sz_arg, self.sz_res, self.sz_iw, self.sz_w = (max(int(s.value), 1) for s in sizes)
        self.shape_out = (fn.size1_out(0), fn.size2_out(0))

    def __call__(self, K: np.ndarray, P: np.ndarray, theta_d: float, v_max: float) -> np.ndarray:
        """Records of n plants, shape (n, n_cols, n_rows) (CasADi's column-major order)."""
        ct = self._ct
        dp = ct.POINTER(ct.c_double)
        n = P.shape[0]
        K = np.ascontiguousarray(K, dtype=float)
        P = np.ascontiguousarray(P, dtype=float)
        scalars = np.array([theta_d, v_max], dtype=float)
        rows, cols = self.shape_out
        out = np.empty((n, cols, rows))
        arg = (dp * self.sz_arg)()
        res = (dp * self.sz_res)()
        iw = (ct.c_longlong * self.sz_iw)()
        w = np.zeros(self.sz_w)
        w_ptr = w.ctypes.data_as(dp)
        arg[2] = scalars[0:].ctypes.data_as(dp)
        arg[3] = scalars[1:].ctypes.data_as(dp)
        for i in range(n):
            arg[0] = K[i].ctypes.data_as(dp)
            arg[1] = P[i].ctypes.data_as(dp)
            res[0] = out[i].ctypes.data_as(dp)
            if self._fn(arg, res, iw, w_ptr, 0) != 0:
                raise SolverError(f"compiled closed loop: evaluation failed for scenario {i}")
        return out


@cache
def _native_record(spec_key: tuple[int, float, str, float]) -> _NativeRecord | None:
    """The compiled record function for (n_steps, dt, clamp, smoothness), built once per
    process; None when no C compiler works (callers then use CasADi's virtual machine)."""
    from tuner.sim.native import jit_available

    if not jit_available():
        return None
    directory = tempfile.mkdtemp(prefix="cltune-native-")
    atexit.register(shutil.rmtree, directory, ignore_errors=True)
    try:
        return _NativeRecord(record_function(*spec_key), directory)
    except (OSError, subprocess.SubprocessError, AttributeError):
        return None


def batch_backend(spec: SimulationSpec, jit: bool = True) -> str:
    """Build (once per process) what :func:`simulate_records` will use for ``spec``; returns
    ``"compiled C"`` or ``"CasADi VM"`` (no working C compiler, or ``jit=False``)."""
    key = (spec.n_steps, spec.dt, spec.clamp, spec.smoothness)
    if jit and _native_record(key) is not None:
        return "compiled C"
    record_function(*key)
    return "CasADi VM"


def _check_batch(K: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    P = np.asarray(P, dtype=float)
    if P.ndim != 2 or P.shape[1] != 11 or P.shape[0] == 0:
        raise ConfigError(f"P: expected parameter rows of shape (n >= 1, 11), got {P.shape}")
    K = np.asarray(K, dtype=float)
    if K.shape == (4,):
        K = np.broadcast_to(K, (P.shape[0], 4))
    if K.shape != (P.shape[0], 4) or not np.all(np.isfinite(K)):
        raise ConfigError(
            f"K: expected 4 finite gains or one row per scenario ({P.shape[0]}, 4), got {K.shape}"
        )
    return K, P


def simulate_records(
    K: np.ndarray,
    P: np.ndarray,
    spec: SimulationSpec | None = None,
    *,
    jit: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Step responses of many (K, plant) pairs as arrays, from rest.

    A row whose loop makes RK4 unstable at ``spec.dt`` is integrated with
    :func:`rk4_substeps` steps per sample (up to :data:`MAX_RK4_SUBSTEPS`, else refused)
    and returned on the grid of ``spec``.

    Parameters
    ----------
    K : ndarray, (4,) or (n, 4)
        One gain row for all plants, or one per plant.
    P : ndarray, (n, 11)
        Plant parameter vectors (order of :data:`plant.parameters.PARAM_NAMES`).
    spec : SimulationSpec
    jit : bool
        Use the compiled closed loop (:class:`_NativeRecord`) when a C compiler works;
        otherwise, or with ``jit=False``, CasADi's virtual machine. Same numbers.

    Returns
    -------
    t : ndarray, (m+1,)
        Time grid [s].
    R : ndarray, (n, 3, m+1)
        Tip angle theta + alpha [rad], deflection alpha [rad] and commanded voltage [V].
    """
    spec = spec or SimulationSpec()
    K, P = _check_batch(K, P)
    return _substepped_records(K, P, spec, jit)


def _substepped_records(
    K: np.ndarray, P: np.ndarray, spec: SimulationSpec, jit: bool
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_records` on the grid of ``spec``; rows whose poles make RK4 unstable at
    ``spec.dt`` are integrated with :func:`rk4_substeps` steps per sample and decimated."""
    k = rk4_substeps(spec.dt, K, P)
    if np.all(k == 1):
        return _records(K, P, spec, jit)
    n, m = P.shape[0], spec.n_steps
    t = np.arange(m + 1) * spec.dt
    R = np.empty((n, 3, m + 1))
    for sub in np.unique(k):
        rows = np.flatnonzero(k == sub)
        fine = dataclasses.replace(spec, duration=m * spec.dt, dt=spec.dt / sub)
        R[rows] = _records(K[rows], P[rows], fine, jit)[1][:, :, :: int(sub)]
    return t, R


def _records(
    K: np.ndarray, P: np.ndarray, spec: SimulationSpec, jit: bool
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`simulate_records` of checked arguments."""
    key = (spec.n_steps, spec.dt, spec.clamp, spec.smoothness)
    t = np.arange(spec.n_steps + 1) * spec.dt
    native = _native_record(key) if jit else None
    if native is not None:
        return t, native(K, P, spec.theta_d, spec.v_max).transpose(0, 2, 1)
    n = P.shape[0]
    R = record_function(*key).map(n)(K.T, P.T, spec.theta_d, spec.v_max).full()
    return t, R.reshape(3, n, spec.n_steps + 1).transpose(1, 0, 2)


def simulate_metrics(
    K: np.ndarray,
    P: np.ndarray,
    spec: SimulationSpec | None = None,
    *,
    jit: bool = True,
    chunk: int = 128,
) -> np.ndarray:
    """Exact step metrics of many (K, plant) pairs, shape (n, len(METRIC_NAMES)).

    Columns in the order of :data:`tuner.sim.metrics.METRIC_NAMES`; the rows come from
    :func:`tuner.sim.metrics.step_metrics_batch` (the code of ``step_metrics``, all rows of a
    chunk at once), ``chunk`` records at a time so memory stays bounded (3 x 4001 numbers
    per 4 s record). Arguments as :func:`simulate_records`.
    """
    spec = spec or SimulationSpec()
    K, P = _check_batch(K, P)
    n = P.shape[0]
    out = np.empty((n, len(METRIC_NAMES)))
    for start in range(0, n, max(1, int(chunk))):
        stop = min(start + max(1, int(chunk)), n)
        t, R = _substepped_records(K[start:stop], P[start:stop], spec, jit)
        # a few records per call: whole chunks would fall out of the CPU caches
        for s in range(0, stop - start, METRICS_BLOCK):
            b = R[s : s + METRICS_BLOCK]
            out[start + s : start + s + b.shape[0]] = step_metrics_batch(
                t, b[:, 0], spec.theta_d, alpha=b[:, 1], v_cmd=b[:, 2], v_max=spec.v_max
            )
    return out


@dataclass(frozen=True)
class Poles:
    """Poles of the unsaturated linear closed loop A + B K.

    Attributes
    ----------
    poles : ndarray, (4,) complex
        Eigenvalues [1/s], sorted by natural frequency, one of each conjugate pair first
        (positive imaginary part).
    omega_n : ndarray, (4,)
        Natural frequencies |s| [rad/s].
    zeta : ndarray, (4,)
        Damping ratios -Re(s)/|s| [-].
    """

    poles: np.ndarray
    omega_n: np.ndarray
    zeta: np.ndarray

    @property
    def max_real_part(self) -> float:
        """Largest real part [1/s]; < 0 means asymptotically stable."""
        return float(np.max(self.poles.real))


def closed_loop_poles(law: LinearLaw, params: FlexibleLinkParams | None = None) -> Poles:
    """Poles of the design plant ``params`` under ``law`` without saturation."""
    A, B = linearise(params or FlexibleLinkParams())
    ev = np.linalg.eigvals(A + B @ law.K[None, :])
    ev = ev[np.lexsort((-ev.imag, np.abs(ev)))]
    wn = np.abs(ev)
    with np.errstate(invalid="ignore", divide="ignore"):
        zeta = np.where(wn > 0, -ev.real / np.where(wn > 0, wn, 1.0), -1.0)
    return Poles(poles=ev, omega_n=wn, zeta=zeta)


def pole_extremes(K: np.ndarray, scenarios: list[FlexibleLinkParams]) -> tuple[float, float]:
    """(largest real part [1/s], largest magnitude [rad/s]) of the unsaturated closed-loop
    poles A_i + B_i K over the plants."""
    K = np.asarray(K, dtype=float).ravel()
    worst_re, worst_abs = -math.inf, 0.0
    for p in scenarios:
        A, B = linearise(p)
        ev = np.linalg.eigvals(A + B @ K[None, :])
        worst_re = max(worst_re, float(np.max(ev.real)))
        worst_abs = max(worst_abs, float(np.max(np.abs(ev))))
    return worst_re, worst_abs


def max_real_part(K: np.ndarray, scenarios: list[FlexibleLinkParams]) -> float:
    """Largest real part of the unsaturated closed-loop poles A_i + B_i K over plants [1/s]."""
    return pole_extremes(K, scenarios)[0]
