"""The decision variables z of both tuners and the CL gains they stand for.

Mode ``epsilon,c0``: z = (ln eps, ln c0); a1, a2, a3 stay at the start gains. Mode ``all``:
a1 stays at its start value (the CL law is invariant under (a1, a2, a3, eps, c0) ->
(l a1, l a2, l a3, eps / l, l c0) for any l > 0: K does not change, see docs/tuning.md, so
fixing a1 removes a flat direction without losing any reachable law), in one of two
coordinates:

* ``log`` (the weighted objective's IPOPT NLP, :mod:`tuner.tuning.optimiser`):
  z = (ln s, ln d, ln kappa_theta, ln kappa_d) with s = a1 + a2 and d = a1 a3 - a2^2, so
  a2 = s - a1, a3 = (a2^2 + d) / a1, eps = kappa_theta s / d, c0 = kappa_d d / s: the
  inequalities (40) hold by construction, and the study's bounds are NLP rows
  (:meth:`GainMap.bound_rows`);
* ``plain`` (the spec tuner's SLSQP problem, :mod:`tuner.tuning.spec_tuning`):
  z = (a2, a3, ln eps, ln c0), the study's bounds as simple bounds and (40)
  (a1 + a2 > margin, a1 a3 - a2^2 > margin) as two scaled rows
  (:meth:`GainMap.positivity_rows`). SLSQP converges on these from the LQR-matched start,
  where the log coordinates stalled in its line search.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from tuner.control.cl_gains import CLGains

__all__ = ["COORDINATES", "GainMap"]

COORDINATES: tuple[str, ...] = ("log", "plain")
"""The coordinates of mode ``all`` (module docstring)."""

Bounds = dict[str, tuple[float, float]]


@dataclass(frozen=True)
class GainMap:
    """z <-> gains for one mode and one choice of coordinates (module docstring)."""

    mode: str
    start: CLGains
    coordinates: str = "log"

    @property
    def size(self) -> int:
        """Number of decision variables."""
        return 2 if self.mode == "epsilon,c0" else 4

    def gains_expr(self, z: ca.MX | ca.SX) -> ca.MX | ca.SX:
        """The gain vector (a1, a2, a3, eps, c0) as a CasADi expression of z."""
        a1 = self.start.a1
        if self.mode == "epsilon,c0":
            return ca.vertcat(a1, self.start.a2, self.start.a3, ca.exp(z[0]), ca.exp(z[1]))
        if self.coordinates == "plain":
            return ca.vertcat(a1, z[0], z[1], ca.exp(z[2]), ca.exp(z[3]))
        a2 = ca.exp(z[0]) - a1
        a3 = (a2**2 + ca.exp(z[1])) / a1
        return ca.vertcat(a1, a2, a3, ca.exp(z[2] + z[0] - z[1]), ca.exp(z[3] + z[1] - z[0]))

    def positivity_rows(self, z: ca.SX, margin: float) -> ca.SX:
        """Plain coordinates, mode ``all``: (40) as rows <= 0 scaled by a1 and a1^2; no rows
        otherwise ((40) holds by construction)."""
        if self.mode == "epsilon,c0" or self.coordinates != "plain":
            return ca.SX(0, 1)
        a1 = self.start.a1
        return ca.vertcat((margin - a1 - z[0]) / a1, (margin - (a1 * z[1] - z[0] ** 2)) / a1**2)

    def to_vector(self, z: np.ndarray) -> np.ndarray:
        """Numeric gains vector for z."""
        zz = ca.DM(np.asarray(z, dtype=float))
        return np.array(ca.evalf(self.gains_expr(zz))).ravel()

    def to_gains(self, z: np.ndarray) -> CLGains:
        """Validated gains for z (may raise :class:`GainsError` on round-off at the edge)."""
        return CLGains.from_vector(self.to_vector(z))

    def from_gains(self, g: CLGains) -> np.ndarray:
        """z for the gains ``g`` (a1 must be the start's in mode ``all``)."""
        logs = [math.log(g.epsilon), math.log(g.c0)]
        if self.mode == "epsilon,c0":
            return np.array(logs)
        if self.coordinates == "plain":
            return np.array([g.a2, g.a3, *logs])
        s = g.a1 + g.a2
        d = g.a1 * g.a3 - g.a2**2
        return np.log([s, d, g.epsilon * d / s, g.c0 * s / d])

    def box(self, bounds: Bounds, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """Simple bounds on z (log coordinates, mode ``all``: wide; the study's bounds are
        then :meth:`bound_rows`)."""
        lo_e, hi_e = (math.log(max(v, margin)) for v in bounds["epsilon"])
        lo_c, hi_c = (math.log(max(v, margin)) for v in bounds["c0"])
        if self.mode == "epsilon,c0":
            return np.array([lo_e, lo_c]), np.array([hi_e, hi_c])
        if self.coordinates == "plain":
            (lo2, hi2), (lo3, hi3) = bounds["a2"], bounds["a3"]
            return np.array([lo2, max(lo3, margin), lo_e, lo_c]), np.array([hi2, hi3, hi_e, hi_c])
        tiny = math.log(max(margin, 1e-9))
        return (
            np.array([tiny, tiny, -60.0, -60.0]),
            np.array([math.log(1e6), math.log(1e12), 60.0, 60.0]),
        )

    def bound_rows(
        self, gs: ca.MX, bounds: Bounds, margin: float
    ) -> tuple[ca.MX, np.ndarray, np.ndarray]:
        """Log coordinates, mode ``all``: the study's bounds on a2, a3, ln epsilon, ln c0 as
        rows of the gain vector ``gs`` (expression, lower, upper bounds)."""
        (lo2, hi2), (lo3, hi3) = bounds["a2"], bounds["a3"]
        (lo_e, hi_e), (lo_c, hi_c) = bounds["epsilon"], bounds["c0"]
        lo = [lo2, max(lo3, margin), math.log(max(lo_e, margin)), math.log(max(lo_c, margin))]
        return (
            ca.vertcat(gs[1], gs[2], ca.log(gs[3]), ca.log(gs[4])),
            np.array(lo),
            np.array([hi2, hi3, math.log(hi_e), math.log(hi_c)]),
        )

    def multistart_box(self, bounds: Bounds, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """Where quasi-random starts are drawn: two decades either side of the start in
        every coordinate of z, within the bounds."""
        lo, hi = self.box(bounds, margin)
        z0 = self.from_gains(self.start)
        spread = math.log(100.0)
        return np.maximum(lo, z0 - spread), np.minimum(hi, z0 + spread)
