"""The higher-fidelity closed loop: the assumed-modes plant, its sensors and the sampled law.

One step response from rest at the origin, sample by sample on t_k = k / rate_hz:

1. the true outputs of the plant (:class:`plant.hifi_sim.HifiPlant`) at t_k;
2. the sensors' readings of them (:class:`plant.sensors.Sensors`: encoder counts, strain
   gauge through the ADC, seeded noise);
3. the sampled law (the arithmetic of :class:`tuner.control.sampled_law.SampledController`,
   the one the rig runner steps, on arrays over the plants): filtered velocities (or, with
   ``velocity = "exact"``, the true ones), V_cmd = K . e and the clamp;
4. the voltage held over [t_k, t_(k+1)) (zero-order hold), optionally one sample late.

The experiment (modes, rate, sensors, filters, friction, inductance, seed) is a
:class:`plant.hifi_sim.HifiSpec`.

:func:`simulate_high_fidelity_batch` steps P plants together, one sample of every plant per
iteration, vectorised over the plant axis (:class:`plant.hifi_sim.HifiPlantBatch`,
:class:`plant.sensors.SensorBatch`, the law's filters and clamp elementwise); each plant may
have its own spec (modes, damping, sensors, noise seed, friction, inductance) as long as the
loop itself (rate, delay, velocity source, filter) is shared. :func:`simulate_high_fidelity`
is its batch of one. Every record is computed to its end (no early exit).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.assumed_modes import AssumedModesParams
from plant.errors import ConfigError
from plant.hifi_sim import HifiPlant, HifiPlantBatch, HifiSpec
from plant.parameters import ACTUATOR_LIMIT_V
from plant.sensors import SensorBatch
from tuner.control.sampled_law import DerivativeFilter
from tuner.sim.closed_loop import StateAngles, sampled_step

__all__ = ["HifiResult", "simulate_high_fidelity", "simulate_high_fidelity_batch"]


@dataclass(frozen=True)
class HifiResult(StateAngles):
    """A sampled-data step response on t_k = k / rate_hz, k = 0..n.

    Attributes
    ----------
    t : ndarray, (n+1,)
        Sample times [s].
    x : ndarray, (n+1, 4)
        True [alpha, theta, alpha_dot, theta_dot] at the samples [rad, rad/s].
    theta_meas, alpha_meas : ndarray, (n+1,)
        Angles as measured (encoder counts, gauge volts by Appendix A) [rad].
    theta_dot_est, alpha_dot_est : ndarray, (n+1,)
        Velocities the law used [rad/s].
    v_cmd : ndarray, (n+1,)
        Law output K . e at t_k before the clamp [V].
    v_applied : ndarray, (n+1,)
        Voltage on the motor during [t_k, t_(k+1)) [V] (the clamped command, one sample
        late with ``delay_samples = 1``).
    encoder_counts : ndarray of int, (n+1,)
    gauge_volts : ndarray, (n+1,)
    theta_d, v_max : float
        Set-point [rad] and clamp [V].
    spec : HifiSpec
    """

    t: np.ndarray
    x: np.ndarray
    theta_meas: np.ndarray
    alpha_meas: np.ndarray
    theta_dot_est: np.ndarray
    alpha_dot_est: np.ndarray
    v_cmd: np.ndarray
    v_applied: np.ndarray
    encoder_counts: np.ndarray
    gauge_volts: np.ndarray
    theta_d: float
    v_max: float
    spec: HifiSpec

    @property
    def tip_measured(self) -> np.ndarray:
        """Tip angle as the sensors see it, theta_meas + alpha_meas [rad]."""
        return self.theta_meas + self.alpha_meas


_COLUMNS = ("theta_meas", "alpha_meas", "theta_dot_est", "alpha_dot_est", "v_cmd", "v_applied")
"""The float columns of :class:`HifiResult` that the loop fills sample by sample."""


def simulate_high_fidelity(
    K: np.ndarray,
    plant: AssumedModesParams | HifiPlant,
    *,
    theta_d: float,
    duration: float,
    v_max: float = ACTUATOR_LIMIT_V,
    spec: HifiSpec | None = None,
    gauge_length: float | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> HifiResult:
    """Step response of the higher-fidelity loop from rest at the origin.

    Parameters
    ----------
    K : array_like, (4,)
        Gain row on e = [alpha, theta - theta_d, alpha_dot, theta_dot] [V/rad, V s/rad].
    plant : AssumedModesParams or HifiPlant
        The plant; an AssumedModesParams gets ``spec``'s friction and inductance.
    theta_d : float
        Set-point step [rad], non-zero.
    duration : float
        Record length [s], > 0.
    v_max : float
        Clamp [V], > 0 (default :data:`~plant.parameters.ACTUATOR_LIMIT_V`).
    spec : HifiSpec, optional
        Loop, sensor and filter settings (default :class:`HifiSpec`).
    gauge_length : float, optional
        Link length the gauge conversion alpha = 0.0254 V / L assumes [m] (default: the
        plant's own L, a gauge calibrated on the actual link).
    progress : callable, optional
        Called as ``progress(k, n)`` every 1000 samples.

    Returns
    -------
    HifiResult

    Raises
    ------
    ConfigError
        Bad K, theta_d, duration, v_max or spec.
    """
    spec = HifiSpec() if spec is None else spec
    if not isinstance(spec, HifiSpec):
        raise ConfigError(f"spec: expected a HifiSpec, got {type(spec).__name__}")
    return simulate_high_fidelity_batch(
        K,
        [plant],
        theta_d=theta_d,
        duration=duration,
        v_max=v_max,
        specs=[spec],
        gauge_lengths=[gauge_length],
        progress=progress,
    )[0]


SHARED_FIELDS = ("rate_hz", "delay_samples", "velocity", "filter_cutoff", "filter_damping")
"""The :class:`HifiSpec` fields every plant of one batch must share (the loop itself)."""


def simulate_high_fidelity_batch(
    K: np.ndarray,
    plants: Sequence[AssumedModesParams | HifiPlant],
    *,
    theta_d: float,
    duration: float,
    v_max: float = ACTUATOR_LIMIT_V,
    specs: Sequence[HifiSpec],
    gauge_lengths: Sequence[float | None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[HifiResult]:
    """Step responses of P plants on the higher-fidelity loop, stepped together.

    The same as :func:`simulate_high_fidelity` on each plant with its spec (``specs[i]``,
    ``gauge_lengths[i]``), computed one sample of every plant per iteration. The specs may
    differ in modes, modal damping, sensors, noise seed, friction and inductance; they must
    share :data:`SHARED_FIELDS`. ``K`` is one gain row (4,) for all plants or one per plant
    (P, 4), ``theta_d`` one set-point [rad] or one per plant (P,); ``v_max`` and ``duration``
    are shared. Memory: about 110 bytes per plant and sample for the records (chunking a
    large Monte Carlo is the caller's job); the results' arrays are rows of the batch's
    arrays (keeping one result keeps its batch's records).

    Raises
    ------
    ConfigError
        Bad K, theta_d, duration or v_max; ``plants`` empty; ``specs`` (or ``gauge_lengths``)
        not one per plant, not HifiSpec, or differing in a shared field.
    """
    plants, specs, lengths = _checked_batch(plants, specs, gauge_lengths)
    lead = specs[0]
    K, theta_d, v_max, n = _checked_steps(K, theta_d, duration, v_max, lead.dt, len(plants))
    hifi = [_hifi_plant(p, s) for p, s in zip(plants, specs, strict=True)]
    sensors = SensorBatch(
        [s.sensors for s in specs],
        [g or p.L_link for g, p in zip(lengths, hifi, strict=True)],
        [s.seed for s in specs],
        n + 1,
    )
    f = DerivativeFilter(lead.dt, lead.filter_cutoff, lead.filter_damping)
    law = (K, theta_d, v_max, f)
    cols = _run_samples(HifiPlantBatch(hifi, lead.dt), sensors, law, lead, n, progress)
    t = np.arange(n + 1) * lead.dt
    counts = cols.pop("encoder_counts").astype(np.int64)
    x_true = cols.pop("x")
    return [
        HifiResult(
            t=t,
            x=x_true[i],
            encoder_counts=counts[i],
            theta_d=float(theta_d[i]),
            v_max=v_max,
            spec=spec,
            **{name: col[i] for name, col in cols.items()},
        )
        for i, spec in enumerate(specs)
    ]


def _checked_steps(
    K: Any, theta_d: Any, duration: Any, v_max: Any, dt: float, P: int
) -> tuple[np.ndarray, np.ndarray, float, int]:
    """(K (P, 4), theta_d (P,), v_max, n samples): one gain row and set-point, or one per
    plant, each checked as :func:`tuner.sim.closed_loop.sampled_step` checks them."""
    rows = [K] * P if np.ndim(K) < 2 else list(K)
    steps = [theta_d] * P if np.ndim(theta_d) == 0 else list(theta_d)
    for name, got in (("K", rows), ("theta_d", steps)):
        if len(got) != P:
            raise ConfigError(
                f"{name}: expected one for all plants or one per plant ({P}), got {len(got)}"
            )
    checked = [sampled_step(k, t, duration, v_max, dt) for k, t in zip(rows, steps, strict=True)]
    K = np.array([c[0] for c in checked])
    return K, np.array([c[1] for c in checked]), checked[0][3], checked[0][4]


def _checked_batch(
    plants: Sequence[AssumedModesParams | HifiPlant],
    specs: Sequence[HifiSpec],
    gauge_lengths: Sequence[float | None] | None,
) -> tuple[list, list[HifiSpec], list[float | None]]:
    """The batch's plants, specs and gauge lengths as lists of one per plant (module rules)."""
    plants = list(plants)
    if not plants:
        raise ConfigError("plants: expected at least one plant, got none")
    specs = list(specs)
    if len(specs) != len(plants):
        raise ConfigError(
            f"specs: expected one HifiSpec per plant ({len(plants)}), got {len(specs)}"
        )
    for i, spec in enumerate(specs):
        if not isinstance(spec, HifiSpec):
            raise ConfigError(f"specs[{i}]: expected a HifiSpec, got {type(spec).__name__}")
        for name in SHARED_FIELDS:
            if getattr(spec, name) != getattr(specs[0], name):
                raise ConfigError(
                    f"specs[{i}].{name}: every plant of a batch shares the loop, expected "
                    f"{getattr(specs[0], name)!r} (specs[0]), got {getattr(spec, name)!r}"
                )
    lengths = [None] * len(plants) if gauge_lengths is None else list(gauge_lengths)
    if len(lengths) != len(plants):
        raise ConfigError(
            f"gauge_lengths: expected one per plant ({len(plants)}), got {len(lengths)}"
        )
    return plants, specs, lengths


def _hifi_plant(plant: AssumedModesParams | HifiPlant, spec: HifiSpec) -> HifiPlant:
    """``plant`` as a :class:`HifiPlant` (an AssumedModesParams gets ``spec``'s friction,
    inductance and gauge position)."""
    if isinstance(plant, AssumedModesParams):
        return HifiPlant.from_assumed_modes(
            plant,
            coulomb_Nm=spec.coulomb_Nm,
            coulomb_smoothing=spec.coulomb_smoothing,
            motor_inductance_H=spec.motor_inductance_H,
            gauge_position=spec.gauge_position,
        )
    if not isinstance(plant, HifiPlant):
        raise ConfigError(
            f"plant: expected AssumedModesParams or HifiPlant, got {type(plant).__name__}"
        )
    return plant


def _run_samples(
    plant: HifiPlantBatch,
    sensors: SensorBatch,
    law: tuple[np.ndarray, np.ndarray, float, DerivativeFilter],
    spec: HifiSpec,
    n: int,
    progress: Callable[[int, int], None] | None,
) -> dict[str, np.ndarray]:
    """Step plants, sensors and law over samples k = 0..n from rest at the origin; the
    records by column name, (P, n+1) (``x``: (P, n+1, 4)), elementwise per plant the
    arithmetic of :class:`SampledController` (filters at rest on the first sample, V = K . e,
    the clamp with 0 V for NaN)."""
    P = plant.size
    rec = _Recorder(P, n)
    K, theta_d, v_max, f = law  # f: the coefficients of both derivative filters
    # transposed direct form II: A = [[-a1, 1], [-a2, 0]] (DerivativeFilter.state_space)
    a00, a10 = f.A[0, 0], f.A[1, 0]
    (b0, b1), d = f.B, f.D
    rest = np.linalg.solve(np.eye(2) - f.A, f.B)  # filter state at rest per unit input
    k_a, k_t, k_ad, k_td = K.T.copy()
    exact = spec.velocity == "exact"
    v_prev = np.zeros(P)
    for k in range(n + 1):
        y = plant.outputs()  # (P, 5): alpha, theta, alpha_dot, theta_dot, gauge
        counts, volts, u = sensors.read(k, y[:, 4], y[:, 1])  # u: measured [theta; alpha]
        if k == 0:  # both filters at rest at the first sample's angles
            s0, s1 = rest[0] * u, rest[1] * u
        if exact:
            vel = y[:, 3:1:-1].T  # [theta_dot; alpha_dot]
        else:  # y = C s + D u, s+ = A s + B u with C = [1, 0], A = [[a00, 1], [a10, 0]]
            vel = s0 + d * u
            s0, s1 = a00 * s0 + s1 + b0 * u, a10 * s0 + b1 * u
        theta, alpha = u
        v_cmd = alpha * k_a + (theta - theta_d) * k_t + vel[1] * k_ad + vel[0] * k_td
        v_now = np.minimum(np.maximum(v_cmd, -v_max), v_max)
        v_now = np.where(v_cmd == v_cmd, v_now, 0.0)  # 0 V for NaN (SampledController.clamp)
        applied = v_now if spec.delay_samples == 0 else v_prev
        v_prev = v_now
        rec.write(k, (u, vel, v_cmd, applied, volts, counts), y)
        if k < n:
            plant.advance(applied)
        if progress is not None and k % 1000 == 0:
            progress(k, n)
    return rec.cols


class _Recorder:
    """The records (P, n+1) by column name (``x``: (P, n+1, 4)), filled through a buffer of
    :attr:`BLOCK` samples per column (one sample's values are contiguous over the plants, a
    record's over the samples: a sample written straight into the records touches P rows;
    a block of 32 written per column costs a twentieth, measured)."""

    BLOCK = 32
    NAMES = (*_COLUMNS, "gauge_volts", "encoder_counts")

    def __init__(self, P: int, n: int) -> None:
        self.cols = {k: np.empty((P, n + 1)) for k in self.NAMES}
        self.cols["x"] = np.empty((P, n + 1, 4))
        self.buf = np.empty((len(self.NAMES) + 4, self.BLOCK, P))
        self.n = n

    def write(self, k: int, values: tuple[np.ndarray, ...], y: np.ndarray) -> None:
        """Sample ``k``: the values of :attr:`NAMES` in order, each (P,) or a few of them
        stacked (m, P); the true outputs y (P, >= 4)."""
        j = k % self.BLOCK
        i = 0
        for v in values:
            m = 1 if v.ndim == 1 else v.shape[0]
            self.buf[i : i + m, j] = v
            i += m
        self.buf[i:, j] = y[:, :4].T
        if j == self.BLOCK - 1 or k == self.n:
            k0, m = k - j, j + 1
            for c, name in enumerate(self.NAMES):
                self.cols[name][:, k0 : k0 + m] = self.buf[c, :m].T
            for c in range(4):
                self.cols["x"][:, k0 : k0 + m, c] = self.buf[i + c, :m].T
