"""Stability margins as smooth constraints of the spec tuner, and their exact check.

The loop broken at the plant input is linear in the gain row: L(e^{jwT}) = K . h(w), where
h is the complex 4-vector of transfer functions from the plant's input voltage to minus the
law's measured error state (gauge, ZOH, derivative filters, loop delay;
:mod:`tuner.sim.margins`, closed loop 1 / (1 + L)). So, on a per-scenario frequency
grid (:func:`tuner.sim.margins.frequency_grid`: a log grid plus 49 points across each
lightly damped plant mode),

- the balanced disk margin 2 |1 + L| / |1 - L| >= a0 at every grid point is
  c(w) = (a0^2 |1 - L|^2 - 4 |1 + L|^2) / (a0^2 |1 - L|^2 + 4 |1 + L|^2) <= 0: smooth, in
  [-1, 1], with an analytic gradient in K; each scenario's constraint is the
  Kreisselmeier-Steinhauser smooth maximum of c over its grid (never below the maximum);
- the delay margin >= tau_min: the loop with an extra input delay tau_min (whole samples and
  a fraction, :func:`tuner.sim.margins.delayed_loop_matrices`, exact for the delayed
  ZOH input) must decay at >= ``DELAY_DECAY`` [1/s]; its closed-loop matrix is affine in K,
  and the smooth bound on its slowest rate and the gradient follow as in
  :func:`tuner.sim.sampled_loop.smooth_decay_rate`. Stability at tau_min alone does not
  prove stability at every delay below it; the exact check (:func:`margin_check`) decides.

:func:`margin_check` is the exact check: the disk and delay margins of
:func:`tuner.sim.margins.loop_margins` on every scenario of some sets, both alpha
readings, with the worst of each and where it is.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from plant.uncertainty import Scenario
from tuner.control.gains_format import disk_guarantee
from tuner.sim.margin_search import scenario_parameters, worst_case_search
from tuner.sim.margins import (
    closed_loop_radius,
    delay_margin,
    delayed_loop_matrices,
    frequency_grid,
    frequency_response,
    frozen,
    loop_margins,
    plants_memo,
)
from tuner.sim.sampled_loop import SampledPlants

__all__ = [
    "DELAY_DECAY",
    "MarginTerms",
    "margin_check",
    "margin_offenders",
    "margin_record",
    "margin_violations",
    "scenario_margins",
]

RHO_DISK = 100.0
"""Sharpness of the smooth maximum of c(w) over a scenario's grid (c is in [-1, 1])."""
DISK_GRID = 600
"""Points of the log part of the constraint's frequency grid (plus 49 per plant mode)."""
SCREEN_GRID = 100
"""Log points of the exchange's fast disk-margin reading (it only ranks the worst few)."""
DISK_SLACK = 0.01
"""The constraint asks for a disk margin (1 + this) times the limit: the grid cannot see
between its points, and the exact check must not fail by a rounding."""
DELAY_SLACK = 1.1
"""The constraint asks for stability at this factor times the delay limit (same reason)."""
DELAY_DECAY = 0.1
"""Decay rate [1/s] the loop with the extra delay must keep (strictly stable)."""
DELAY_SHARPNESS = 20.0
"""Sharpness [s] of the log-sum-exp bound on the delayed loop's slowest rate."""


class MarginTerms:
    """The margin constraints (module docstring) of the scenarios of some loops.

    Parameters
    ----------
    plants : list of SampledPlants
        One per alpha reading (the same scenarios or not).
    disk_min : float
        The disk-margin limit a0 (0: no disk constraint).
    delay_min_s : float
        The delay-margin limit [s] (0: no delay constraint).
    """

    def __init__(self, plants: list[SampledPlants], *, disk_min: float, delay_min_s: float):
        self.disk_min, self.delay_min_s = float(disk_min), float(delay_min_s)
        self._h: list[np.ndarray] = []
        self._M: list[tuple[np.ndarray, np.ndarray, float]] = []
        eye = np.eye(4)
        for pl in plants:
            if self.disk_min > 0:
                w = frequency_grid(pl, DISK_GRID)
                self._h.append(np.stack([frequency_response(e, pl, w) for e in eye], axis=-1))
            if self.delay_min_s > 0:
                tau = DELAY_SLACK * self.delay_min_s / pl.loop.dt
                M0 = delayed_loop_matrices(np.zeros(4), pl, tau)
                Mj = np.stack([delayed_loop_matrices(e, pl, tau) - M0 for e in eye], axis=1)
                self._M.append((M0, Mj, pl.loop.dt))

    @property
    def size(self) -> int:
        """Number of constraint rows."""
        return sum(h.shape[0] for h in self._h) + sum(M[0].shape[0] for M in self._M)

    def __call__(self, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows (<= 0: met) and their K-Jacobian (rows, 4)."""
        K = np.asarray(K, dtype=float).reshape(4)
        vals, jac = [], []
        a2 = (self.disk_min * (1 + DISK_SLACK)) ** 2
        for h in self._h:
            L = h @ K  # (S, n)
            m, p = 1.0 - L, 1.0 + L
            num = a2 * np.abs(m) ** 2 - 4.0 * np.abs(p) ** 2
            den = a2 * np.abs(m) ** 2 + 4.0 * np.abs(p) ** 2
            c = num / den
            # d|1 -+ L|^2 / dK = -+ 2 Re(conj(1 -+ L) h)
            dm = -2.0 * np.real(np.conj(m)[..., None] * h)
            dp = 2.0 * np.real(np.conj(p)[..., None] * h)
            dnum = a2 * dm - 4.0 * dp
            dden = a2 * dm + 4.0 * dp
            dc = (dnum * den[..., None] - num[..., None] * dden) / den[..., None] ** 2
            top = c.max(axis=1, keepdims=True)
            e = np.exp(RHO_DISK * (c - top))
            s = e.sum(axis=1, keepdims=True)
            vals.append(top[:, 0] + np.log(s[:, 0]) / RHO_DISK)
            jac.append(np.einsum("sn,snj->sj", e / s, dc))
        for M0, Mj, T in self._M:
            v, d = _smooth_growth(M0 + np.einsum("j,sjab->sab", K, Mj), Mj, T)
            vals.append(DELAY_DECAY + v)
            jac.append(d)
        if not vals:
            return np.zeros(0), np.zeros((0, 4))
        return np.concatenate(vals), np.vstack(jac)


def _smooth_growth(M: np.ndarray, Mj: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """Log-sum-exp upper bound on max ln|lambda| / T of each M (S, N, N) and its gradient
    in K through the affine parts Mj (S, 4, N, N) (first-order eigenvalue perturbation)."""
    lam, V = np.linalg.eig(M)
    W = np.linalg.inv(V)  # rows: left eigenvectors, w_i^H v_i = 1
    mag = np.maximum(np.abs(lam), 1e-300)
    r = np.log(mag) / T
    top = r.max(axis=1, keepdims=True)
    wts = np.exp(DELAY_SHARPNESS * (r - top))
    tot = wts.sum(axis=1, keepdims=True)
    s = (top + np.log(tot) / DELAY_SHARPNESS)[:, 0]
    wts /= tot
    # d lambda_i / dK_j = w_i^H Mj v_i ; d ln|lambda| = Re(d lambda / lambda)
    dlam = np.einsum("sia,sjab,sbi->sji", W, Mj.astype(complex), V)
    dr = np.real(dlam / np.where(np.abs(lam) > 1e-300, lam, 1.0)[:, None, :]) / T
    return s, np.einsum("sji,si->sj", dr, wts)


def margin_offenders(
    K: Any, plants: list[SampledPlants], *, disk_min: float, delay_min_s: float, per: int
) -> list[int]:
    """Scenarios (indices, the same in every loop of ``plants``) whose margins break the
    constraints of :class:`MarginTerms`, read fast: the disk margin on the constraint's grid,
    stability with the extra delay. The worst ``per`` of each margin and loop; what the
    scenario exchange adds."""
    picks: set[int] = set()
    for pl in plants:
        scores = []
        if disk_min > 0:
            L = frequency_response(K, pl, frequency_grid(pl, SCREEN_GRID))
            with np.errstate(divide="ignore", invalid="ignore"):
                d = np.nanmin(2.0 * np.abs(1.0 + L) / np.abs(1.0 - L), axis=1)
            scores.append(d / disk_min - 1.0)
        if delay_min_s > 0:
            M = delayed_loop_matrices(K, pl, DELAY_SLACK * delay_min_s / pl.loop.dt)
            rho = np.max(np.abs(np.linalg.eigvals(M)), axis=1)
            scores.append(math.exp(-DELAY_DECAY * pl.loop.dt) - rho)
        for c in scores:
            bad = np.flatnonzero(c < 0)
            picks |= {int(i) for i in bad[np.argsort(c[bad])][:per]}
    return sorted(picks)


# --------------------------------------------------------------------------- exact check
EXACT_WORST = 8
"""Scenarios per set and reading whose margins :func:`margin_check` computes exactly besides
those near or below a limit: the worst by the fast reading."""


def scenario_margins(
    K: Any, plants: SampledPlants, *, disk_min: float = 0.0, delay_min_s: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Disk margin and delay margin [s] of every scenario (0 for an unstable loop), exact
    where it decides whether the limits hold and for the worst.

    The fast reading first: the disk margin's minimum over the frequency grid (an upper
    bound on the exact one) and stability with every extra delay of a quarter sample up to
    the delay limit (the scan of :func:`tuner.sim.margins.delay_margin`). Exact values
    (:func:`tuner.sim.margins.loop_margins`, :func:`~tuner.sim.margins.delay_margin`)
    replace them for the :data:`EXACT_WORST` worst of each and, for the disk margin, for
    every scenario the grid puts less than 20 % above the limit (the grid may miss its
    minimum). The other scenarios keep the fast disk value (below the limit: it fails
    anyway; far above it: it passes) and a delay margin of ``inf`` (stable at every delay
    up to the limit: it passes) or, unstable at one of them, the delay at which stability
    was lost (a bound above the exact margin, which is then below the limit).
    With both limits 0 every scenario is exact. Kept with ``plants`` for the same K and limits
    (:func:`tuner.sim.margins.plants_memo`; read-only arrays).
    """
    K = np.asarray(K, dtype=float).ravel()
    memo = plants_memo(plants)
    key = ("scenario_margins", K.tobytes(), float(disk_min), float(delay_min_s))
    if key not in memo:
        memo[key] = frozen(
            *(
                np.asarray(a, dtype=float)
                for a in _scenario_margins(K, plants, disk_min, delay_min_s)
            )
        )
    return memo[key]


def _scenario_margins(
    K: np.ndarray, plants: SampledPlants, disk_min: float, delay_min_s: float
) -> tuple[np.ndarray, np.ndarray]:
    S, T = plants.size, plants.loop.dt
    rows = np.arange(S)
    if disk_min <= 0 and delay_min_s <= 0:
        m = loop_margins(K, plants, delay=False)
        return np.where(m.stable, m.disk, 0.0), delay_margin(K, plants)
    L = frequency_response(K, plants, frequency_grid(plants, DISK_GRID))
    with np.errstate(divide="ignore", invalid="ignore"):
        disk = np.nanmin(2.0 * np.abs(1.0 + L) / np.abs(1.0 - L), axis=1)
    disk = np.where(closed_loop_radius(K, plants) < 1, disk, 0.0)
    near = (disk >= disk_min) & (disk < 1.2 * disk_min)
    idx = np.union1d(np.argsort(disk)[:EXACT_WORST], rows[near])
    m = loop_margins(K, plants.subset(idx), delay=False)
    disk[idx] = np.where(m.stable, m.disk, 0.0)
    top = max(delay_min_s / T, 0.25)
    taus = np.unique(np.append(np.arange(0.25, top, 0.25), top))
    rho = np.zeros(S)
    delay = np.full(S, np.inf)
    for tau in taus:
        r = np.max(np.abs(np.linalg.eigvals(delayed_loop_matrices(K, plants, tau))), axis=1)
        delay = np.where(np.isinf(delay) & (r >= 1), tau * T, delay)
        rho = np.maximum(rho, r)
    idx = np.argsort(-rho)[:EXACT_WORST]
    delay[idx] = delay_margin(K, plants.subset(idx))
    return disk, delay


def margin_check(
    K: Any,
    plants: dict[str, dict[str, SampledPlants]],
    *,
    disk_min: float,
    delay_min_s: float,
) -> dict[str, Any]:
    """The margins of ``K`` on ``plants`` ({set: {reading: SampledPlants}}), by
    :func:`scenario_margins`.

    Returns
    -------
    dict
        ``worst``: {reading: {"disk": {...}, "delay_s": {...}}} with ``value``, ``set``,
        ``index`` and ``scenario`` (the plant, a :class:`Scenario`) of the worst; ``failing``:
        {set: sorted scenario indices that break a limit, either reading}; ``met``.
    """
    worst: dict[str, dict[str, dict[str, Any]]] = {}
    failing: dict[str, set[int]] = {}
    for set_name, by_reading in plants.items():
        for src, pl in by_reading.items():
            disk, delay = scenario_margins(K, pl, disk_min=disk_min, delay_min_s=delay_min_s)
            bad = (disk < disk_min) | (delay < delay_min_s)
            failing.setdefault(set_name, set()).update(np.flatnonzero(bad).tolist())
            for metric, v in (("disk", disk), ("delay_s", delay)):
                i = int(np.argmin(v))
                cur = worst.setdefault(src, {}).get(metric)
                if cur is None or v[i] < cur["value"]:
                    worst[src][metric] = {
                        "value": float(v[i]),
                        "set": set_name,
                        "index": i,
                        "scenario": pl.scenarios[i],
                    }
    return {
        "worst": worst,
        "failing": {k: sorted(v) for k, v in failing.items()},
        "met": not any(failing.values()),
    }


def margin_violations(
    worst: dict[str, dict[str, dict[str, Any]]], *, disk_min: float, delay_min_s: float, dt: float
) -> list[str]:
    """One line per margin below its limit: the binding margin, its value and where, the
    delay margin first (``worst`` as :func:`margin_check` gives it; values may also come
    from a worst-case search, ``set`` then names it)."""
    lines = []
    for metric, lim in (("delay_s", delay_min_s), ("disk", disk_min)):
        if lim <= 0:
            continue
        entries = [(src, w[metric]) for src, w in worst.items() if metric in w]
        if not entries:
            continue
        src, e = min(entries, key=lambda x: x[1]["value"])
        v = e["value"]
        if v >= lim:
            continue
        if metric == "delay_s":
            what = f"delay margin {v * 1e3:.3f} ms ({v / dt:.2f} samples) < {lim * 1e3:g} ms"
        else:
            what = f"disk margin {v:.3f} < {lim:g}"
        lines.append(f"{what} ({src} reading, {e['set']} #{e['index']}{_plant(e)})")
    return lines


def _plant(entry: dict[str, Any]) -> str:
    sc = entry.get("scenario")
    if not isinstance(sc, Scenario):
        return ""
    p = sc.params
    return (
        f": K_st {p.K_st:.4g}, L_link {p.L_link:.4g} m, modal damping {sc.modal_damping:.4g}, "
        f"gauge gain {sc.gauge_gain:.4g}"
    )


def finite_or_none(v: float) -> float | None:
    """A margin for JSON (inf: beyond the scan, None)."""
    return float(v) if math.isfinite(v) else None


SEARCH_FACTOR = 2.0
"""The search runs for a margin whose worst checked value is below this factor times its
limit (a local search does not halve a margin; the tip reading's are usually far above)."""
SEARCH_ROUNDS = 8
"""Rounds of the ship check's worst-case search (a compass search on the unit cube from the
worst plant of each margin and reading, :func:`tuner.sim.margin_search.worst_case_search`)."""


def margin_record(
    K: Any,
    cfg: Any,
    plants: dict[str, dict[str, SampledPlants]],
    *,
    search: bool = True,
) -> dict[str, Any]:
    """The margins block of a gains file's validation record: the worst disk and delay
    margins of ``K`` per reading over ``plants`` ({set: {reading: SampledPlants}}, e.g. the
    hold-out set and the box corners) and, with ``search``, the worst-case search of the box
    (:func:`tuner.sim.margin_search.worst_case_search`) from the worst plant of each
    margin and reading whose worst is within :data:`SEARCH_FACTOR` of its limit;
    ``verdict`` pass when every value meets the spec's limits, ``violations`` (one line per
    binding margin, :func:`margin_violations`) otherwise. JSON-ready (a delay margin beyond
    the scan is None)."""
    spec = cfg.specification
    lim = {"disk_min": spec.disk_margin_min, "delay_min_s": spec.delay_margin_s_min}
    check = margin_check(K, plants, **lim)
    worst = check["worst"]
    if search:
        for src, by_metric in worst.items():
            loop = cfg.loop.reading(src)
            for metric, entry in by_metric.items():
                limit = lim["disk_min"] if metric == "disk" else lim["delay_min_s"]
                if not entry["value"] < SEARCH_FACTOR * limit:
                    continue  # far above its limit (or beyond the delay scan): not searched
                found = worst_case_search(
                    K, cfg.box, loop, [entry["scenario"]], metric=metric, iterations=SEARCH_ROUNDS
                )
                if found["value"] < entry["value"]:
                    scenario = cfg.box.scenarios_at_unit(np.array(found["unit"]))[0]
                    by_metric[metric] = {
                        "value": found["value"],
                        "set": "worst-case search",
                        "index": 0,
                        "scenario": scenario,
                    }
    violations = margin_violations(worst, dt=cfg.loop.dt, **lim)
    out: dict[str, Any] = {
        "verdict": "fail" if violations else "pass",
        "disk_margin_min": spec.disk_margin_min,
        "delay_margin_s_min": spec.delay_margin_s_min,
        "sets": {name: next(iter(v.values())).size for name, v in plants.items()},
        "worst_case_search": bool(search),
        "worst": {},
        "violations": violations,
    }
    for src, by_metric in worst.items():
        out["worst"][src] = {}
        for metric, e in by_metric.items():
            v = e["value"]
            row: dict[str, Any] = {
                "value": finite_or_none(v),
                "where": f"{e['set']} #{e['index']}" if math.isfinite(v) else "-",
                "parameters": scenario_parameters(cfg.box, e["scenario"]),
            }
            if metric == "disk":
                db, deg = disk_guarantee(v)
                row["gain_db"] = finite_or_none(db)
                row["phase_deg"] = deg
            else:
                row["samples"] = finite_or_none(v / cfg.loop.dt)
            out["worst"][src]["disk" if metric == "disk" else "delay_s"] = row
    return out
