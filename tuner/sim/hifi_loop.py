"""The higher-fidelity closed loop: the assumed-modes plant, its sensors and the sampled law.

One step response from rest at the origin, sample by sample on t_k = k / rate_hz:

1. the true outputs of the plant (:class:`plant.hifi_sim.HifiPlant`) at t_k;
2. the sensors' readings of them (:class:`plant.sensors.Sensors`: encoder counts, strain
   gauge through the ADC, seeded noise);
3. the sampled law (:class:`tuner.control.sampled_law.SampledController`, the one the rig
   runner steps): filtered velocities (or, with ``velocity = "exact"``, the true ones),
   V_cmd = K . e and the clamp;
4. the voltage held over [t_k, t_(k+1)) (zero-order hold), optionally one sample late.

The experiment (modes, rate, sensors, filters, friction, inductance, seed) is a
:class:`plant.hifi_sim.HifiSpec`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from plant.assumed_modes import AssumedModesParams
from plant.errors import ConfigError
from plant.hifi_sim import HifiPlant, HifiSpec
from plant.parameters import ACTUATOR_LIMIT_V
from plant.sensors import Sensors
from tuner.control.sampled_law import SampledController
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
    K, theta_d, duration, v_max, n = sampled_step(K, theta_d, duration, v_max, spec.dt)
    plant = _hifi_plant(plant, spec)
    sensors = Sensors(spec.sensors, gauge_length or plant.L_link, seed=spec.seed)
    ctrl = SampledController(
        K,
        theta_d=theta_d,
        v_max=v_max,
        dt=spec.dt,
        cutoff=spec.filter_cutoff,
        damping=spec.filter_damping,
    )
    return _run_samples(plant, sensors, ctrl, spec, n, progress)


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
    plant: HifiPlant,
    sensors: Sensors,
    ctrl: SampledController,
    spec: HifiSpec,
    n: int,
    progress: Callable[[int, int], None] | None,
) -> HifiResult:
    """Step plant, sensors and law over samples k = 0..n from rest at the origin."""
    cols = {k: np.zeros(n + 1) for k in (*_COLUMNS, "gauge_volts")}
    counts = np.zeros(n + 1, dtype=np.int64)
    x_true = np.zeros((n + 1, 4))
    exact = spec.velocity == "exact"
    v_prev = 0.0
    plant.reset()
    for k in range(n + 1):
        y = plant.outputs()
        x_true[k] = y
        r = sensors.read(plant.gauge_alpha(), y[1])
        thd, ald = ctrl.velocities(r.theta, r.alpha)
        if exact:
            thd, ald = float(y[3]), float(y[2])
        v_cmd, v_now = ctrl.command(r.theta, r.alpha, thd, ald)
        applied = v_now if spec.delay_samples == 0 else v_prev
        v_prev = v_now
        for name, value in zip(_COLUMNS, (r.theta, r.alpha, thd, ald, v_cmd, applied), strict=True):
            cols[name][k] = value
        cols["gauge_volts"][k] = r.gauge_volts
        counts[k] = r.encoder_counts
        if k < n:
            plant.advance(spec.dt, applied)
        if progress is not None and k % 1000 == 0:
            progress(k, n)
    return HifiResult(
        t=np.arange(n + 1) * spec.dt,
        x=x_true,
        encoder_counts=counts,
        theta_d=ctrl.theta_d,
        v_max=ctrl.v_max,
        spec=spec,
        **cols,
    )


# stand-in: replaced by wt-hifi's batch at merge
def simulate_high_fidelity_batch(
    K: np.ndarray,
    plants: Sequence[AssumedModesParams | HifiPlant],
    *,
    theta_d: float,
    duration: float,
    v_max: float,
    specs: Sequence[HifiSpec],
    gauge_lengths: Sequence[float | None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[HifiResult]:
    """:func:`simulate_high_fidelity` of every plant with its own spec (and gauge length)."""
    lengths = [None] * len(plants) if gauge_lengths is None else list(gauge_lengths)
    return [
        simulate_high_fidelity(
            K, p, theta_d=theta_d, duration=duration, v_max=v_max, spec=s, gauge_length=g
        )
        for p, s, g in zip(plants, specs, lengths, strict=True)
    ]
