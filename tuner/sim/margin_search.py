"""Local search over the uncertainty box for the plant with the smallest stability margin.

The margins are those of :mod:`tuner.sim.margins` (the sampled loop broken at the plant
input). ``cltune margins`` (:func:`tuner.analysis.margin_study.margin_study`) and the tune's
margin check (:func:`tuner.tuning.margin_terms.margin_record`) search the box from their worst
samples with :func:`worst_case_search` and name the plants they find with
:func:`scenario_parameters` (docs/margins.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from plant.errors import ConfigError
from plant.uncertainty import LOOP_PARAM_NAMES, Scenario, UncertaintyBox
from tuner.sim.margins import (
    _chunked,
    _disk,
    _gain,
    _modal,
    _refined_min,
    delay_margin,
    frequency_grid,
)
from tuner.sim.sampled_loop import discretise, spectral_radius

__all__ = ["scenario_parameters", "unit_point", "worst_case_search"]


def unit_point(box: UncertaintyBox, scenario: Scenario) -> np.ndarray:
    """The point of the unit cube (:meth:`UncertaintyBox.scenarios_at_unit`) of ``scenario``
    (clipped to [0, 1]), shape (dimension,)."""
    u = []
    for iv in box.intervals:
        if iv.name in LOOP_PARAM_NAMES:
            v = getattr(scenario, iv.name)
        else:
            v = getattr(scenario.params, iv.name)
        u.append((v - iv.lo) / (iv.hi - iv.lo))
    return np.clip(np.array(u, dtype=float), 0.0, 1.0)


def _margins_of(K: np.ndarray, scenarios: list[Scenario], loop: Any, metric: str) -> np.ndarray:
    """One margin of each scenario (0 for an unstable loop), batched."""
    plants = discretise(scenarios, loop)
    if metric == "delay_s":
        return delay_margin(K, plants)
    model = _modal(K, plants)
    w = frequency_grid(plants)
    value, _ = _refined_min(model, w, _disk(_chunked(model, w)), _disk)
    return np.where(spectral_radius(K, plants) < 1, value, 0.0)


def worst_case_search(
    K: Any,
    box: UncertaintyBox,
    loop: Any,
    starts: list[Scenario],
    *,
    metric: str = "disk",
    iterations: int = 20,
) -> dict[str, Any]:
    """Local search over the box for the plant with the smallest margin ``metric``
    (``disk`` or ``delay_s``) from each scenario of ``starts`` (e.g. the 3
    worst samples): a compass search on the unit cube (from each point, the 2 d points
    one step along each axis, clipped to the box, all starts batched; move to the best,
    else halve the step; steps 1/4 down to 1/128), at most ``iterations`` rounds.

    The margin found is that of a plant in the box, so the worst case over the box is at
    most this value (a bound on the worst case from inside the box, as the lower bound
    on the worst-case gain of MATLAB's ``wcdiskmargin``).

    Returns
    -------
    dict
        ``metric``, ``value`` (the margin found), ``start_values``, ``unit`` (the plant's
        point of the unit cube), ``parameters`` (the box's quantities there, SI) and
        ``evaluations`` (margins computed).
    """
    if metric not in ("disk", "delay_s"):
        raise ConfigError(f"metric: expected 'disk' or 'delay_s', got {metric!r}")
    if not starts:
        raise ConfigError("starts: expected at least one scenario to search from")
    K = _gain(K)
    d = box.dimension
    U = np.array([unit_point(box, sc) for sc in starts])
    f = _margins_of(K, box.scenarios_at_unit(U), loop, metric)
    start_values = f.tolist()
    h = np.full(len(starts), 0.25)
    dirs = np.vstack([np.eye(d), -np.eye(d)])
    evals = len(starts)
    for _ in range(iterations):
        live = np.nonzero(h >= 1 / 128)[0]
        if not live.size:
            break
        cand = np.clip(U[live, None, :] + h[live, None, None] * dirs[None], 0.0, 1.0)
        fc = _margins_of(K, box.scenarios_at_unit(cand.reshape(-1, d)), loop, metric)
        fc = fc.reshape(live.size, 2 * d)
        evals += fc.size
        j = np.argmin(fc, axis=1)
        best = fc[np.arange(live.size), j]
        moved = best < f[live]
        U[live[moved]] = cand[moved, j[moved]]
        f[live[moved]] = best[moved]
        h[live[~moved]] /= 2
    i = int(np.argmin(f))
    worst = box.scenarios_at_unit(U[i])[0]
    return {
        "metric": metric,
        "value": float(f[i]),
        "start_values": start_values,
        "unit": U[i].tolist(),
        "parameters": scenario_parameters(box, worst),
        "evaluations": evals,
    }


def scenario_parameters(box: UncertaintyBox, scenario: Scenario) -> dict[str, float]:
    """The box's uncertain quantities at ``scenario`` (SI; tied ones under their own name)."""
    out = {}
    for iv in box.intervals:
        src = scenario if iv.name in LOOP_PARAM_NAMES else scenario.params
        out[iv.name] = float(getattr(src, iv.name))
    return out
