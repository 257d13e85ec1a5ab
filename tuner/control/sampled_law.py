"""The law as it runs at the loop rate: derivative filters, V = K . e, the clamp.

This is the one implementation of the sampled law. Per sample t_k, from the measured angles
theta_m (encoder) and alpha_m (strain gauge):

1. velocities by the second-order high-pass "derivative filter" of Quanser's controllers,
   H(s) = s wc^2 / (s^2 + 2 zeta wc s + wc^2), in its Tustin (bilinear) discretisation
   (:class:`DerivativeFilter`), one filter on each angle, put at rest on the first sample;
2. the error state e = [alpha_m, theta_m - theta_d, alpha_dot, theta_dot] and the command
   V_cmd = K . e;
3. the applied voltage clip(V_cmd, -v_max, v_max).

:class:`SampledController` does the three steps. The rig runner (:mod:`tuner.hardware.runner`)
steps it; the high-fidelity loop (:func:`tuner.sim.hifi_loop.simulate_high_fidelity_batch`)
does the same arithmetic on arrays over a batch of plants with :class:`DerivativeFilter`'s
matrices (tested against this class sample by sample), and the tuner's sampled loop model
(:mod:`tuner.sim.sampled_loop`) is built from the same filter matrices
(:meth:`DerivativeFilter.state_space`). numpy only.
"""

from __future__ import annotations

import math

import numpy as np

from plant.sensors import FILTER_CUTOFF_RAD_S, FILTER_DAMPING, check_below_nyquist
from plant.validation import real
from tuner.control.linear_law import gain_row

__all__ = [
    "ALPHA_MAX_RAD",
    "THETA_MAX_RAD",
    "DerivativeFilter",
    "SampledController",
    "sample_in_range",
]

ALPHA_MAX_RAD = math.pi / 2.0
"""The largest |alpha| a sample may read [rad] (90 deg: a link bent that far is not a
reading of this plant; the rig stops far below, at --alpha-limit-deg)."""
THETA_MAX_RAD = 200.0 * math.pi
"""The largest |theta| and |theta_d| a sample may hold [rad] (100 revolutions of the hub)."""


def sample_in_range(theta: float, alpha: float, theta_d: float) -> bool:
    """False for a sensor fault: a sample with theta, alpha or theta_d not finite or out of
    range (|alpha| > ALPHA_MAX_RAD, |theta| or |theta_d| > THETA_MAX_RAD) [rad]."""
    return (
        -THETA_MAX_RAD <= theta <= THETA_MAX_RAD
        and -ALPHA_MAX_RAD <= alpha <= ALPHA_MAX_RAD
        and -THETA_MAX_RAD <= theta_d <= THETA_MAX_RAD
    )


class DerivativeFilter:
    """Tustin discretisation of H(s) = s wc^2 / (s^2 + 2 zeta wc s + wc^2).

    With c = 2 / dt the bilinear map s = c (1 - z^-1) / (1 + z^-1) gives

        H(z) = wc^2 c (1 - z^-2) / [(c^2 + 2 zeta wc c + wc^2)
               + 2 (wc^2 - c^2) z^-1 + (c^2 - 2 zeta wc c + wc^2) z^-2],

    realised in transposed direct form II. H(1) = 0 exactly (no DC gain); for frequencies
    well below wc (and the Nyquist frequency) H(e^{j w dt}) ~ j w, a derivative.

    Parameters
    ----------
    dt : float
        Sample period [s], > 0.
    cutoff : float
        wc [rad/s], > 0 and below the Nyquist frequency pi / dt (default 2 pi 50).
    damping : float
        zeta [-], > 0 (default 0.9).

    Raises
    ------
    ConfigError
        A value out of range (the message names ``dt``, ``filter cutoff`` or
        ``filter damping``).
    """

    def __init__(
        self, dt: float, cutoff: float = FILTER_CUTOFF_RAD_S, damping: float = FILTER_DAMPING
    ) -> None:
        self.dt = real("dt", dt, lo=0, lo_open=True)
        self.cutoff = real("filter cutoff", cutoff, lo=0, lo_open=True)
        self.damping = real("filter damping", damping, lo=0, lo_open=True)
        check_below_nyquist(self.cutoff, self.dt)
        c = 2.0 / self.dt
        w, z = self.cutoff, self.damping
        a0 = c * c + 2.0 * z * w * c + w * w
        self.b = np.array([w * w * c, 0.0, -w * w * c]) / a0
        self.a = np.array([1.0, 2.0 * (w * w - c * c) / a0, (c * c - 2.0 * z * w * c + w * w) / a0])
        self.A, self.B, self.C, self.D = self.state_space()
        self._s = np.zeros(2)

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(A, B, C, D) of the transposed direct form II: s+ = A s + B u, y = C s + D u.

        With y = b0 u + s1, s1+ = b1 u - a1 y + s2, s2+ = b2 u - a2 y:
        A = [[-a1, 1], [-a2, 0]], B = [b1 - a1 b0, b2 - a2 b0], C = [1, 0], D = b0.
        :meth:`step` uses exactly these matrices, and so does every closed-loop model of the
        sampled law (one implementation of the filter).
        """
        b, a = self.b, self.a
        A = np.array([[-a[1], 1.0], [-a[2], 0.0]])
        B = np.array([b[1] - a[1] * b[0], b[2] - a[2] * b[0]])
        return A, B, np.array([1.0, 0.0]), float(b[0])

    def reset(self, u0: float = 0.0) -> None:
        """Put the filter at rest with a constant input ``u0`` (output 0)."""
        # Steady state s = A s + B u0: s = (I - A)^-1 B u0 (then y = C s + D u0 = 0, since
        # the filter has no DC gain).
        self._s = np.linalg.solve(np.eye(2) - self.A, self.B * float(u0))

    def step(self, u: float) -> float:
        """Feed one sample ``u``; return the velocity estimate [unit of u per second]."""
        u = float(u)
        s = self._s
        y = self.C @ s + self.D * u
        self._s = self.A @ s + self.B * u
        return float(y)

    def frequency_response(self, omega: np.ndarray) -> np.ndarray:
        """H(e^{j omega dt}) at angular frequencies ``omega`` [rad/s] (complex, [1/s])."""
        zi = np.exp(-1j * np.asarray(omega, dtype=float) * self.dt)
        return (self.b[0] + self.b[1] * zi + self.b[2] * zi**2) / (
            self.a[0] + self.a[1] * zi + self.a[2] * zi**2
        )


class SampledController:
    """The rig's digital law: derivative filters on the measured angles, V = clip(K . e).

    One object per run; per sample, :meth:`velocities` then :meth:`command` (or, for an
    open-loop voltage, :meth:`clamp`) are called with the sensor reading; :meth:`reset`
    makes the next sample the first again.

    :meth:`step` does both for a controller that cannot stop a run (:class:`tuner.controller.
    Controller` and the exports): a sample with theta, alpha or theta_d not finite or out of
    range (|alpha| <= :data:`ALPHA_MAX_RAD`, |theta|, |theta_d| <= :data:`THETA_MAX_RAD`)
    latches :attr:`fault`; from that sample on the command is 0 V and no sample reaches the
    filters (their state stays finite) until :meth:`reset`. (The rig runner checks its
    readings itself and stops the run, docs/hardware.md.)

    Parameters
    ----------
    K : array_like, (4,)
        Gain row on e = [alpha, theta - theta_d, alpha_dot, theta_dot] [V/rad, V s/rad].
    theta_d : float
        Set-point [rad].
    v_max : float
        Clamp [V], > 0.
    dt : float
        Sample period [s], > 0.
    cutoff : float
        Derivative-filter cut-off [rad/s], below the Nyquist frequency pi / dt.
    damping : float
        Derivative-filter damping ratio [-], > 0.

    Raises
    ------
    ConfigError
        K not 4 finite numbers, theta_d not finite, v_max not > 0, or a bad filter.
    """

    def __init__(
        self,
        K: np.ndarray,
        *,
        theta_d: float,
        v_max: float,
        dt: float,
        cutoff: float,
        damping: float,
    ) -> None:
        self.K = gain_row(K)
        self.theta_d = real("theta_d", theta_d)
        self.v_max = real("v_max", v_max, lo=0, lo_open=True)
        self.f_theta = DerivativeFilter(dt, cutoff, damping)
        self.f_alpha = DerivativeFilter(dt, cutoff, damping)
        self._started = False
        self.fault = False

    def reset(self) -> None:
        """Forget the past samples: the next :meth:`velocities` puts the filters at rest;
        clears :attr:`fault`."""
        self._started = False
        self.fault = False

    def step(self, theta: float, alpha: float, theta_d: float) -> tuple[float, float]:
        """One sample of the law with the sensor fault latch: (V_cmd, V_applied) [V].

        (0.0, 0.0) once :attr:`fault` is set (this sample or an earlier one since
        :meth:`reset`); a sample is a fault unless -ALPHA_MAX_RAD <= alpha <= ALPHA_MAX_RAD
        and -THETA_MAX_RAD <= theta, theta_d <= THETA_MAX_RAD (false for NaN and inf, the
        same comparisons as the exports).
        """
        theta, alpha, theta_d = float(theta), float(alpha), float(theta_d)
        if not sample_in_range(theta, alpha, theta_d):
            self.fault = True
        if self.fault:
            return 0.0, 0.0
        theta_dot, alpha_dot = self.velocities(theta, alpha)
        return self.command(theta, alpha, theta_dot, alpha_dot, theta_d=theta_d)

    def velocities(self, theta: float, alpha: float) -> tuple[float, float]:
        """(theta_dot, alpha_dot) estimates [rad/s] from the measured angles [rad]; the
        first call puts the filters at rest at those angles."""
        if not self._started:
            self.f_theta.reset(theta)
            self.f_alpha.reset(alpha)
            self._started = True
        return self.f_theta.step(theta), self.f_alpha.step(alpha)

    def clamp(self, v: float) -> float:
        """The voltage actually applied for a command ``v``: clip(v, -v_max, v_max) [V];
        0 V for a NaN command (the same comparisons as the exports)."""
        v = float(v)
        if v > self.v_max:
            return self.v_max
        if v < -self.v_max:
            return -self.v_max
        return v if v == v else 0.0  # NaN is not equal to itself

    def command(
        self,
        theta: float,
        alpha: float,
        theta_dot: float,
        alpha_dot: float,
        *,
        theta_d: float | None = None,
    ) -> tuple[float, float]:
        """(V_cmd, V_applied) [V] for the error state e = [alpha, theta - theta_d,
        alpha_dot, theta_dot]: V_cmd = K . e, V_applied = :meth:`clamp` (V_cmd).
        ``theta_d`` [rad] replaces the set-point for this sample (a moving reference)."""
        td = self.theta_d if theta_d is None else theta_d
        e = np.array([alpha, theta - td, alpha_dot, theta_dot])
        v = float(e @ self.K)
        return v, self.clamp(v)
