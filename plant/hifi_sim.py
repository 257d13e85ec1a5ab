"""Higher-fidelity plant and experiment: the assumed-modes link, sampled, with sensors.

What the design-model simulation (``tuner.sim.closed_loop``) leaves out, and the
higher-fidelity closed loop (``tuner.sim.hifi_loop.simulate_high_fidelity``) adds, described
here by :class:`HifiSpec` and integrated by :class:`HifiPlant`:

- the distributed link: N clamped-free modes on the hub (:mod:`plant.assumed_modes`, eq. 24),
  each sample's plant built with :meth:`AssumedModesParams.from_design`;
- a digital controller: the law runs at ``rate_hz`` (default 1 kHz) and its voltage is held
  between samples (zero-order hold), optionally one sample late (computation delay);
- the sensors of :mod:`plant.sensors`: encoder counts (4096 per revolution), the strain gauge
  of Appendix A through a quantising ADC, with seeded noise and a calibration-gain error;
- velocities estimated as the rig must, by the second-order high-pass derivative filter
  (Tustin), instead of being read from the state;
- optionally Coulomb friction at the hub and the motor's armature inductance.

Between two samples the voltage is constant. The plant is linear except for Coulomb
friction, so without friction each sample period is propagated exactly,
x+ = Phi x + Gamma V with [Phi Gamma; 0 1] = expm([A B; 0 0] dt) (the exact ZOH
discretisation); with friction, classic RK4 substeps are used (step chosen from the fastest
eigenvalue, see :meth:`HifiPlant.substeps`). Both are cross-checked against
``scipy.integrate.solve_ivp`` in the tests.

The controller is the sampled law of ``tuner.control.sampled_law`` (a gain row K on
e = [alpha, theta - theta_d, alpha_dot, theta_dot] with the clamp at +-v_max, docs/design.md
section 2); ``plant`` does not import ``tuner``, so the loop that steps plant, sensors and law
together lives in ``tuner.sim.hifi_loop``.
"""

from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from plant.errors import ConfigError
from plant.parameters import FlexibleLinkParams
from plant.sensors import FILTER_CUTOFF_RAD_S, FILTER_DAMPING, SensorSpec, check_below_nyquist
from plant.validation import choice, is_whole, real, whole

if TYPE_CHECKING:
    from plant.assumed_modes import AssumedModesParams

# The models (plant.assumed_modes, plant.design_model: CasADi) and scipy are imported where
# they are used, so that HifiSpec's defaults are readable without them (cltune rig --help).

__all__ = [
    "COULOMB_MAX_NM",
    "RK4_STEPS_PER_S_MAX",
    "SRV02_MOTOR_INDUCTANCE_H",
    "VELOCITY_SOURCES",
    "HifiPlant",
    "HifiPlantBatch",
    "HifiSpec",
    "zoh_stack",
]

VELOCITY_SOURCES: tuple[str, ...] = ("filter", "exact")
"""``filter``: alpha_dot, theta_dot from the derivative filters (as on the rig);
``exact``: read from the plant state (an idealisation, for cross-checks)."""

SRV02_MOTOR_INDUCTANCE_H = 0.18e-3
"""Armature inductance of the SRV02 motor [H] (Quanser SRV02 manual; L/R = 69 us)."""


COULOMB_MAX_NM = 1.0
"""The largest plausible hub Coulomb friction [N m]: about the torque the SRV02 gives at 10 V
stalled (K_t K_g eta_m eta_g 10 V / R_m = 1.3 N m); a friction above it holds the hub still
whatever the law commands (the SRV02's own is of the order of 0.01 N m)."""

RK4_STEPS_PER_S_MAX = 2e5
"""The integrator's step budget with friction [RK4 steps per simulated second]: h rho <= 0.2
(:meth:`HifiPlant.substeps`) with rho the fastest rate. A plant that needs more (friction
too steep for its smoothing, modes too stiff) is refused when it is built, instead of a run
that takes hours per simulated second and cannot be stopped between its steps."""


@dataclass(frozen=True, kw_only=True)
class HifiSpec:
    """The higher-fidelity experiment around a plant (everything except the gains).

    Attributes
    ----------
    rate_hz : float
        Controller sample rate [Hz] (default 1000; Quanser rigs run 1 kHz or 500 Hz).
    delay_samples : int
        0: the voltage computed at t_k is applied from t_k; 1: from t_(k+1) (default 0).
    n_modes : int
        Number N of assumed modes of the link (default 3).
    stiffness_match : str
        How EI follows from K_st, ``"frequency"`` (default) or ``"static"``
        (:meth:`AssumedModesParams.from_design`).
    modal_damping : float
        Damping ratio of every hub-clamped link mode [-], >= 0 (default 0.01). The design
        model has no link damping; a steel ruler has roughly 0.005-0.02 of structural
        damping, and without any the second mode (~132 rad/s) is destabilised by the law's
        alpha feedback (spillover) for typical CL gains, see docs/hardware.md.
    sensors : SensorSpec
        Encoder and gauge imperfections (default: 4096 counts, 12-bit ADC, 2 mV noise).
    velocity : str
        ``"filter"`` (default) or ``"exact"``, see :data:`VELOCITY_SOURCES`.
    filter_cutoff : float
        Cut-off wc of the derivative filter [rad/s] (default 2 pi 50).
    filter_damping : float
        Damping zeta of the derivative filter [-] (default 0.9).
    gauge_position : float or None
        Where the strain gauge sits, x/L (default 0: at the clamp, as on the FLEXGAGE). It
        reads root strain calibrated on mode 1 (:func:`plant.assumed_modes.gauge_weights`);
        ``None`` idealises it to read the true tip deflection angle.
    coulomb_Nm : float
        Coulomb friction torque at the hub (output side) [N m], >= 0 (default 0).
    coulomb_smoothing : float
        Velocity scale of the friction's tanh regularisation [rad/s], > 0 (default 0.01):
        tau = -coulomb_Nm tanh(theta_dot / coulomb_smoothing).
    motor_inductance_H : float
        Armature inductance [H], >= 0 (default 0 = current follows the voltage instantly, as
        in eq. 31; the SRV02's is :data:`SRV02_MOTOR_INDUCTANCE_H`).
    seed : int
        Seed of the sensor noise.
    """

    rate_hz: float = 1000.0
    delay_samples: int = 0
    n_modes: int = 3
    stiffness_match: str = "frequency"
    modal_damping: float = 0.01
    sensors: SensorSpec = field(default_factory=SensorSpec)
    velocity: str = "filter"
    filter_cutoff: float = FILTER_CUTOFF_RAD_S
    filter_damping: float = FILTER_DAMPING
    gauge_position: float | None = 0.0
    coulomb_Nm: float = 0.0
    coulomb_smoothing: float = 0.01
    motor_inductance_H: float = 0.0
    seed: int = 0

    @property
    def dt(self) -> float:
        """Sample period 1 / rate_hz [s]."""
        return 1.0 / self.rate_hz

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate_hz", real("rate_hz", self.rate_hz, lo=0, lo_open=True))
        if not is_whole(self.delay_samples) or self.delay_samples not in (0, 1):
            raise ConfigError(f"delay_samples: expected 0 or 1, got {self.delay_samples!r}")
        if not isinstance(self.sensors, SensorSpec):
            raise ConfigError(f"sensors: expected a SensorSpec, got {type(self.sensors).__name__}")
        choice("velocity", self.velocity, VELOCITY_SOURCES)
        for name, strict in (
            ("filter_cutoff", True),
            ("filter_damping", True),
            ("coulomb_smoothing", True),
            ("motor_inductance_H", False),
            ("modal_damping", False),
        ):
            object.__setattr__(self, name, real(name, getattr(self, name), lo=0, lo_open=strict))
        object.__setattr__(self, "coulomb_Nm", _coulomb(self.coulomb_Nm))
        whole("seed", self.seed)
        if self.gauge_position is not None:
            from plant.assumed_modes import _check_gauge_position

            object.__setattr__(self, "gauge_position", _check_gauge_position(self.gauge_position))
        # Check the filter against the rate now rather than at the first sample.
        check_below_nyquist(self.filter_cutoff, self.dt)
        # n_modes and stiffness_match are checked by AssumedModesParams.
        self.plant_params(FlexibleLinkParams())

    @classmethod
    def ideal(cls, **changes: Any) -> HifiSpec:
        """Ideal sensors, exact velocities, no delay (then only sampling and the modes differ)."""
        base = {"sensors": SensorSpec.ideal(), "velocity": "exact", "delay_samples": 0}
        return cls(**{**base, **changes})

    def plant_params(self, design: FlexibleLinkParams) -> AssumedModesParams:
        """The assumed-modes plant of this spec for the design parameters ``design``."""
        from plant.assumed_modes import AssumedModesParams

        return AssumedModesParams.from_design(
            design,
            n_modes=self.n_modes,
            stiffness_match=self.stiffness_match,  # type: ignore[arg-type]
            modal_damping=self.modal_damping,
        )

    def to_dict(self) -> dict[str, Any]:
        """Every field as plain data (for reports and log headers)."""
        d = dataclasses.asdict(self)
        d["sensors"] = dataclasses.asdict(self.sensors)
        return d


def _coulomb(value: Any) -> float:
    """A hub Coulomb friction [N m]: finite, in [0, :data:`COULOMB_MAX_NM`]."""
    return real("coulomb_Nm", value, lo=0, hi=COULOMB_MAX_NM)


def _with_motor_current(
    A: np.ndarray,
    B: np.ndarray,
    B_torque: np.ndarray,
    Cy: np.ndarray,
    Cg: np.ndarray,
    L_m: float,
    R_m: float,
    K_emf: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, B_torque, Cy, Cg) with the motor current i as an extra, last state.

    L di/dt = V - R i - K_m K_g theta_dot, and the plant sees the voltage
    V_eff = R i + K_m K_g theta_dot that would drive the same current without inductance, so
    beta V_eff - D_eq theta_dot = torque - B_eq theta_dot exactly (eq. 31 with the current
    made explicit).
    """
    n = A.shape[0]
    theta_dot_row = Cy[3]
    A = np.block(
        [
            [A + np.outer(B, K_emf * theta_dot_row), (B * R_m)[:, None]],
            [(-K_emf / L_m * theta_dot_row)[None, :], np.array([[-R_m / L_m]])],
        ]
    )
    B = np.append(np.zeros(n), 1.0 / L_m)
    return A, B, np.append(B_torque, 0.0), np.hstack([Cy, np.zeros((4, 1))]), np.append(Cg, 0.0)


class HifiPlant:
    """A continuous plant x' = A x + B V (+ Coulomb friction), integrated sample by sample.

    Build it with :meth:`from_assumed_modes` (the higher-fidelity plant) or
    :meth:`from_design` (the design model, for cross-checks).

    Parameters
    ----------
    A, B : ndarray
        Continuous dynamics, (n, n) and (n,) or (n, 1); B is the effect of 1 V.
    Cy : ndarray, (4, n)
        Maps the state to [alpha, theta, alpha_dot, theta_dot].
    beta : float
        Voltage-to-torque gain [N m / V], to turn a hub torque into B's units.
    coulomb_Nm, coulomb_smoothing, motor_inductance_H : float
        See :class:`HifiSpec`.
    R_m, K_emf : float
        Armature resistance [Ohm] and K_m K_g [V s / rad] (used only with inductance).
    L_link : float, optional
        Link length [m] (what the strain gauge's D = L alpha uses); Table 1 when omitted.
    gauge : ndarray, (n,), optional
        Row mapping the state to the angle the strain gauge reads [rad]
        (:func:`plant.assumed_modes.gauge_row`); default the true alpha, ``Cy[0]``.
    """

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        Cy: np.ndarray,
        *,
        beta: float,
        coulomb_Nm: float = 0.0,
        coulomb_smoothing: float = 0.01,
        motor_inductance_H: float = 0.0,
        R_m: float = 1.0,
        K_emf: float = 0.0,
        L_link: float | None = None,
        gauge: np.ndarray | None = None,
    ) -> None:
        A = np.asarray(A, dtype=float)
        B = np.asarray(B, dtype=float).reshape(-1)
        Cy = np.asarray(Cy, dtype=float)
        n = A.shape[0]
        if A.shape != (n, n) or B.shape != (n,) or Cy.shape != (4, n):
            raise ConfigError(
                f"plant matrices: expected A (n, n), B (n,), Cy (4, n), got {A.shape}, "
                f"{B.shape}, {Cy.shape}"
            )
        Cg = Cy[0].copy() if gauge is None else np.asarray(gauge, dtype=float).reshape(-1)
        if Cg.shape != (n,):
            raise ConfigError(f"gauge: expected a row of {n} numbers, got shape {Cg.shape}")
        self.coulomb_Nm = _coulomb(coulomb_Nm)
        self.coulomb_smoothing = real("coulomb_smoothing", coulomb_smoothing, lo=0, lo_open=True)
        self.motor_inductance_H = real("motor_inductance_H", motor_inductance_H, lo=0)
        beta = real("beta", beta, lo=0, lo_open=True)
        B_torque = B / beta  # effect of 1 N m at the hub
        if self.motor_inductance_H > 0.0:
            A, B, B_torque, Cy, Cg = _with_motor_current(
                A, B, B_torque, Cy, Cg, self.motor_inductance_H, R_m, K_emf
            )
        self.A, self.B, self.Cy, self.B_torque = A, B, Cy, B_torque
        self.Cg = Cg
        self._theta_dot_row = Cy[3]
        self._zoh_cache: OrderedDict[float, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._binary: list[tuple[np.ndarray, np.ndarray]] = []
        self._rho = float(np.max(np.abs(np.linalg.eigvals(A))))
        if self.coulomb_Nm > 0.0:
            # Rate of the smoothed friction, d(theta_ddot)/d(theta_dot) at theta_dot = 0.
            self._rho += (
                abs(float(self._theta_dot_row @ B_torque))
                * self.coulomb_Nm
                / self.coulomb_smoothing
            )
        self._check_step_budget()
        self.L_link = FlexibleLinkParams().L_link if L_link is None else float(L_link)
        self.x = np.zeros(A.shape[0])
        self.t = 0.0

    def _check_step_budget(self) -> None:
        """Refuse a plant with friction whose RK4 integration needs more than
        :data:`RK4_STEPS_PER_S_MAX` steps per simulated second (see :meth:`substeps`)."""
        if self.coulomb_Nm == 0.0:
            return  # linear: exact ZOH, no substeps
        steps = self._rho / 0.2
        if steps > RK4_STEPS_PER_S_MAX:
            raise ConfigError(
                f"coulomb_Nm: {self.coulomb_Nm:g} N m with coulomb_smoothing "
                f"{self.coulomb_smoothing:g} rad/s makes the simulated plant too stiff: its "
                f"fastest rate {self._rho:.3g} 1/s needs {steps:.3g} RK4 steps per simulated "
                f"second, more than the budget {RK4_STEPS_PER_S_MAX:.0e}; lower the friction "
                "or raise its smoothing"
            )

    # --- construction -------------------------------------------------------------------
    @classmethod
    def from_assumed_modes(
        cls,
        am: AssumedModesParams,
        *,
        coulomb_Nm: float = 0.0,
        coulomb_smoothing: float = 0.01,
        motor_inductance_H: float = 0.0,
        gauge_position: float | None = 0.0,
    ) -> HifiPlant:
        """The assumed-modes plant (2N + 2 states, + the current with inductance), its strain
        gauge at ``gauge_position`` x/L (``None``: reading the true tip deflection)."""
        from plant.assumed_modes import AssumedModesParams, gauge_row, linearise_assumed_modes

        if not isinstance(am, AssumedModesParams):
            raise ConfigError(f"am: expected AssumedModesParams, got {type(am).__name__}")
        A, B, Cy = linearise_assumed_modes(am)
        gauge = None if gauge_position is None else gauge_row(am, gauge_position)
        d = am.design
        return cls(
            A,
            B,
            Cy,
            beta=d.beta,
            coulomb_Nm=coulomb_Nm,
            coulomb_smoothing=coulomb_smoothing,
            motor_inductance_H=motor_inductance_H,
            R_m=d.R_m,
            K_emf=d.K_m * d.K_g,
            L_link=d.L_link,
            gauge=gauge,
        )

    @classmethod
    def from_spec(cls, design: FlexibleLinkParams, spec: HifiSpec) -> HifiPlant:
        """The assumed-modes plant of ``spec`` for the design parameters ``design``."""
        return cls.from_assumed_modes(
            spec.plant_params(design),
            coulomb_Nm=spec.coulomb_Nm,
            coulomb_smoothing=spec.coulomb_smoothing,
            motor_inductance_H=spec.motor_inductance_H,
            gauge_position=spec.gauge_position,
        )

    @classmethod
    def from_design(cls, params: FlexibleLinkParams, **kwargs: Any) -> HifiPlant:
        """The design model of eqs. (28)-(33) (4 states), for cross-checks."""
        from plant.design_model import linearise

        A, B = linearise(params)
        return cls(
            A,
            B,
            np.eye(4),
            beta=params.beta,
            R_m=params.R_m,
            K_emf=params.K_m * params.K_g,
            L_link=params.L_link,
            **kwargs,
        )

    # --- state ----------------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        """Length of the state vector."""
        return self.A.shape[0]

    @property
    def is_linear(self) -> bool:
        """True without Coulomb friction (then the exact ZOH discretisation is used)."""
        return self.coulomb_Nm == 0.0

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Back to rest at the origin (or to ``x0``) at t = 0."""
        self.x = np.zeros(self.n_states) if x0 is None else np.array(x0, dtype=float)
        self.t = 0.0

    def outputs(self, x: np.ndarray | None = None) -> np.ndarray:
        """True [alpha, theta, alpha_dot, theta_dot] of the current state (or of ``x``)."""
        return self.Cy @ (self.x if x is None else x)

    def gauge_alpha(self, x: np.ndarray | None = None) -> float:
        """The tip angle as the calibrated strain gauge reads it [rad] (before the sensor's
        own gain error, offset, noise and ADC)."""
        return float(self.Cg @ (self.x if x is None else x))

    def friction_torque(self, x: np.ndarray) -> float:
        """Coulomb torque at the hub, -F_c tanh(theta_dot / v_s) [N m]."""
        if self.coulomb_Nm == 0.0:
            return 0.0
        return -self.coulomb_Nm * math.tanh(float(self._theta_dot_row @ x) / self.coulomb_smoothing)

    def rhs(self, x: np.ndarray, V: float) -> np.ndarray:
        """x' for the voltage ``V`` [V] (the continuous model the integrators follow)."""
        return self.A @ x + self.B * V + self.B_torque * self.friction_torque(x)

    # --- integration ----------------------------------------------------------------------
    def zoh(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(Phi, Gamma) of the exact ZOH discretisation over ``dt`` (cached for a few dt)."""
        key = float(dt)
        hit = self._zoh_cache.get(key)
        if hit is not None:
            self._zoh_cache.move_to_end(key)
            return hit
        out = self._expm_zoh(key)
        self._zoh_cache[key] = out
        if len(self._zoh_cache) > 8:
            self._zoh_cache.popitem(last=False)
        return out

    def _expm_zoh(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        Phi, Gamma = zoh_stack(self.A[None], self.B[None], dt)
        return Phi[0], Gamma[0]

    def substeps(self, dt: float) -> int:
        """Number of RK4 substeps over ``dt``: h <= 0.2 / rho, rho the fastest rate, >= 2.

        rho = max |eig(A)| (and the friction's linearised rate F_c / v_s times the hub's
        inverse inertia), so h rho <= 0.2, well inside RK4's stability region (|h lambda| <
        2.8) and accurate to ~(h rho)^5 / 120 = 3e-6 per step on the fastest mode.
        """
        return max(2, math.ceil(dt * self._rho / 0.2))

    BINARY_QUANTUM_S = 1e-6
    """Time resolution of :meth:`advance` for durations not seen before [s]."""

    def prepare_binary(self, longest: float = 60.0) -> None:
        """Precompute (Phi, Gamma) for 2^j microseconds, j = 0.. (up to ``longest`` s).

        Afterwards :meth:`advance` handles any duration by composing at most ~26 of them,
        without calling ``expm`` (a 10 x 10 expm can take milliseconds on a loaded machine
        with a multi-threaded BLAS, which a real-time loop cannot afford).
        """
        levels = max(1, math.ceil(math.log2(longest / self.BINARY_QUANTUM_S)) + 1)
        if len(self._binary) >= levels:
            return
        self._binary = [self._expm_zoh(self.BINARY_QUANTUM_S * 2**j) for j in range(levels)]

    def _advance_binary(self, dt: float, V: float) -> None:
        n = round(dt / self.BINARY_QUANTUM_S)
        x = self.x
        j = 0
        while n:
            if j >= len(self._binary):
                self.prepare_binary(2.0 * self.BINARY_QUANTUM_S * 2**j)
            if n & 1:
                Phi, Gamma = self._binary[j]
                x = Phi @ x + Gamma * V
            n >>= 1
            j += 1
        self.x = x

    def advance(self, dt: float, V: float) -> None:
        """Integrate over ``dt`` [s] with the voltage ``V`` [V] held constant.

        Linear plant: exact ZOH, with (Phi, Gamma) of recent durations cached; once
        :meth:`prepare_binary` has run, a duration not in the cache is composed from binary
        steps (resolution :attr:`BINARY_QUANTUM_S`). With Coulomb friction: RK4 substeps.
        """
        if dt <= 0.0:
            return
        if self.is_linear:
            hit = self._zoh_cache.get(float(dt))
            if hit is None and self._binary:
                self._advance_binary(dt, V)
            else:
                Phi, Gamma = hit if hit is not None else self.zoh(dt)
                self.x = Phi @ self.x + Gamma * V
        else:
            n = self.substeps(dt)
            h = dt / n
            x = self.x
            f = self.rhs
            for _ in range(n):
                k1 = f(x, V)
                k2 = f(x + 0.5 * h * k1, V)
                k3 = f(x + 0.5 * h * k2, V)
                k4 = f(x + h * k3, V)
                x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            self.x = x
        self.t += dt


def zoh_stack(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, Gamma) of the exact ZOH over ``dt`` [s] of stacked plants, A (P, n, n), B (P, n):
    [Phi Gamma; 0 1] = expm([A B; 0 0] dt), one stacked ``expm`` (each slice on its own)."""
    import scipy.linalg

    P, n = B.shape
    M = np.zeros((P, n + 1, n + 1))
    M[:, :n, :n] = A * dt
    M[:, :n, n] = B * dt
    E = scipy.linalg.expm(M)
    return E[:, :n, :n].copy(), E[:, :n, n].copy()


class HifiPlantBatch:
    """P :class:`HifiPlant` stepped together over one sample period ``dt`` [s], the same
    arithmetic as :meth:`HifiPlant.advance` on each: grouped by state size and linearity (no
    padding, so a plant's numbers do not depend on the others), the linear plants by their
    exact ZOH (one stacked ``expm`` per group), those with Coulomb friction by each plant's
    own RK4 substeps (:meth:`HifiPlant.substeps`).
    """

    def __init__(self, plants: list[HifiPlant], dt: float) -> None:
        self.size = len(plants)
        keys = [(p.n_states, p.is_linear) for p in plants]
        self._groups = [
            _PlantGroup([plants[i] for i in idx], idx, dt)
            for idx in (np.flatnonzero([k == key for k in keys]) for key in dict.fromkeys(keys))
        ]

    def _gather(self, values: list[np.ndarray]) -> np.ndarray:
        if len(self._groups) == 1:
            return values[0]
        out = np.empty((self.size, *values[0].shape[1:]))
        for g, v in zip(self._groups, values, strict=True):
            out[g.idx] = v
        return out

    def outputs(self) -> np.ndarray:
        """(P, 5): each plant's true [alpha, theta, alpha_dot, theta_dot] (:meth:`HifiPlant.
        outputs`) and the calibrated gauge's angle (:meth:`HifiPlant.gauge_alpha`) [rad, rad/s]."""
        return self._gather([np.matmul(g.C, g.x[:, :, None])[:, :, 0] for g in self._groups])

    def advance(self, V: np.ndarray) -> None:
        """One sample period with the voltages ``V`` (P,) [V] held."""
        for g in self._groups:
            g.advance(V if len(self._groups) == 1 else V[g.idx])


class _PlantGroup:
    """Plants of one state size, all linear or all with friction, of a :class:`HifiPlantBatch`."""

    def __init__(self, plants: list[HifiPlant], idx: np.ndarray, dt: float) -> None:
        self.idx = idx
        self.C = np.array([np.vstack([p.Cy, p.Cg]) for p in plants])  # outputs and gauge
        self.x = np.zeros((len(plants), plants[0].n_states))
        self.linear = plants[0].is_linear
        if self.linear:
            self.Phi, self.Gamma = zoh_stack(
                np.array([p.A for p in plants]), np.array([p.B for p in plants]), dt
            )
            return
        self.A = np.array([p.A for p in plants])
        self.B = np.array([p.B for p in plants])
        self.B_torque = np.array([p.B_torque for p in plants])
        self.td_row = np.array([p._theta_dot_row for p in plants])[:, None, :]
        self.coulomb = np.array([p.coulomb_Nm for p in plants])
        self.smoothing = np.array([p.coulomb_smoothing for p in plants])
        self.steps = np.array([p.substeps(dt) for p in plants])
        self.h = (dt / self.steps)[:, None]

    def advance(self, V: np.ndarray) -> None:
        v = V[:, None]
        if self.linear:
            self.x = np.matmul(self.Phi, self.x[:, :, None])[:, :, 0] + self.Gamma * v
            return
        x, h, f = self.x, self.h, self._rhs
        for j in range(int(self.steps.max())):  # a plant that needs fewer is held after them
            k1 = f(x, v)
            k2 = f(x + 0.5 * h * k1, v)
            k3 = f(x + 0.5 * h * k2, v)
            k4 = f(x + h * k3, v)
            step = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            x = step if j < self.steps.min() else np.where((j < self.steps)[:, None], step, x)
        self.x = x

    def _rhs(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """:meth:`HifiPlant.rhs` of each plant, x (F, n), v (F, 1)."""
        rate = np.matmul(self.td_row, x[:, :, None])[:, 0, 0]
        tau = -self.coulomb * np.tanh(rate / self.smoothing)
        ax = np.matmul(self.A, x[:, :, None])[:, :, 0]
        return ax + self.B * v + self.B_torque * tau[:, None]
