"""Sensitivity of the tuning surrogates to each uncertain plant parameter, by CasADi AD.

For fixed gains (the law K is designed on the nominal plant and does not change), the
surrogate terms of :mod:`tuner.tuning.objective` (ITAE, L^p norm and ISE of alpha, mean-square
voltage) are functions of the *plant* parameters p through the same RK4 closed loop the
optimiser uses (:func:`tuner.tuning.objective.scenario_terms_function`, symbolic in p). CasADi
differentiates that function exactly (algorithmic differentiation through the whole
``mapaccum``), giving for each uncertain parameter theta of the box (tied parameters move
together, e.g. K_t = K_m):

* d term / d log theta = sum over the tied names n of p_n d term / d p_n;
* the elasticity (d term / d log theta) / term: the % change of the term per % change of
  theta (what the bar chart shows, comparable across terms);
* the first-order change over the box: elasticity * ln(hi / lo), in % of the term.

The smooth clamp is used by default (the optimiser's view; the derivative is then defined
everywhere). The tests compare the AD values with central finite differences.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import casadi as ca
import numpy as np

from plant.parameters import PARAM_NAMES, FlexibleLinkParams
from plant.uncertainty import UncertaintyBox
from plant.validation import finite_array
from tuner.sim.closed_loop import SimulationSpec
from tuner.tuning.objective import TERM_NAMES, scenario_terms_function

__all__ = [
    "SensitivityResult",
    "sensitivities",
    "terms_and_jacobian_function",
]


@cache
def terms_and_jacobian_function(spec: SimulationSpec, peak_p: int = 8) -> ca.Function:
    """``dterms(K[4], p[11]) -> (terms[4], d terms / d p [4 x 11])`` by CasADi AD."""
    terms_fn = scenario_terms_function(spec, peak_p)
    K = ca.MX.sym("K", 4)
    p = ca.MX.sym("p", 11)
    t = terms_fn(K, p)[0]
    return ca.Function(
        "terms_jacobian", [K, p], [t, ca.jacobian(t, p)], ["K", "p"], ["terms", "dterms_dp"]
    )


@dataclass(frozen=True)
class SensitivityResult:
    """Sensitivities of the four surrogate terms at one plant, for one gain row.

    Attributes
    ----------
    parameters : list of str
        The box's uncertain parameters (tied ones named as ``K_t (= K_m)``).
    names : list of tuple of str
        The plant parameters each one moves.
    intervals : ndarray, (n, 2)
        Box bounds [lo, hi], SI.
    terms : ndarray, (4,)
        Term values at the plant, order of TERM_NAMES (units: rad s^2, rad, rad^2 s, V^2).
    d_dlogp : ndarray, (4, n)
        d term / d log theta (units of the term).
    elasticity : ndarray, (4, n)
        d log term / d log theta [-].
    box_change_pct : ndarray, (4, n)
        First-order change across the interval: 100 elasticity ln(hi / lo) [%].
    at : FlexibleLinkParams
    K : ndarray, (4,)
    spec : SimulationSpec
    """

    parameters: list[str]
    names: list[tuple[str, ...]]
    intervals: np.ndarray
    terms: np.ndarray
    d_dlogp: np.ndarray
    elasticity: np.ndarray
    box_change_pct: np.ndarray
    at: FlexibleLinkParams
    K: np.ndarray
    spec: SimulationSpec

    @property
    def term_names(self) -> tuple[str, ...]:
        """The terms of the rows of ``terms``, ``d_dlogp``, ... (:data:`TERM_NAMES`)."""
        return TERM_NAMES

    def document(self) -> dict:
        """JSON-ready dict."""
        return {
            "method": "CasADi algorithmic differentiation of tuner.tuning.objective's "
            "scenario_terms_function with respect to the plant parameters; K fixed",
            "clamp": self.spec.clamp,
            "at_parameters": self.at.to_dict(),
            "K": self.K.tolist(),
            "terms": dict(zip(TERM_NAMES, self.terms.tolist(), strict=True)),
            "parameters": [
                {
                    "name": name,
                    "moves": list(moves),
                    "interval": self.intervals[j].tolist(),
                    "d_term_d_log_p": dict(
                        zip(TERM_NAMES, self.d_dlogp[:, j].tolist(), strict=True)
                    ),
                    "elasticity": dict(
                        zip(TERM_NAMES, self.elasticity[:, j].tolist(), strict=True)
                    ),
                    "box_change_pct": dict(
                        zip(TERM_NAMES, self.box_change_pct[:, j].tolist(), strict=True)
                    ),
                }
                for j, (name, moves) in enumerate(zip(self.parameters, self.names, strict=True))
            ],
        }

    def markdown(self) -> str:
        """Table of elasticities (rows: parameters, columns: terms)."""
        head = "| parameter | " + " | ".join(f"{t} elasticity" for t in TERM_NAMES) + " |"
        lines = [head, "|" + "---|" * (len(TERM_NAMES) + 1)]
        for j, name in enumerate(self.parameters):
            cells = " | ".join(f"{self.elasticity[i, j]:+.3f}" for i in range(len(TERM_NAMES)))
            lines.append(f"| {name} | {cells} |")
        return "\n".join(lines)


def sensitivities(
    K: np.ndarray,
    box: UncertaintyBox,
    spec: SimulationSpec,
    *,
    peak_p: int = 8,
    at: FlexibleLinkParams | None = None,
) -> SensitivityResult:
    """Sensitivities of the surrogate terms to each uncertain parameter of ``box``.

    Parameters
    ----------
    K : ndarray, (4,)
        Gain row (fixed; the controller keeps its nominal design).
    box : UncertaintyBox
        Which parameters are uncertain (and their tied partners and ranges).
    spec : SimulationSpec
        The experiment; use the smooth clamp (``TuneConfig.smooth_spec``) for the
        optimiser's surrogates.
    peak_p : int
        Exponent of the L^p norm of alpha.
    at : FlexibleLinkParams
        Plant at which to differentiate (default ``box.nominal``).
    """
    K = finite_array("K", np.ravel(K), shape=(4,))
    at = at or box.nominal
    p = at.to_vector()
    t, J = terms_and_jacobian_function(spec, peak_p)(K, p)
    t = np.array(t).ravel()
    J = np.array(J)
    # design-model sensitivities: the loop quantities (modal damping, gauge gain) of the
    # box do not enter the design model
    design = [iv for iv in box.intervals if iv.name in PARAM_NAMES]
    names = [(iv.name, *iv.tied) for iv in design]
    cols = [[PARAM_NAMES.index(n) for n in group] for group in names]
    d = np.column_stack([J[:, c] @ p[c] for c in cols])
    with np.errstate(divide="ignore", invalid="ignore"):
        el = np.where(np.abs(t)[:, None] > 0, d / t[:, None], 0.0)
    intervals = np.array([[iv.lo, iv.hi] for iv in design])
    change = 100.0 * el * np.log(intervals[:, 1] / intervals[:, 0])[None, :]
    labels = [iv.name + (f" (= {', '.join(iv.tied)})" if iv.tied else "") for iv in design]
    return SensitivityResult(
        parameters=labels,
        names=names,
        intervals=intervals,
        terms=t,
        d_dlogp=d,
        elasticity=el,
        box_change_pct=change,
        at=at,
        K=K,
        spec=spec,
    )
