"""The smooth spec quantities of the spec tuner (:mod:`tuner.tuning.spec_tuning`) and their
derivatives: the band, overshoot and deflection constraints of every record, from the forward
sensitivities of the sampled loop (:func:`tuner.sim.sampled_loop.sensitivity_function`)."""

from __future__ import annotations

import math

import numpy as np

from tuner.sim.sampled_loop import (
    ROW_ALPHA,
    ROW_READ,
    ROW_TIP,
    ROW_VOLTS,
    SENSITIVITY_ROWS,
    BufferedFunction,
    SampledPlants,
    sensitivity_function,
)
from tuner.tuning.specification import Specification

__all__ = ["SpecTerms"]

BAND_TAU_S = 0.004
"""Width of the smooth step that starts the band constraint at T [s] (4 samples at 1 kHz)."""
BAND_SHIFT = 4.0
"""The smooth step is sigmoid(4) = 0.982 at T: samples from T on count (almost) fully."""
RHO_BAND = 100.0
"""Sharpness of the smooth maximum of w e^2 (units of e^2: the band is 1)."""
RHO_OVERSHOOT = 20.0
"""Sharpness of the smooth maximum of the overshoot [1/%]."""
RHO_ALPHA = 100.0
"""Sharpness of the smooth maximum of (alpha / alpha_max)^2."""
LINEAR_MARGIN_V = 0.5
"""When the largest step commands at most v_max - this [V] everywhere, the smooth clamp
differs from the identity by < exp(-smoothness * 0.5) / smoothness (3e-13 V at the default
50/V): the loop is linear, and the smaller steps are exact scaled copies (not re-simulated)."""


def _ks(v: np.ndarray, rho: float) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise KS smooth maximum of v (R, n) and its gradient weights (softmax), (R, n)."""
    m = np.max(v, axis=1, keepdims=True)
    e = np.exp(rho * (v - m))
    s = np.sum(e, axis=1, keepdims=True)
    return m[:, 0] + np.log(s[:, 0]) / rho, e / s


def _weighted(w: np.ndarray, Y: np.ndarray, row: int) -> np.ndarray:
    """sum_k w[r, k] d Y[r, k, row] / dK: (R, 4), one batched product."""
    return np.matmul(w[:, None, :], Y[:, :, row + 1 : row + 5])[:, 0, :]


class SpecTerms:
    """The smooth spec quantities of every record and their derivatives in K and T.

    Records run scenario by scenario for each step of ``spec.steps_rad`` in turn (R = S x
    number of steps). One compiled sensitivity function serves every call (and, being cached
    per loop structure, every scenario set of the same loop).
    """

    def __init__(
        self,
        plants: SampledPlants,
        spec: Specification,
        *,
        v_max: float,
        smoothness: float,
        use_jit: bool,
    ) -> None:
        self.plants, self.spec, self.v_max = plants, spec, float(v_max)
        dt = plants.loop.dt
        self.n = round(spec.horizon_s / dt)
        self.t = np.arange(self.n + 1) * dt
        S = plants.size
        # jit_function already falls back to the uncompiled function without a compiler
        fn = sensitivity_function(plants, self.n, smoothness, use_jit=use_jit)
        self.function = BufferedFunction(fn, (S, self.n + 1, SENSITIVITY_ROWS), 3)
        self.steps = spec.steps_rad
        self.records = S * self.steps.size

    def _trajectories(self, K: np.ndarray) -> list[np.ndarray]:
        """Y (S, n+1, 20) for each step; scaled copies of the largest when it is linear."""
        big = float(self.steps[0])
        Y0 = self.function(K, big, self.v_max).copy()
        out = [Y0]
        linear = np.max(np.abs(Y0[:, :, ROW_VOLTS])) <= self.v_max - LINEAR_MARGIN_V
        for d in self.steps[1:]:
            if linear:
                out.append(Y0 * (float(d) / big))
            else:
                out.append(self.function(K, float(d), self.v_max).copy())
        return out

    def __call__(self, K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Values (4, R): [band KS (<= 1), overshoot KS [%], (alpha/alpha_max)^2 KS and the
        same for the alpha read], their K-derivatives (4, R, 4) and the band's T-derivative
        (R,) for the records' target times T (R,)."""
        spec = self.spec
        alpha_max = math.radians(spec.peak_alpha_deg_max)
        S = self.plants.size
        vals = np.empty((4, self.records))
        dK = np.empty((4, self.records, 4))
        dT = np.empty(self.records)
        for j, (d, Y) in enumerate(zip(self.steps, self._trajectories(K), strict=True)):
            r = slice(j * S, (j + 1) * S)
            d = float(d)
            scale = 1.0 / (spec.band * abs(d))
            tip = Y[:, :, ROW_TIP]
            e = (tip - d) * scale
            z = (self.t[None, :] - T[r, None]) / BAND_TAU_S + BAND_SHIFT
            w = 0.5 * (1.0 + np.tanh(0.5 * z))
            B, p = _ks(w * e**2, RHO_BAND)
            vals[0, r] = B
            dK[0, r] = _weighted(p * w * 2.0 * e * scale, Y, ROW_TIP)
            dT[r] = np.sum(p * e**2 * (-w * (1.0 - w) / BAND_TAU_S), axis=1)
            sign = math.copysign(1.0, d)
            over = 100.0 * (sign * tip - abs(d)) / abs(d)
            over_ks, po = _ks(over, RHO_OVERSHOOT)
            vals[1, r] = over_ks
            dK[1, r] = _weighted(po * (100.0 * sign / abs(d)), Y, ROW_TIP)
            for i, row in ((2, ROW_ALPHA), (3, ROW_READ)):
                a = Y[:, :, row] / alpha_max
                A, pa = _ks(a**2, RHO_ALPHA)
                vals[i, r] = A
                dK[i, r] = _weighted(pa * 2.0 * a / alpha_max, Y, row)
        return vals, dK, dT
