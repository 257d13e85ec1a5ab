"""The closed loop (design plant + linear law + voltage clamp), built once in CasADi.

The loop is ``xdot = f(x, sat(K . e), p)`` with e = x - [0, theta_d, 0, 0], f the design
model of :mod:`plant.design_model` and ``sat`` the clamp at +-V_max (exact, or a smooth
version for gradient-based tuning). It is integrated with classic RK4 on a fixed grid
(default 1 ms) by ``mapaccum`` (one integrator, ``_integrate``): symbolically for the
tuner's NLP (:func:`trajectory_function`) and numerically by one record function
(:func:`record_function`) behind the four entry points :func:`simulate`,
:func:`simulate_batch` (whole :class:`SimulationResult` objects), :func:`simulate_records`
and :func:`simulate_metrics` (arrays, for sweeps), batched over parameter scenarios by
``Function.map`` or compiled to C by :mod:`tuner.sim.native`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cache
from typing import Any

import casadi as ca
import numpy as np

from plant.design_model import design_jacobians, linearise
from plant.errors import ConfigError
from plant.parameters import ACTUATOR_LIMIT_V, FlexibleLinkParams
from plant.resources import require_memory
from plant.validation import choice, is_real, positive, real
from tuner.control.linear_law import LinearLaw, gain_row
from tuner.sim.design_matrices import design_matrices
from tuner.sim.metrics import METRIC_NAMES, StepMetrics, step_metrics, step_metrics_batch
from tuner.sim.native import CompiledFunction, compiled_function

__all__ = [
    "CLAMPS",
    "DEFAULT_DT",
    "DESIGN_MODEL_LABEL",
    "MAX_RK4_SUBSTEPS",
    "RECORD_ROWS",
    "RK4_REAL_LIMIT",
    "RK4_SECTOR_POINTS",
    "SIMULATE_BYTES_PER_STEP",
    "STATE_RECORD_ROWS",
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
That was the trajectory path before issue 21; :func:`simulate` now runs
:func:`record_function` and needs less (243 MiB instead of 629 MiB at 1e5 steps), so the
figure is kept as a safe bound.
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
def _rk4_block(dt: float, clamp: str, smoothness: float, steps: int) -> ca.Function:
    """``steps`` consecutive :func:`_rk4_step` calls as one SX function (same operations
    in the same order, hence the same numbers); one step is :func:`_rk4_step` itself."""
    step = _rk4_step(dt, clamp, smoothness)
    if steps == 1:
        return step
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


def _integrate(
    spec_key: tuple[int, float, str, float], unroll: int, x0: Any, K: Any, p: Any, th: Any, vm: Any
) -> list[ca.MX]:
    """The one integrator of this module: ``[X[4 x n], V_cmd[1 x n], V_applied[1 x n]]`` of
    n = ``spec_key[0]`` RK4 steps from ``x0`` (symbolic), ``unroll`` steps per block of the
    ``mapaccum``; ``X[:, k]`` is the state at t = (k+1) dt, ``V_cmd[k]`` the commanded
    voltage at t = k dt."""
    n_steps, dt, clamp, smoothness = spec_key
    block = _rk4_block(dt, clamp, smoothness, unroll)
    acc = block.mapaccum("rk4_acc", n_steps // unroll)
    A, B = design_jacobians()(p)  # once per trajectory, outside the time loop
    u = ca.repmat(ca.vertcat(K, A.nz[:], B.nz[:], th, vm), 1, n_steps // unroll)
    return acc(x0, u)


@cache
def trajectory_function(
    n_steps: int, dt: float, clamp: str = "exact", smoothness: float = DEFAULT_SMOOTHNESS
) -> ca.Function:
    """``traj(x0[4], K[4], p[11], theta_d, v_max) -> (X[4 x n], V_cmd[1 x n], V_app[1 x n])``.

    ``X[:, k]`` is the state at t = (k+1) dt; ``V_cmd[k]`` the commanded voltage at t = k dt.
    The symbolic loop for the tuner's NLP (one step per block, for CasADi's AD); simulations
    go through :func:`record_function`.
    """
    args = _loop_symbols(ca.MX)
    outs = _integrate((n_steps, dt, clamp, smoothness), 1, *args)
    names = ["x0", *LOOP_INPUTS[1:]]
    return ca.Function("trajectory", args, outs, names, ["X", "V_cmd", "V_applied"])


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


MAX_RK4_SUBSTEPS = 16
"""Most RK4 sub-steps per sample :func:`simulate_records` and :func:`simulate_metrics` take
for a row whose poles need a smaller step (beyond: refused, as by :func:`check_rk4_step`)."""


def _loop_poles(K: Any, P: Any) -> np.ndarray:
    """Sector poles (n, RK4_SECTOR_POINTS, 4) of the gain rows K (4,) or (n, 4) on the
    parameter rows P (11,) or (n, 11)."""
    P = np.atleast_2d(np.asarray(P, dtype=float))
    K = np.broadcast_to(np.asarray(K, dtype=float), (P.shape[0], 4))
    return _sector_poles(*design_matrices(P), K)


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


# --------------------------------------------------------------------------- records
RECORD_UNROLL = 10
"""RK4 steps per block of :func:`record_function` (straight-line code the C compiler can
schedule; measured 1.3-2x faster than one step per call, identical numbers)."""
RECORD_ROWS = ("tip", "alpha", "v_cmd")
"""Rows of a :func:`record_function` record (what :func:`step_metrics` needs)."""
STATE_RECORD_ROWS = ("alpha", "theta", "alpha_dot", "theta_dot", "v_cmd", "v_applied")
"""Rows of a record with ``states=True`` (a :class:`SimulationResult`)."""


@cache
def record_function(
    n_steps: int,
    dt: float,
    clamp: str = "exact",
    smoothness: float = DEFAULT_SMOOTHNESS,
    states: bool = False,
) -> ca.Function:
    """``record(K[4], p[11], theta_d, v_max) -> R[rows x (n+1)]``: a step response from rest.

    The one record function behind every simulation of this module. Rows of ``R`` on
    t_k = k dt, k = 0..n: :data:`RECORD_ROWS` (the tip angle theta + alpha [rad], the
    deflection alpha [rad] and the commanded voltage [V]: exactly what :func:`step_metrics`
    needs, for large batches such as Monte Carlo and grids) or, with ``states``,
    :data:`STATE_RECORD_ROWS` (the state and both voltages, for :func:`simulate`). The RK4
    steps of :func:`trajectory_function` (same numbers), grouped in blocks of up to
    :data:`RECORD_UNROLL` steps.
    """
    unroll = max(u for u in range(1, RECORD_UNROLL + 1) if n_steps % u == 0)
    K, p, th, vm = _loop_symbols(ca.MX)[1:]
    X, Vc, Va = _integrate((n_steps, dt, clamp, smoothness), unroll, ca.DM.zeros(4), K, p, th, vm)
    v_end = ca.dot(K, X[:, -1] - ca.vertcat(0, th, 0, 0))
    if states:
        R = ca.vertcat(
            ca.horzcat(ca.MX.zeros(4, 1), X),
            ca.horzcat(Vc, v_end),
            ca.horzcat(Va, saturate(v_end, vm, clamp, smoothness)),
        )
    else:
        zero = ca.MX.zeros(1, 1)  # x0 = 0: tip and alpha start at 0
        R = ca.vertcat(
            ca.horzcat(zero, X[0, :] + X[1, :]), ca.horzcat(zero, X[0, :]), ca.horzcat(Vc, v_end)
        )
    # dense output: the compiled version writes it straight into a numpy array
    return ca.Function(
        "step_record", [K, p, th, vm], [ca.densify(R)], ["K", "p", "theta_d", "v_max"], ["R"]
    )


@cache
def _native_record(key: tuple[int, float, str, float, bool]) -> CompiledFunction | None:
    """:func:`record_function` of ``key`` compiled to C
    (:func:`tuner.sim.native.compiled_function`), built once per process; None when no C
    compiler works."""
    return compiled_function(record_function(*key))


def _records(
    K: np.ndarray,
    P: np.ndarray,
    spec: SimulationSpec,
    jit: bool,
    *,
    states: bool = False,
    threads: int = 1,
) -> tuple[np.ndarray, np.ndarray]:
    """(t, R[n, rows, m+1]) of checked rows ``K`` (n, 4) and ``P`` (n, 11): the records of
    :func:`record_function`, compiled when ``jit`` and a C compiler works, else on CasADi's
    virtual machine (mapped over ``threads`` threads)."""
    key = (spec.n_steps, spec.dt, spec.clamp, spec.smoothness, states)
    t = np.arange(spec.n_steps + 1) * spec.dt
    native = _native_record(key) if jit else None
    if native is not None:
        return t, native.rows([K, P], [spec.theta_d, spec.v_max]).transpose(0, 2, 1)
    n, fn = P.shape[0], record_function(*key)
    mapped = fn.map(n, "thread", threads) if threads > 1 else fn.map(n)
    R = mapped(K.T, P.T, spec.theta_d, spec.v_max).full()
    return t, R.reshape(fn.size1_out(0), n, spec.n_steps + 1).transpose(1, 0, 2)


def _result(t: np.ndarray, R: np.ndarray, spec: SimulationSpec, label: str) -> SimulationResult:
    """The :class:`SimulationResult` of one state record (:data:`STATE_RECORD_ROWS`)."""
    return SimulationResult(
        t=t.copy(),
        x=np.ascontiguousarray(R[:4].T),
        v_cmd=R[4].copy(),
        v_applied=R[5].copy(),
        spec=spec,
        label=label,
    )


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
    return simulate_batch(law, [params or FlexibleLinkParams()], spec, threads=1)[0]


def simulate_batch(
    law: LinearLaw | list[LinearLaw],
    params: list[FlexibleLinkParams],
    spec: SimulationSpec | None = None,
    *,
    threads: int = 2,
    jit: bool = False,
) -> list[SimulationResult]:
    """Step responses of many plants (and optionally one law per plant) in one batch.

    ``jit=True`` uses the compiled record function when a C compiler works (see
    :mod:`tuner.sim.native`), else it silently uses CasADi's virtual machine, mapped over
    ``threads`` threads; results are the same. Refuses what :func:`simulate` refuses.
    """
    spec = spec or SimulationSpec()
    if not params:
        raise ConfigError("params: expected at least one scenario, got none")
    laws = law if isinstance(law, list) else [law] * len(params)
    if len(laws) != len(params):
        raise ConfigError(f"law: expected 1 or {len(params)} laws, got {len(laws)}")
    K = np.vstack([lw.K for lw in laws])
    P = np.vstack([p.to_vector() for p in params])
    require_simulation_memory(spec, len(params))
    check_rk4_step(spec.dt, K, P)
    t, R = _records(K, P, spec, jit, states=True, threads=threads)
    return [_result(t, R[i], spec, lw.label) for i, lw in enumerate(laws)]


def batch_backend(spec: SimulationSpec, jit: bool = True) -> str:
    """Build (once per process) what :func:`simulate_records` will use for ``spec``; returns
    ``"compiled C"`` or ``"CasADi VM"`` (no working C compiler, or ``jit=False``)."""
    key = (spec.n_steps, spec.dt, spec.clamp, spec.smoothness, False)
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
        Use the compiled closed loop (:class:`tuner.sim.native.CompiledFunction`) when a C
        compiler works;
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
