"""The tuned law for your own real-time loop: numpy only, no CasADi, cvxpy or matplotlib.

:class:`Controller` reads a gains file (version 1 or 2) and runs the sampled law the rig
runner and every simulation of cltune run (:class:`tuner.control.sampled_law.SampledController`,
the one implementation): per sample, the derivative filters on the measured angles, the error
state e = [alpha, theta - theta_d, alpha_dot, theta_dot], V = K . e and the clamp::

    from tuner.controller import Controller

    ctl = Controller.from_file("runs/tune-.../gains.json")
    ctl.reset()
    while running:                       # every ctl.period seconds (1 ms at 1 kHz)
        theta = ctl.theta_from_counts(encoder_counts)
        alpha = ctl.alpha_from_gauge_volts(gauge_volts)
        write_motor_volts(ctl.step(theta, alpha, theta_d))
    write_motor_volts(0.0)

The file is checked by :func:`tuner.control.gains_format.read_format` (everything the law
uses, with no plant model; K must be the CL law of the file's gains, recomputed in closed
form by :func:`tuner.control.cl_closed_form.cl_gain_row`): a file without a passed validation
bound to the loop it states (``validation.bound``, docs/design.md section 5) is refused unless
``require_validation=False``. A sample with theta, alpha or theta_d not finite or out of range
gives 0 V and latches :attr:`Controller.fault` until :meth:`Controller.reset`
(docs/handoff.md).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from tuner.control.gains_format import GainsFormat, read_file, read_format
from tuner.control.sampled_law import SampledController

__all__ = ["Controller"]


class Controller:
    """The sampled CL law of a gains file, one sample at a time.

    Parameters
    ----------
    fmt : GainsFormat
        A checked gains file (:func:`tuner.control.gains_format.read_format`); use
        :meth:`from_file`.

    Attributes
    ----------
    K : ndarray, (4,)
        Gain row on e = [alpha, theta - theta_d, alpha_dot, theta_dot] [V/rad, V s/rad].
    v_max : float
        Clamp [V].
    period : float
        Sample period Ts [s]; call :meth:`step` once per period.
    rate_hz : float
        1 / period [Hz].
    v_cmd : float
        The last commanded voltage K . e, before the clamp [V] (0 before the first step).
    """

    def __init__(self, fmt: GainsFormat) -> None:
        self.format = fmt
        self.K = fmt.K.copy()
        self.v_max = fmt.voltage_limit_V
        self.rate_hz = fmt.rate_hz
        self.period = fmt.period
        self._law = SampledController(
            self.K,
            theta_d=0.0,
            v_max=self.v_max,
            dt=self.period,
            cutoff=fmt.filter_cutoff,
            damping=fmt.filter_damping,
        )
        self.v_cmd = 0.0

    @classmethod
    def from_file(
        cls, path: str | os.PathLike[str], *, require_validation: bool = True
    ) -> Controller:
        """The controller of the gains file at ``path``.

        Raises
        ------
        GainsFileError
            The file is not a gains file this version reads, a field is missing or out of
            range, or (with ``require_validation``) it records no passed validation on the
            loop that runs. The message names the file and the field.
        """
        where = str(Path(path))
        return cls(read_format(read_file(path), where=where, require_validation=require_validation))

    @property
    def fault(self) -> bool:
        """A sensor fault is latched: a sample since :meth:`reset` had theta, alpha or
        theta_d not finite or out of range (:meth:`step`); every command is 0 V until
        :meth:`reset`."""
        return self._law.fault

    def reset(self) -> None:
        """Start a new run: the next :meth:`step` puts the derivative filters at rest at its
        angles (velocity estimates 0); clears :attr:`fault`."""
        self._law.reset()
        self.v_cmd = 0.0

    def step(self, theta: float, alpha: float, theta_d: float) -> float:
        """One sample: the voltage to apply until the next one [V].

        Parameters
        ----------
        theta : float
            Hub angle [rad], zeroed at the start of the run (:meth:`theta_from_counts`).
        alpha : float
            Tip deflection as the gauge reads it [rad] (:meth:`alpha_from_gauge_volts`).
        theta_d : float
            Set-point [rad].

        Returns
        -------
        float
            clip(K . e, -v_max, v_max) [V]; :attr:`v_cmd` holds K . e. 0.0 (and v_cmd 0.0)
            from a sample with theta, alpha or theta_d not finite, |alpha| above
            :data:`~tuner.control.sampled_law.ALPHA_MAX_RAD` (90 deg) or |theta|, |theta_d|
            above :data:`~tuner.control.sampled_law.THETA_MAX_RAD` (100 revolutions) on:
            :attr:`fault` latches, the filters never see the sample, and only :meth:`reset`
            clears it (docs/handoff.md).
        """
        self.v_cmd, v = self._law.step(theta, alpha, theta_d)
        return v

    def theta_from_counts(self, counts: int) -> float:
        """Hub angle of an encoder reading [rad]: counts * 2 pi / counts_per_rev."""
        return float(counts) * (2.0 * math.pi / self.format.counts_per_rev)

    def alpha_from_gauge_volts(self, volts: float) -> float:
        """Tip deflection of a gauge reading [rad]: 0.0254 V / (V_per_inch L_link)."""
        return float(volts) * self.format.gauge_rad_per_V

    def run(self, theta: np.ndarray, alpha: np.ndarray, theta_d: float | np.ndarray) -> np.ndarray:
        """:meth:`reset`, then :meth:`step` over sequences of samples; the applied voltages
        [V] (for checks against other implementations of the law)."""
        theta = np.asarray(theta, dtype=float)
        alpha = np.asarray(alpha, dtype=float)
        td = np.broadcast_to(np.asarray(theta_d, dtype=float), theta.shape)
        self.reset()
        return np.array([self.step(*sample) for sample in zip(theta, alpha, td, strict=True)])
