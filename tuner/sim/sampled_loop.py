"""The loop that runs: sampled-data, multi-mode, read through the strain gauge.

This is the model that decides whether gains may ship (docs/tuning.md, "Which model
decides"). Per scenario it is

- the N-mode assumed-modes plant (:mod:`plant.assumed_modes`, eq. 24; default N = 3) with
  the scenario's modal damping, discretised *exactly* for a zero-order hold at the loop rate
  (``[Phi Gamma; 0 1] = expm([A B; 0 0] T)``): the plant matrices are numeric constants, so
  one sample is one matrix-vector product, with no integrator and no step-size limit;
- the measurements as the rig takes them: theta from the encoder, alpha from the strain
  gauge at the clamp (root strain calibrated on mode 1, :func:`plant.assumed_modes.gauge_weights`,
  times the scenario's calibration error ``gauge_gain``), or, with ``alpha_source = "tip"``,
  the true tip deflection angle;
- the sampled law, exactly as :class:`tuner.control.sampled_law.SampledController` runs it on
  the rig: the Tustin derivative filters of
  :class:`tuner.control.sampled_law.DerivativeFilter` (their state-space form, the same
  matrices the runner steps) on both measured angles,
  e = [alpha_m, theta_m - theta_d, alpha_dot_f, theta_dot_f], V = clip(K . e, +-V_max),
  optionally applied one sample late (computation delay).

Stacking the plant state x, the two filter states and (with delay) the held voltage into
xi, every scenario's loop is

    e_k = Ce xi_k - [0, theta_d, 0, 0],   V_k = clip(K . e_k),   xi_(k+1) = F xi_k + G V_k,

linear but for the clamp; its linear part is A_cl(K) = F + G K^T Ce, affine in K. Stability
is judged by the spectral radius of A_cl: rho < 1, or with a decay margin,
rho <= exp(-sigma_min T) (equivalently the continuous-equivalent rate
sigma = -ln(rho) / T >= sigma_min [1/s]).

N = 1 is the one-mode assumed-modes plant, not eq. (32)'s design model: their slow
dynamics agree, their link inertias differ (docs/high_fidelity.md). The continuous design
loop of :mod:`tuner.sim.closed_loop` stays available for reproducing the paper.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cache, lru_cache
from typing import Any

import casadi as ca
import numpy as np

from plant.assumed_modes import (
    AssumedModesParams,
    _check_gauge_position,
    assumed_modes_matrices,
    gauge_output,
    measure_outputs,
)
from plant.errors import ConfigError
from plant.hifi_sim import HifiSpec, zoh_stack
from plant.sensors import SensorSpec
from plant.uncertainty import LOOP_NOMINAL, Scenario
from plant.validation import choice, real, whole
from tuner.control.sampled_law import DerivativeFilter
from tuner.sim.closed_loop import sampled_step
from tuner.sim.sampled_kernel import step_plants

__all__ = [
    "ALPHA_SOURCES",
    "MAX_LOOP_MODES",
    "ROW_ALPHA",
    "ROW_READ",
    "ROW_TIP",
    "ROW_VOLTS",
    "SENSITIVITY_ROWS",
    "LoopModel",
    "LoopRecords",
    "SampledPlants",
    "StabilityCheck",
    "closed_loop_matrices",
    "continuous_plants",
    "discretise",
    "discretise_sets",
    "nominal_scenario",
    "open_loop_matrices",
    "simulate_sampled",
    "smooth_decay_rate",
    "spectral_radius",
    "stability_check",
    "trajectory_function",
]

ALPHA_SOURCES: tuple[str, ...] = ("gauge", "tip")
"""What the law's alpha is: ``gauge`` (root strain calibrated on mode 1, as on the rig) or
``tip`` (the true tip deflection angle, e.g. from a camera)."""

MAX_LOOP_MODES = 10
"""Most link modes a loop model takes (mode 10 is ~2 kHz: far above any loop rate)."""

ROW_TIP, ROW_ALPHA, ROW_READ, ROW_VOLTS = 0, 5, 10, 15
"""Row offsets in the output of :func:`sensitivity_function`: each quantity (tip angle, true
alpha, alpha as the law reads it, commanded voltage) is followed by its 4 derivatives in K."""
SENSITIVITY_ROWS = 20


@dataclass(frozen=True, kw_only=True)
class LoopModel:
    """The sampled-data loop that runs on the rig (everything but the plant parameters).

    Attributes
    ----------
    n_modes : int
        Number N of link modes, 1 to :data:`MAX_LOOP_MODES` (default 3).
    rate_hz : float
        Loop rate [Hz] (default 1000; Quanser rigs run 1 kHz or 500 Hz).
    delay_samples : int
        0 (default): the voltage computed at t_k is applied from t_k; 1: from t_(k+1).
    filter_cutoff_hz : float
        Cut-off of the derivative filters [Hz] (default 50); below the Nyquist frequency.
    filter_damping : float
        Damping ratio of the derivative filters [-] (default 0.9).
    gauge_position : float
        Strain gauge position x/L (default 0, at the clamp), 0 to 0.9.
    alpha_source : str
        ``"gauge"`` (default) or ``"tip"`` (:data:`ALPHA_SOURCES`).
    stiffness_match : str
        How EI follows from K_st: ``"frequency"`` (default) or ``"static"``.
    """

    n_modes: int = 3
    rate_hz: float = 1000.0
    delay_samples: int = 0
    filter_cutoff_hz: float = 50.0
    filter_damping: float = 0.9
    gauge_position: float = 0.0
    alpha_source: str = "gauge"
    stiffness_match: str = "frequency"

    def __post_init__(self) -> None:
        n_modes = whole("loop.n_modes", self.n_modes, lo=1, hi=MAX_LOOP_MODES)
        object.__setattr__(self, "n_modes", n_modes)
        object.__setattr__(self, "rate_hz", real("loop.rate_hz", self.rate_hz, lo=0, lo_open=True))
        if isinstance(self.delay_samples, bool) or self.delay_samples not in (0, 1):
            raise ConfigError(f"loop.delay_samples: expected 0 or 1, got {self.delay_samples!r}")
        fc = real("loop.filter_cutoff_hz", self.filter_cutoff_hz, lo=0, lo_open=True)
        if fc >= self.rate_hz / 2:
            raise ConfigError(
                f"loop.filter_cutoff_hz: must be below the Nyquist frequency rate_hz / 2 = "
                f"{self.rate_hz / 2:g} Hz, got {fc:g} Hz; lower the cut-off or raise the rate"
            )
        object.__setattr__(self, "filter_cutoff_hz", fc)
        object.__setattr__(
            self,
            "filter_damping",
            real("loop.filter_damping", self.filter_damping, lo=0, lo_open=True),
        )
        try:
            pos = _check_gauge_position(self.gauge_position)
        except ConfigError as exc:
            raise ConfigError(f"loop.{exc}") from None
        object.__setattr__(self, "gauge_position", pos)
        choice("loop.alpha_source", self.alpha_source, ALPHA_SOURCES)
        if self.stiffness_match not in ("frequency", "static"):
            raise ConfigError(
                f"loop.stiffness_match: expected 'frequency' or 'static', "
                f"got {self.stiffness_match!r}"
            )

    @property
    def dt(self) -> float:
        """Sample period T = 1 / rate_hz [s]."""
        return 1.0 / self.rate_hz

    def filter(self) -> DerivativeFilter:
        """The runner's derivative filter at this rate (one implementation, plant.sensors)."""
        return DerivativeFilter(self.dt, 2.0 * math.pi * self.filter_cutoff_hz, self.filter_damping)

    def reading(self, alpha_source: str) -> LoopModel:
        """The same loop with alpha read from ``alpha_source``."""
        return replace(self, alpha_source=alpha_source)

    @property
    def label(self) -> str:
        """A short name for verdict lines, e.g. 'sampled 3-mode loop, 1 kHz, gauge'."""
        rate = f"{self.rate_hz / 1000:g} kHz" if self.rate_hz >= 1000 else f"{self.rate_hz:g} Hz"
        alpha = (
            "strain gauge" + (f" at {self.gauge_position:g} L" if self.gauge_position else "")
            if self.alpha_source == "gauge"
            else "tip angle"
        )
        delay = ", 1-sample delay" if self.delay_samples else ""
        return (
            f"sampled {self.n_modes}-mode loop, {rate} ZOH, {self.filter_cutoff_hz:g} Hz "
            f"derivative filters, alpha from the {alpha}{delay}"
        )

    def to_dict(self) -> dict[str, Any]:
        """Every field as plain data (for reports and the gains file)."""
        return {
            "n_modes": self.n_modes,
            "rate_hz": self.rate_hz,
            "delay_samples": self.delay_samples,
            "filter_cutoff_hz": self.filter_cutoff_hz,
            "filter_damping": self.filter_damping,
            "gauge_position": self.gauge_position,
            "alpha_source": self.alpha_source,
            "stiffness_match": self.stiffness_match,
        }

    def hifi_spec(self, scenario: Scenario | None = None, **changes: Any) -> HifiSpec:
        """The high-fidelity experiment that realises this loop for ``scenario``: ideal
        sensors but for the gauge's calibration error, filtered velocities, no friction
        (``changes`` override any :class:`HifiSpec` field)."""
        s = nominal_scenario() if scenario is None else scenario
        fields: dict[str, Any] = {
            "rate_hz": self.rate_hz,
            "delay_samples": self.delay_samples,
            "n_modes": self.n_modes,
            "stiffness_match": self.stiffness_match,
            "modal_damping": s.modal_damping,
            "sensors": SensorSpec(
                counts_per_rev=None,
                adc_bits=None,
                gauge_noise_V=0.0,
                gauge_gain_error=s.gauge_gain - 1.0,
            ),
            "velocity": "filter",
            "filter_cutoff": 2.0 * math.pi * self.filter_cutoff_hz,
            "filter_damping": self.filter_damping,
            "gauge_position": self.gauge_position if self.alpha_source == "gauge" else None,
        }
        fields.update(changes)
        return HifiSpec(**fields)


def nominal_scenario(params: Any = None) -> Scenario:
    """The nominal scenario: Table 1 (or ``params``), 1 % modal damping, calibrated gauge."""
    from plant.parameters import FlexibleLinkParams

    return Scenario(params=FlexibleLinkParams() if params is None else params, **LOOP_NOMINAL)


# --------------------------------------------------------------------------- the plants
@dataclass(frozen=True)
class SampledPlants:
    """The closed-loop-ready matrices of S scenarios (every array's first axis is S).

    Attributes
    ----------
    F : ndarray, (S, m, m)
        xi_(k+1) = F xi_k + G V_k with xi = [x (2N+2), theta filter (2), alpha filter (2),
        held voltage (with delay)].
    G : ndarray, (S, m)
    Ce : ndarray, (S, 4, m)
        e_k + [0, theta_d, 0, 0] = Ce xi_k: [alpha_m, theta_m, alpha_dot_f, theta_dot_f].
    c_alpha, c_theta, c_meas : ndarray, (S, m)
        Rows giving the true tip deflection alpha, the hub angle theta and the alpha the law
        reads, from xi [rad].
    loop : LoopModel
    scenarios : list of Scenario
    """

    F: np.ndarray
    G: np.ndarray
    Ce: np.ndarray
    c_alpha: np.ndarray
    c_theta: np.ndarray
    c_meas: np.ndarray
    loop: LoopModel
    scenarios: list[Scenario]

    @property
    def size(self) -> int:
        """Number of scenarios S."""
        return self.F.shape[0]

    @property
    def n_states(self) -> int:
        """Length m of xi."""
        return self.F.shape[1]

    def subset(self, index: Any) -> SampledPlants:
        """The scenarios at ``index`` (a slice or index array)."""
        idx = np.arange(self.size)[index]
        return SampledPlants(
            F=self.F[idx],
            G=self.G[idx],
            Ce=self.Ce[idx],
            c_alpha=self.c_alpha[idx],
            c_theta=self.c_theta[idx],
            c_meas=self.c_meas[idx],
            loop=self.loop,
            scenarios=[self.scenarios[i] for i in idx],
        )


@cache
def _output_rows(n_modes: int, gauge_position: float) -> ca.Function:
    """``rows(p[14]) -> (c_alpha, c_theta, c_gauge)`` on the plant state, derived from the
    symbolic outputs of :mod:`plant.assumed_modes` (mappable over scenarios)."""
    nx = 2 * n_modes + 2
    x = ca.SX.sym("x", nx)
    p = ca.SX.sym("p", 14)
    y = measure_outputs(n_modes)(x, p)
    g = gauge_output(n_modes, gauge_position)(x, p)
    rows = [ca.jacobian(y[0], x), ca.jacobian(y[1], x), ca.jacobian(g, x)]
    rows = [ca.substitute(r, x, ca.SX.zeros(nx)) for r in rows]  # linear: no x left
    return ca.Function("am_output_rows", [p], rows, ["p"], ["c_alpha", "c_theta", "c_gauge"])


@lru_cache(maxsize=8)
def _parameter_columns(
    scenarios: tuple[Scenario, ...], n_modes: int, stiffness_match: str
) -> np.ndarray:
    """The assumed-modes parameter vectors of the scenarios as columns, (14, S); read-only,
    cached (the plants and their output rows both need them)."""
    P = np.column_stack(
        [
            AssumedModesParams.from_design(
                s.params,
                n_modes=n_modes,
                stiffness_match=stiffness_match,  # type: ignore[arg-type]
                modal_damping=s.modal_damping,
            ).to_vector()
            for s in scenarios
        ]
    )
    P.setflags(write=False)
    return P


@lru_cache(maxsize=8)
def _continuous_plants(
    scenarios: tuple[Scenario, ...], n_modes: int, stiffness_match: str
) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of every scenario's continuous plant x' = A x + B V, x = [q, q_dot]
    (q = [eta_1..eta_N, theta]), shapes (S, 2N+2, 2N+2) and (S, 2N+2); read-only, cached."""
    n = n_modes
    S = len(scenarios)
    P = _parameter_columns(scenarios, n, stiffness_match)
    M, Kst, C, W = (
        np.array(v, dtype=float) for v in assumed_modes_matrices(n).map(S)(P)
    )  # each (n+1, S (n+1)) side by side
    nq = n + 1
    M = M.reshape(nq, S, nq).transpose(1, 0, 2)
    Kst = Kst.reshape(nq, S, nq).transpose(1, 0, 2)
    C = C.reshape(nq, S, nq).transpose(1, 0, 2)
    W = W.reshape(nq, S).T
    nx = 2 * nq
    A = np.zeros((S, nx, nx))
    A[:, :nq, nq:] = np.eye(nq)
    A[:, nq:, :nq] = -np.linalg.solve(M, Kst)
    A[:, nq:, nq:] = -np.linalg.solve(M, C)
    B = np.zeros((S, nx))
    B[:, nq:] = np.linalg.solve(M, W[..., None])[..., 0]
    for arr in (A, B):
        arr.setflags(write=False)
    return A, B


def continuous_plants(scenarios: list[Scenario], loop: LoopModel) -> tuple[np.ndarray, np.ndarray]:
    """The continuous plants (A, B) that :func:`discretise` samples with a ZOH, one per
    scenario: x' = A x + B V with x = [eta_1..eta_N, theta, their rates] (modal
    coordinates [m], hub angle [rad]) and the applied voltage V [V]; shapes (S, 2N+2, 2N+2)
    and (S, 2N+2), read-only (e.g. for an input delay that is not a whole sample)."""
    if not isinstance(loop, LoopModel):
        raise ConfigError(f"loop: expected a LoopModel, got {type(loop).__name__}")
    if not scenarios or not all(isinstance(s, Scenario) for s in scenarios):
        raise ConfigError("scenarios: expected a non-empty list of plant.uncertainty.Scenario")
    return _continuous_plants(tuple(scenarios), loop.n_modes, loop.stiffness_match)


@lru_cache(maxsize=8)
def _zoh_plants(
    scenarios: tuple[Scenario, ...],
    n_modes: int,
    stiffness_match: str,
    dt: float,
    gauge_position: float,
) -> tuple[np.ndarray, ...]:
    """(Phi, Gamma, c_alpha, c_theta, c_gauge) of every scenario, read-only; cached (the
    same scenarios are discretised for both alpha readings and for many gain rows)."""
    S = len(scenarios)
    A, B = _continuous_plants(scenarios, n_modes, stiffness_match)
    Phi, Gamma = zoh_stack(A, B, dt)
    nx = A.shape[1]
    P = _parameter_columns(scenarios, n_modes, stiffness_match)
    rows = _output_rows(n_modes, gauge_position).map(S)(P)
    c_alpha, c_theta, c_gauge = (np.array(r, dtype=float).reshape(S, nx) for r in rows)
    out = (Phi, Gamma, c_alpha, c_theta, c_gauge)
    for arr in out:
        arr.setflags(write=False)
    return out


def discretise(scenarios: list[Scenario], loop: LoopModel) -> SampledPlants:
    """Exact ZOH discretisation of every scenario's plant, closed with the sampled law's
    filters and measurements (see the module docstring). Batched: one CasADi call for the
    matrices of all scenarios, one stacked ``expm``.

    Raises
    ------
    ConfigError
        ``scenarios`` empty or not :class:`plant.uncertainty.Scenario`, or bad parameters.
    """
    if not isinstance(loop, LoopModel):
        raise ConfigError(f"loop: expected a LoopModel, got {type(loop).__name__}")
    if not scenarios or not all(isinstance(s, Scenario) for s in scenarios):
        raise ConfigError("scenarios: expected a non-empty list of plant.uncertainty.Scenario")
    Phi, Gamma, c_alpha, c_theta, c_gauge = _zoh_plants(
        tuple(scenarios), loop.n_modes, loop.stiffness_match, loop.dt, loop.gauge_position
    )
    S, nx = Phi.shape[0], Phi.shape[1]
    gain = np.array([s.gauge_gain for s in scenarios])[:, None]
    c_meas = gain * (c_gauge if loop.alpha_source == "gauge" else c_alpha)

    Af, Bf, Cf, Df = loop.filter().state_space()
    m = nx + 4 + loop.delay_samples
    F = np.zeros((S, m, m))
    G = np.zeros((S, m))
    F[:, :nx, :nx] = Phi
    F[:, nx : nx + 2, nx : nx + 2] = Af  # theta filter
    F[:, nx : nx + 2, :nx] = Bf[None, :, None] * c_theta[:, None, :]
    F[:, nx + 2 : nx + 4, nx + 2 : nx + 4] = Af  # alpha filter
    F[:, nx + 2 : nx + 4, :nx] = Bf[None, :, None] * c_meas[:, None, :]
    if loop.delay_samples:
        F[:, :nx, m - 1] = Gamma  # the plant sees the voltage held from the last sample
        G[:, m - 1] = 1.0
    else:
        G[:, :nx] = Gamma
    Ce = np.zeros((S, 4, m))
    Ce[:, 0, :nx] = c_meas
    Ce[:, 1, :nx] = c_theta
    Ce[:, 2, :nx] = Df * c_meas
    Ce[:, 2, nx + 2 : nx + 4] = Cf
    Ce[:, 3, :nx] = Df * c_theta
    Ce[:, 3, nx : nx + 2] = Cf

    def pad(r: np.ndarray) -> np.ndarray:
        return np.concatenate([r, np.zeros((S, m - nx))], axis=1)

    return SampledPlants(
        F=F,
        G=G,
        Ce=Ce,
        c_alpha=pad(c_alpha),
        c_theta=pad(c_theta),
        c_meas=pad(c_meas),
        loop=loop,
        scenarios=list(scenarios),
    )


# --------------------------------------------------------------------------- stability
def closed_loop_matrices(K: np.ndarray, plants: SampledPlants) -> np.ndarray:
    """A_cl = F + G K^T Ce of every scenario, shape (S, m, m)."""
    K = np.asarray(K, dtype=float).reshape(4)
    return plants.F + plants.G[:, :, None] * np.einsum("j,sjm->sm", K, plants.Ce)[:, None, :]


def open_loop_matrices(K: Any, plants: SampledPlants) -> tuple[np.ndarray, ...]:
    """L(z) = C (zI - A)^-1 B + D of every scenario, the loop broken at the plant input.

    Input: the voltage entering the plant's ZOH [V]; output: minus the voltage the law
    commands [V]. The states are those of ``plants`` (with ``delay_samples = 1`` the last
    one holds the law's command). ``A - B C`` is :func:`closed_loop_matrices`, so the closed
    loop is 1 / (1 + L) (:mod:`tuner.sim.margins`, docs/margins.md).

    Returns
    -------
    A : (S, m, m), B : (S, m), C : (S, m), D : (S,)
    """
    K = np.asarray(K, dtype=float).reshape(4)
    H = np.einsum("j,sjm->sm", K, plants.Ce)
    if not plants.loop.delay_samples:
        return plants.F.copy(), plants.G.copy(), -H, np.zeros(plants.size)
    A = plants.F.copy()
    nx = 2 * plants.loop.n_modes + 2
    B = np.zeros_like(plants.G)
    B[:, :nx] = A[:, :nx, -1]  # Gamma: the plant now takes the input ...
    A[:, :nx, -1] = 0.0
    A[:, -1, :] = H  # ... and the last state holds the command V_(k-1)
    C = np.zeros_like(plants.G)
    C[:, -1] = -1.0
    return A, B, C, np.zeros(plants.size)


def spectral_radius(K: np.ndarray, plants: SampledPlants) -> np.ndarray:
    """Spectral radius of every scenario's linear closed loop, shape (S,) [-]; < 1 is stable.

    The continuous-equivalent decay rate is -ln(rho) / T [1/s].
    """
    lam = np.linalg.eigvals(closed_loop_matrices(K, plants))
    return np.max(np.abs(lam), axis=1)


def smooth_decay_rate(
    K: np.ndarray, plants: SampledPlants, sharpness: float = 20.0
) -> tuple[np.ndarray, np.ndarray]:
    """A smooth upper bound on the slowest continuous-equivalent rate of every scenario.

    r_i = ln|lambda_i| / T is the real part of the continuous-equivalent pole of the
    eigenvalue lambda_i of A_cl; the log-sum-exp s = (1/k) ln sum_i exp(k r_i), k =
    ``sharpness`` [s], satisfies max_i r_i <= s <= max_i r_i + ln(m) / k, so s <= -sigma_min
    implies spectral radius <= exp(-sigma_min T). Its gradient in K follows from first-order
    eigenvalue perturbation: A_cl = F + G K^T Ce gives d lambda_i / d K_j =
    (w_i^H G)(Ce_j v_i) / (w_i^H v_i) with right and left eigenvectors v_i, w_i.

    Returns
    -------
    s : ndarray, (S,)
        [1/s]; the loop is stable with margin sigma when s <= -sigma.
    ds_dK : ndarray, (S, 4)
    """
    K = np.asarray(K, dtype=float).reshape(4)
    A = closed_loop_matrices(K, plants)
    T = plants.loop.dt
    lam, V = np.linalg.eig(A)  # (S, m), (S, m, m): right eigenvectors in the columns
    # The rows of V^-1 are the left eigenvectors scaled so that w_i^H v_i = 1.
    W = np.linalg.inv(V)
    r = np.log(np.abs(lam)) / T
    top = r.max(axis=1, keepdims=True)
    weights = np.exp(sharpness * (r - top))
    total = weights.sum(axis=1, keepdims=True)
    s = (top + np.log(total) / sharpness)[:, 0]
    weights /= total
    wG = np.matmul(W, plants.G[:, :, None].astype(complex))[:, :, 0]  # (S, m)
    CeV = np.matmul(plants.Ce.astype(complex), V)  # (S, 4, m)
    dr = np.real(wG[:, None, :] * CeV / lam[:, None, :]) / T  # (S, 4, m)
    ds = np.einsum("sjm,sm->sj", dr, weights)
    return s, ds


# --------------------------------------------------------------------------- simulation
@dataclass(frozen=True)
class LoopRecords:
    """Step responses of S scenarios on t_k = k T, k = 0..n.

    Attributes
    ----------
    t : ndarray, (n+1,)
    tip, alpha, alpha_meas, theta, v_cmd : ndarray, (S, n+1)
        True tip angle theta + alpha, true alpha, alpha as the law read it, hub angle [rad];
        commanded voltage before the clamp [V].
    theta_d, v_max : float
    """

    t: np.ndarray
    tip: np.ndarray
    alpha: np.ndarray
    alpha_meas: np.ndarray
    theta: np.ndarray
    v_cmd: np.ndarray
    theta_d: float
    v_max: float

    def results(self, spec: Any, label: str = "", delay_samples: int = 0) -> list[Any]:
        """The records as :class:`tuner.sim.closed_loop.SimulationResult` objects (for the
        plots and summaries that take them); the velocity columns are NaN (the loop's
        state is modal, not [alpha_dot, theta_dot])."""
        from tuner.sim.closed_loop import SimulationResult

        applied = np.clip(self.v_cmd, -self.v_max, self.v_max)
        if delay_samples:
            applied = np.concatenate([np.zeros((applied.shape[0], 1)), applied[:, :-1]], 1)
        nan = np.full(self.t.size, math.nan)
        return [
            SimulationResult(
                t=self.t,
                x=np.column_stack([self.alpha[i], self.theta[i], nan, nan]),
                v_cmd=self.v_cmd[i],
                v_applied=applied[i],
                spec=spec,
                label=label,
            )
            for i in range(self.tip.shape[0])
        ]

    def metrics_rows(self, **kwargs: Any) -> np.ndarray:
        """Exact metrics of every record (:func:`tuner.sim.metrics.step_metrics_batch`)."""
        from tuner.sim.metrics import step_metrics_batch

        return step_metrics_batch(
            self.t,
            self.tip,
            self.theta_d,
            alpha=self.alpha,
            v_cmd=self.v_cmd,
            v_max=self.v_max,
            **kwargs,
        )


def simulate_sampled(
    K: np.ndarray,
    plants: SampledPlants,
    *,
    theta_d: float,
    duration: float,
    v_max: float,
) -> LoopRecords:
    """Step responses from rest with the exact clamp, all scenarios at once.

    The record has round(duration / T) + 1 samples; at t_k the outputs are those of xi_k and
    the voltage commanded from them. The loop runs in a small C kernel when a compiler
    works, else in numpy (:mod:`tuner.sim.sampled_kernel`; the same records to rounding).
    """
    K, theta_d, duration, v_max, n = sampled_step(K, theta_d, duration, v_max, plants.loop.dt)
    H = np.einsum("j,sjm->sm", K, plants.Ce)  # V = H xi - K_theta theta_d
    rows = np.stack([plants.c_alpha, plants.c_theta, plants.c_meas], axis=1)  # (S, 3, m)
    V, out = step_plants(plants.F, plants.G, H, rows, K[1] * theta_d, v_max, n + 1)
    return LoopRecords(
        t=np.arange(n + 1) * plants.loop.dt,
        tip=out[3],
        alpha=out[0],
        alpha_meas=out[2],
        theta=out[1],
        v_cmd=V,
        theta_d=theta_d,
        v_max=v_max,
    )


def _pattern(a: np.ndarray) -> ca.Sparsity:
    """Union of the nonzeros of a stack (S, r, c) as a CasADi sparsity (r, c)."""
    nz = np.any(a != 0.0, axis=0)
    rows, cols = np.nonzero(nz)
    return ca.Sparsity.triplet(a.shape[1], a.shape[2], rows.tolist(), cols.tolist())


def _nonzeros(a: np.ndarray, sp: ca.Sparsity) -> np.ndarray:
    """Entries of each a[s] at the nonzeros of ``sp`` (CasADi's column-major order), (S, nnz)."""
    r, c = sp.get_triplet()
    return a[:, np.array(r, dtype=int), np.array(c, dtype=int)]


def sensitivity_function(
    plants: SampledPlants, n_steps: int, smoothness: float, *, use_jit: bool = True
) -> ca.Function:
    """The loop and its forward sensitivities to K, as one CasADi function of K.

    ``f(K, theta_d, v_max) -> Y`` with Y of shape (20, S (n_steps + 1)): rows [tip,
    d tip/dK (4), alpha, d alpha/dK (4), alpha as the law reads it, its d/dK (4), V_cmd,
    d V_cmd/dK (4)] at t_k = k T, scenario after scenario (offsets :data:`ROW_TIP`,
    :data:`ROW_ALPHA`, :data:`ROW_READ`, :data:`ROW_VOLTS`). The state carries
    Z = [xi, d xi/dK] (m x 5), propagated with the sensitivity equation
    D_(k+1) = F D_k + G sat'(V_k) dV_k/dK, dV_k/dK = e_k + K^T Ce D_k, through the smooth
    clamp of :func:`tuner.sim.closed_loop.saturate`. Only the structural nonzeros of F, G, Ce
    enter (as per-scenario columns of numbers); the one-scenario trajectory is
    ``mapaccum``-ed over time, JIT-compiled when a C compiler works (else CasADi's virtual
    machine) and cached per structure, so a new scenario set costs no new compilation; it
    is ``map``-ped over the scenarios on two threads.
    """
    one, cols = _compiled_loop(plants, n_steps, smoothness, use_jit)
    Kx, thx, vmx = ca.MX.sym("K", 4), ca.MX.sym("theta_d"), ca.MX.sym("v_max")
    allf = one.map(plants.size, "thread", 2)(ca.DM(cols), Kx, thx, vmx)
    return ca.Function(
        "sampled_sensitivities", [Kx, thx, vmx], [allf], ["K", "theta_d", "v_max"], ["Y"]
    )


def _compiled_loop(
    plants: SampledPlants, n_steps: int, smoothness: float, use_jit: bool
) -> tuple[ca.Function, np.ndarray]:
    """The cached one-scenario loop function for the structure of ``plants`` and the
    per-scenario columns of numbers it takes, (nnz, S)."""
    spF = _pattern(plants.F)
    spG = _pattern(plants.G[:, :, None])
    spC = _pattern(plants.Ce)
    rows = np.stack([plants.c_alpha, plants.c_theta, plants.c_meas], axis=1)  # (S, 3, m)
    spR = _pattern(rows)
    cols = np.concatenate(
        [
            _nonzeros(plants.F, spF),
            _nonzeros(plants.G[:, :, None], spG),
            _nonzeros(plants.Ce, spC),
            _nonzeros(rows, spR),
        ],
        axis=1,
    ).T
    one = _sensitivity_trajectory(
        plants.n_states,
        tuple(sp.serialize() for sp in (spF, spG, spC, spR)),
        int(n_steps),
        float(smoothness),
        bool(use_jit),
    )
    return one, cols


@lru_cache(maxsize=8)
def _sensitivity_trajectory(
    m: int,
    patterns: tuple[str, ...],
    n_steps: int,
    smoothness: float,
    use_jit: bool,
) -> ca.Function:
    """``one(c, K, theta_d, v_max) -> Y (20 x n_steps+1)`` for one scenario whose F, G, Ce
    and output rows have the nonzeros ``c`` in the serialised sparsity ``patterns``: the
    smooth-clamp loop and its K-derivatives (rows as :func:`sensitivity_function`)."""
    from tuner.sim.closed_loop import saturate
    from tuner.sim.native import jit_function

    spF, spG, spC, spR = (ca.Sparsity.deserialize(p) for p in patterns)
    sizes = [spF.nnz(), spG.nnz(), spC.nnz(), spR.nnz()]
    Z = ca.SX.sym("Z", m, 5)
    c = ca.SX.sym("c", sum(sizes))
    K = ca.SX.sym("K", 4)
    th, vm = ca.SX.sym("theta_d"), ca.SX.sym("v_max")
    parts = ca.vertsplit(c, np.cumsum([0, *sizes]).tolist())
    F = ca.SX(spF, parts[0])
    G = ca.SX(spG, parts[1])
    Ce = ca.SX(spC, parts[2])
    R = ca.SX(spR, parts[3])
    CZ = Ce @ Z
    e = CZ[:, 0] - ca.vertcat(0, th, 0, 0)
    v = ca.dot(K, e)
    RZ = R @ Z  # [alpha; theta; alpha read] and their sensitivities
    dv = e.T + K.T @ CZ[:, 1:]  # 1 x 4
    vs = ca.SX.sym("v")
    sat = saturate(vs, vm, "smooth", smoothness)
    sat_fn = ca.Function("smooth_clamp", [vs, vm], [sat, ca.gradient(sat, vs)])
    u, du_dv = sat_fn(v, vm)
    Z_next = F @ Z + G @ ca.horzcat(u, du_dv * dv)
    y = ca.vertcat((RZ[0, :] + RZ[1, :]).T, RZ[0, :].T, RZ[2, :].T, v, dv.T)
    step = ca.Function(
        "sampled_sensitivity_step", [ca.vec(Z), ca.vertcat(c, K, th, vm)], [ca.vec(Z_next), y]
    )
    acc = step.mapaccum("sampled_sensitivity", n_steps + 1)
    cs, Ks = ca.MX.sym("c", sum(sizes)), ca.MX.sym("K", 4)
    ths, vms = ca.MX.sym("theta_d"), ca.MX.sym("v_max")
    one = ca.Function(
        "sampled_sensitivity_one",
        [cs, Ks, ths, vms],
        [acc(ca.DM.zeros(Z.numel()), ca.vertcat(cs, Ks, ths, vms))[1]],
    )
    return jit_function(one, "sampled_sensitivity_one") if use_jit else one


class BufferedFunction:
    """A single-output CasADi function evaluated straight into a reused numpy array.

    CasADi's result is column-major, so an (r, c) output lands in an array of shape
    ``shape`` = (..., r) read in C order (``(c, r)`` for a plain matrix). This avoids the
    element-by-element DM -> numpy conversion (which costs more than the evaluation for
    outputs of millions of numbers) and builds the evaluation buffer once (~40 ms each).
    The returned array is overwritten by the next call.
    """

    def __init__(self, f: ca.Function, shape: tuple[int, ...], n_args: int) -> None:
        self.out = np.empty(shape)
        if self.out.size != f.sparsity_out(0).numel():
            raise ConfigError(f"BufferedFunction: shape {shape} does not hold {f.size_out(0)}")
        self.function = f
        self._buf, self._run = f.buffer()
        self._args = [np.zeros(f.sparsity_in(i).numel()) for i in range(n_args)]
        for i, a in enumerate(self._args):
            self._buf.set_arg(i, memoryview(a))
        self._buf.set_res(0, memoryview(self.out))

    def __call__(self, *args: Any) -> np.ndarray:
        for held, a in zip(self._args, args, strict=True):
            held[:] = np.asarray(a, dtype=float).ravel()
        self._run()
        return self.out


# --------------------------------------------------------------------------- CasADi
@cache
def trajectory_function(
    m: int, n_steps: int, clamp: str = "smooth", smoothness: float = 50.0
) -> ca.Function:
    """``traj(xi0[m], K[4], F[m*m], G[m], Ce[4*m], rows[2*m], theta_d, v_max) ->
    (tip[1 x n+1], alpha[1 x n+1], V_cmd[1 x n+1])``: the loop of the module docstring in
    CasADi (``mapaccum``), for gradients in K; matrices column-major (``F.T.ravel()``);
    ``rows`` = [c_alpha, c_theta]. Cached per size."""
    from tuner.sim.closed_loop import saturate

    xi = ca.SX.sym("xi", m)
    K = ca.SX.sym("K", 4)
    F = ca.SX.sym("F", m * m)
    G = ca.SX.sym("G", m)
    Ce = ca.SX.sym("Ce", 4 * m)
    rows = ca.SX.sym("rows", 2 * m)
    th = ca.SX.sym("theta_d")
    vm = ca.SX.sym("v_max")
    Fm = ca.reshape(F, m, m)
    Cem = ca.reshape(Ce, 4, m)
    e = Cem @ xi - ca.vertcat(0, th, 0, 0)
    v = ca.dot(K, e)
    u = saturate(v, vm, clamp, smoothness)
    x_next = Fm @ xi + G * u
    alpha = ca.dot(rows[:m], xi)
    tip = alpha + ca.dot(rows[m:], xi)
    step = ca.Function(
        "sampled_step", [xi, ca.vertcat(K, F, G, Ce, rows, th, vm)], [x_next, tip, alpha, v]
    )
    acc = step.mapaccum("sampled_loop", n_steps + 1)
    xi0 = ca.MX.sym("xi0", m)
    Ks = ca.MX.sym("K", 4)
    Fs, Gs, Ces = ca.MX.sym("F", m * m), ca.MX.sym("G", m), ca.MX.sym("Ce", 4 * m)
    Rs, ths, vms = ca.MX.sym("rows", 2 * m), ca.MX.sym("theta_d"), ca.MX.sym("v_max")
    # one column: mapaccum broadcasts it to every step without a copy per step
    _, tip_all, alpha_all, v_all = acc(xi0, ca.vertcat(Ks, Fs, Gs, Ces, Rs, ths, vms))
    return ca.Function(
        "sampled_trajectory",
        [xi0, Ks, Fs, Gs, Ces, Rs, ths, vms],
        [tip_all, alpha_all, v_all],
        ["xi0", "K", "F", "G", "Ce", "rows", "theta_d", "v_max"],
        ["tip", "alpha", "V_cmd"],
    )


def scenario_columns(plants: SampledPlants) -> np.ndarray:
    """Per-scenario matrices as columns (F, G, Ce, [c_alpha, c_theta]) for
    :func:`trajectory_function`, shape (m*m + m + 4m + 2m, S), column-major blocks."""
    S = plants.size
    return np.column_stack(
        [
            np.concatenate(
                [
                    plants.F[i].T.ravel(),
                    plants.G[i],
                    plants.Ce[i].T.ravel(),
                    plants.c_alpha[i],
                    plants.c_theta[i],
                ]
            )
            for i in range(S)
        ]
    )


# --------------------------------------------------------------------------- the gate
@dataclass(frozen=True)
class StabilityCheck:
    """Eigenvalue check of one gain row on the loop that runs (both alpha readings).

    Attributes
    ----------
    passed : bool
        Every checked scenario's sampled closed loop has spectral radius < 1 with both the
        gauge and the tip-angle reading.
    model : str
        :attr:`LoopModel.label` of the loop checked (with the gauge reading).
    loop : dict
        :meth:`LoopModel.to_dict`.
    counts : dict
        Number of scenarios checked per set (e.g. ``{"holdout": 256, "corners": 2048}``).
    worst_radius, worst_rate : dict
        Per reading (``gauge``, ``tip``): the largest spectral radius [-] and the
        corresponding decay rate -ln(rho) rate_hz [1/s] (negative: unstable).
    worst_where : dict
        Per reading: the set and index of the worst scenario.
    box : dict or None
        The uncertainty box the sets were drawn from (``UncertaintyBox.to_spec()``), when
        the caller names it; recorded, so the file's binding covers it.
    """

    passed: bool
    model: str
    loop: dict[str, Any]
    counts: dict[str, int]
    worst_radius: dict[str, float]
    worst_rate: dict[str, float]
    worst_where: dict[str, str]
    box: dict[str, Any] | None = None

    @property
    def reason(self) -> str:
        """One line: why the check failed ('' when it passed)."""
        bad = [
            f"{src} reading: spectral radius {self.worst_radius[src]:.6f} "
            f"(decay {self.worst_rate[src]:+.3f} 1/s) at {self.worst_where[src]}"
            for src in self.worst_radius
            if self.worst_radius[src] >= 1.0
        ]
        return ("unstable: " + "; ".join(bad)) if bad else ""

    def record(self) -> dict[str, Any]:
        """The ``validation`` block of the gains file."""
        return {
            "verdict": "pass" if self.passed else "fail",
            "model": self.model,
            "loop": self.loop,
            "readings": list(self.worst_radius),
            "scenarios": self.counts,
            "worst_spectral_radius": self.worst_radius,
            "worst_decay_rate_per_s": self.worst_rate,
            "worst_scenario": self.worst_where,
            "reason": self.reason,
            **({"box": self.box} if self.box is not None else {}),
        }


def discretise_sets(
    loop: LoopModel, sets: dict[str, list[Scenario]]
) -> dict[str, dict[str, SampledPlants]]:
    """``{set name: {reading: plants}}`` for both alpha readings (empty sets dropped), so
    that many gain rows can be checked without discretising again."""
    return {
        name: {src: discretise(sc, loop.reading(src)) for src in ALPHA_SOURCES}
        for name, sc in sets.items()
        if sc
    }


def stability_check(
    K: np.ndarray,
    loop: LoopModel,
    plant_sets: dict[str, dict[str, SampledPlants]],
    box: dict[str, Any] | None = None,
) -> StabilityCheck:
    """Check ``K`` on ``loop`` for every scenario of ``plant_sets``
    (:func:`discretise_sets`, e.g. hold-out and corners), with the gauge and with the
    tip-angle reading (exact eigenvalues); ``box`` (the sets' box, ``to_spec()``) is
    recorded as given."""
    radius: dict[str, float] = {}
    rate: dict[str, float] = {}
    where: dict[str, str] = {}
    for src in ALPHA_SOURCES:
        worst, at = -1.0, ""
        for name, by_src in plant_sets.items():
            rho = spectral_radius(K, by_src[src])
            i = int(np.argmax(rho))
            if rho[i] > worst:
                worst, at = float(rho[i]), f"{name} #{i}"
        radius[src] = worst
        rate[src] = -math.log(worst) * loop.rate_hz if worst > 0 else math.inf
        where[src] = at
    return StabilityCheck(
        passed=all(r < 1.0 for r in radius.values()),
        model=loop.reading("gauge").label,
        loop=loop.to_dict(),
        counts={name: by_src["gauge"].size for name, by_src in plant_sets.items()},
        worst_radius=radius,
        worst_rate=rate,
        worst_where=where,
        box=box,
    )
