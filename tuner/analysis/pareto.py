"""Pareto fronts between tip deflection and settling time, and (epsilon, c0) heat maps.

The sweep is an epsilon-constraint method on the robust NLP of :mod:`tuner.tuning.optimiser`
(one compiled NLP per mode, through the ``secondary`` hook of
:class:`~tuner.tuning.optimiser.TuneProblem`), the weighted objective on the design model
(:func:`run_pareto` tunes there whatever the study's ``loop.model``; the front is then checked
on the loop that runs, :func:`front_stability`):

* f1 = robust aggregate (the config's mean / worst / cvar) of the settling surrogate
  (normalised ITAE of the tip error, ``[pareto.primary]``);
* f2 = the same aggregate of the deflection surrogate (normalised L^p norm and ISE of
  alpha, ``[pareto.secondary]``; an ``effort`` weight adds the voltage);
* two anchors: min f1 (epsilon = inf) and min f2 (a small weight on f1 breaks ties);
* in between, min f1 s.t. f2 <= epsilon_k for epsilon_k spaced geometrically from the
  first anchor's f2 down to the second's. Each solve starts from the previous solution
  (warm start) unless ``warm = false``.

Every point is then re-evaluated on the exact metrics (exact clamp, the record's grid,
worst over the tuning scenarios, :func:`tuner.sim.metrics.step_metrics`). Points that do not
settle on every scenario, or that another point of the same mode beats on both worst
settling time and worst peak |alpha|, are dropped from the front (and listed as rejected).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import atomic_write_json
from plant.errors import ConfigError
from plant.parameters import FlexibleLinkParams
from plant.validation import is_real, is_whole, probability, whole
from tuner.analysis import defaults
from tuner.control.cl_gains import PAPER_GAINS, CLGains
from tuner.control.cl_law import cl_gain_function
from tuner.control.gains_file import load_gains_file
from tuner.plots.common import save_figure
from tuner.plots.pareto import plot_front, plot_heatmaps
from tuner.progress import counting
from tuner.sim.closed_loop import DESIGN_MODEL_LABEL
from tuner.sim.metrics import METRIC_NAMES
from tuner.sim.parallel import Executor, SerialExecutor, evaluate_metrics
from tuner.sim.sampled_loop import discretise_sets, stability_check
from tuner.tuning.config import MODES, TuneConfig
from tuner.tuning.hifi_check import HIFI_MODES
from tuner.tuning.objective import ObjectiveWeights
from tuner.tuning.optimiser import TuneProblem, build_problem, tune

__all__ = [
    "PAPER_POINTS",
    "GridResult",
    "ParetoConfig",
    "ParetoPoint",
    "SweepResult",
    "build_sweep_problem",
    "exact_worst",
    "front_stability",
    "grid_heatmaps",
    "non_dominated",
    "run_pareto",
    "sweep",
]

Progress = Callable[[str], None]

PAPER_POINTS: tuple[tuple[float, float], ...] = (
    (10.0, 0.2),
    (15.0, 0.2),
    (20.0, 0.2),
    (30.0, 0.2),
    (40.0, 0.2),
    (50.0, 0.2),
    (20.0, 0.15),
    (20.0, 0.17),
    (20.0, 0.25),
)
"""The paper's hand-tuned (epsilon, c0) of Figs. 2-10 (a = 108, -100, 101)."""
PAPER_LAWS: dict[str, CLGains] = {
    "paper ε=20": PAPER_GAINS.replace(epsilon=20.0),
    "paper ε=30": PAPER_GAINS,
}
"""The paper's gains every front is compared with (exact metrics on the same scenarios)."""


@dataclass(frozen=True, kw_only=True)
class ParetoConfig:
    """Settings of a Pareto study.

    Attributes
    ----------
    points : int
        Points per front, anchors included (>= 2).
    modes : tuple of str
        ``epsilon,c0`` and/or ``all``.
    primary : ObjectiveWeights
        Settling surrogate f1 (default ITAE only).
    secondary : ObjectiveWeights
        Deflection surrogate f2 (default the tune objective's alpha terms, 0.5 + 0.5).
    anchor_weight : float
        Weight of f1 when minimising f2 for the second anchor (> 0, small).
    warm : bool
        Start each point from the previous one's solution.
    grid : int
        Heat-map cells per axis (0: no heat maps).
    grid_epsilon, grid_c0 : tuple of float
        Heat-map ranges (log axes), > 0.
    grid_scenarios : int
        Tuning scenarios used for the heat maps (the first ones; 0 = all).
    optimum : str
        ``tune`` (mark the epsilon,c0 optimum of the config's objective on the heat maps),
        ``none``, or the path of a gains file to mark.
    max_iter : int
        IPOPT iterations per solve (>= 1).
    """

    points: int = defaults.PARETO_POINTS
    modes: tuple[str, ...] = ("epsilon,c0", "all")
    primary: ObjectiveWeights = field(
        default_factory=lambda: ObjectiveWeights(itae=1.0, alpha_peak=0.0, alpha_ise=0.0)
    )
    secondary: ObjectiveWeights = field(
        default_factory=lambda: ObjectiveWeights(itae=0.0, alpha_peak=0.5, alpha_ise=0.5)
    )
    anchor_weight: float = 1e-3
    warm: bool = True
    grid: int = defaults.PARETO_GRID
    grid_epsilon: tuple[float, float] = (0.01, 100.0)
    grid_c0: tuple[float, float] = (0.01, 100.0)
    grid_scenarios: int = 16
    optimum: str = "tune"
    max_iter: int = 150

    def __post_init__(self) -> None:
        object.__setattr__(self, "points", whole("pareto.points", self.points, lo=2))
        if not self.modes or any(m not in MODES for m in self.modes):
            raise ConfigError(
                f"pareto.modes: expected one or more of {', '.join(MODES)}, got {self.modes!r}"
            )
        object.__setattr__(self, "modes", tuple(dict.fromkeys(self.modes)))
        weight = probability("pareto.anchor_weight", self.anchor_weight)
        object.__setattr__(self, "anchor_weight", weight)
        if not (is_whole(self.grid) and (self.grid == 0 or self.grid >= 2)):
            raise ConfigError(f"pareto.grid: expected 0 or a whole number >= 2, got {self.grid!r}")
        for name in ("grid_epsilon", "grid_c0"):
            object.__setattr__(self, name, _log_range(f"pareto.{name}", getattr(self, name)))
        scen = whole("pareto.grid_scenarios", self.grid_scenarios, lo=0)
        object.__setattr__(self, "grid_scenarios", scen)
        object.__setattr__(self, "max_iter", whole("pareto.max_iter", self.max_iter, lo=1))
        if self.primary.peak_p != self.secondary.peak_p:
            raise ConfigError("pareto: primary and secondary must use the same peak_p")


def _log_range(field: str, value: Any) -> tuple[float, float]:
    """``[min, max]`` with 0 < min < max < inf (a heat-map axis, log spaced)."""
    if not (
        isinstance(value, Sequence)
        and len(value) == 2
        and all(is_real(v) for v in value)
        and 0 < value[0] < value[1] < math.inf
    ):
        raise ConfigError(f"{field}: expected [min, max] with 0 < min < max, got {value!r}")
    return float(value[0]), float(value[1])


# --------------------------------------------------------------------------- sweep
@dataclass(frozen=True)
class ParetoPoint:
    """One solve of the sweep.

    Attributes
    ----------
    mode : str
    index : int
        Position in the sweep (0 = settling anchor, last = deflection anchor).
    epsilon : float
        Bound on f2 (inf for the anchors).
    gains : CLGains or None
    K : ndarray or None, (4,)
    f1, f2 : float
        Settling and deflection surrogates (robust aggregates) at the result.
    status : str
        IPOPT status.
    feasible : bool
    iterations : int
    time_s : float
    exact : dict
        Worst-over-scenario exact metrics (filled by :func:`exact_worst`).
    stability : dict
        A front point's stability (filled by :func:`front_stability`): ``loop_check`` (the
        loop that runs), ``hifi_loop_check`` (the same with the high-fidelity modes), both
        records of :func:`tuner.sim.sampled_loop.stability_check`, and ``stable`` (both pass).
    """

    mode: str
    index: int
    epsilon: float
    gains: CLGains | None
    K: np.ndarray | None
    f1: float
    f2: float
    status: str
    feasible: bool
    iterations: int
    time_s: float
    exact: dict[str, float] = field(default_factory=dict)
    stability: dict[str, Any] = field(default_factory=dict)

    def document(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {
            **self.stability,
            "mode": self.mode,
            "index": self.index,
            "epsilon": self.epsilon,
            "gains": self.gains.to_dict() if self.gains else None,
            "K": None if self.K is None else self.K.tolist(),
            "objectives": {"settling_surrogate_f1": self.f1, "deflection_surrogate_f2": self.f2},
            "exact_worst": self.exact,
            "status": self.status,
            "feasible": self.feasible,
            "iterations": self.iterations,
            "time_s": self.time_s,
        }


@dataclass(frozen=True)
class SweepResult:
    """The epsilon-constraint sweep of one mode."""

    mode: str
    points: list[ParetoPoint]
    epsilons: list[float]
    warm: bool
    solve_time_s: float
    build_time_s: float
    iterations: int


def _point(
    problem: TuneProblem,
    mode: str,
    index: int,
    z0: np.ndarray,
    epsilon: float,
    weights: tuple[float, float],
) -> tuple[ParetoPoint, np.ndarray | None]:
    r = problem.solve_from(z0, index, epsilon=epsilon, weights=weights)
    if r.gains is None:
        return (
            ParetoPoint(
                mode,
                index,
                epsilon,
                None,
                None,
                math.inf,
                math.inf,
                r.status,
                False,
                r.iterations,
                r.time_s,
            ),
            None,
        )
    z = problem.map.from_gains(r.gains)
    f1 = problem.aggregate_value(problem.objectives(z))
    f2 = problem.aggregate_value(problem.secondary_objectives(z))
    K = np.array(problem.K_fn(z)).ravel()
    return (
        ParetoPoint(
            mode, index, epsilon, r.gains, K, f1, f2, r.status, r.feasible, r.iterations, r.time_s
        ),
        z if r.feasible else None,
    )


def on_design_model(cfg: TuneConfig) -> TuneConfig:
    """The study on the weighted objective's one model, the design model (the sweep's
    surrogates and exact metrics are the design model's)."""
    return dataclasses.replace(cfg, objective="weighted", loop_model="design")


def build_sweep_problem(
    cfg: TuneConfig,
    scenarios: list[FlexibleLinkParams],
    pcfg: ParetoConfig,
    mode: str,
    progress: Progress = lambda _: None,
) -> TuneProblem:
    """The NLP of one mode with f1 = ``pcfg.primary`` and the f2 <= epsilon hook."""
    cfg1 = dataclasses.replace(cfg, weights=pcfg.primary, max_iter=pcfg.max_iter)
    return build_problem(cfg1, scenarios, mode=mode, secondary=pcfg.secondary, progress=progress)


def sweep(
    cfg: TuneConfig,
    scenarios: list[FlexibleLinkParams],
    pcfg: ParetoConfig,
    mode: str,
    *,
    problem: TuneProblem | None = None,
    warm: bool | None = None,
    epsilons: Sequence[float] | None = None,
    progress: Progress = lambda _: None,
) -> SweepResult:
    """The epsilon-constraint front of one mode (see the module docstring).

    Parameters
    ----------
    problem : TuneProblem, optional
        A prebuilt :func:`build_sweep_problem` (reuse across warm / cold runs).
    warm : bool, optional
        Default ``pcfg.warm``. Cold: every solve starts from the config's start gains.
    epsilons : sequence of float, optional
        The interior bounds to use instead of spacing them between the anchors (for
        comparing warm and cold sweeps on the same points).
    """
    warm = pcfg.warm if warm is None else warm
    t_build = time.perf_counter()
    if problem is None:
        progress(f"pareto [{mode}]: building the NLP over {len(scenarios)} scenarios")
        problem = build_sweep_problem(cfg, scenarios, pcfg, mode, progress)
    build_time = time.perf_counter() - t_build if problem is not None else 0.0
    z_start = problem.map.from_gains(cfg.start)
    t0 = time.perf_counter()
    a, z_a = _point(problem, mode, 0, z_start, math.inf, (1.0, 0.0))
    progress(f"pareto [{mode}]: settling anchor f1={a.f1:.4g}, f2={a.f2:.4g} ({a.status})")
    b, _ = _point(
        problem,
        mode,
        pcfg.points - 1,
        z_a if (warm and z_a is not None) else z_start,
        math.inf,
        (pcfg.anchor_weight, 1.0),
    )
    progress(f"pareto [{mode}]: deflection anchor f1={b.f1:.4g}, f2={b.f2:.4g} ({b.status})")
    if epsilons is not None:
        eps = [float(e) for e in epsilons]
    elif a.feasible and b.feasible and a.f2 > b.f2 > 0:
        eps = np.geomspace(a.f2, b.f2, pcfg.points)[1:-1].tolist()
    else:
        eps = []
        progress(f"pareto [{mode}]: anchors unusable; no interior points")
    interior = _interior(problem, mode, pcfg.points, eps, b, z_start, warm, progress)
    points = [a, *sorted(interior, key=lambda p: p.index), b]
    return SweepResult(
        mode=mode,
        points=points,
        epsilons=eps,
        warm=warm,
        solve_time_s=time.perf_counter() - t0,
        build_time_s=build_time,
        iterations=sum(p.iterations for p in points),
    )


def _interior(
    problem: TuneProblem,
    mode: str,
    n_points: int,
    eps: Sequence[float],
    b: ParetoPoint,
    z_start: np.ndarray,
    warm: bool,
    progress: Progress,
) -> list[ParetoPoint]:
    """The interior points, solved from the tightest bound to the loosest.

    The sweep walks from the deflection anchor ``b`` towards the settling one (loosening the
    bound), so every warm start (the previous solution) is feasible for the next bound; a
    result worse than the previous one (a poorer local optimum) is not accepted while
    another start is left.
    """
    z_b = problem.map.from_gains(b.gains) if (b.feasible and b.gains is not None) else None
    history: list[tuple[float, np.ndarray]] = [(math.log(b.f2), z_b)] if z_b is not None else []
    interior: list[ParetoPoint] = []
    prev_f1 = b.f1
    with counting(progress, len(eps), f"pareto [{mode}] points") as advance:
        for k, e in sorted(enumerate(eps, 1), key=lambda ke: ke[1]):
            starts = _starts(history, e, z_start, warm)
            f1_prev = prev_f1 if (warm and history) else math.inf
            p, z = _best_of(problem, mode, k, e, starts, f1_prev)
            interior.append(p)
            if z is not None:
                history.append((math.log(max(p.f2, 1e-300)), z))
                prev_f1 = p.f1
            progress(
                f"  [{mode}] point {k + 1}/{n_points}: f2 <= {e:.4g}: f1={p.f1:.4g}, "
                f"f2={p.f2:.4g} ({p.status}, {p.iterations} it, {p.time_s:.1f} s)"
            )
            advance()
    return interior


def _starts(
    history: Sequence[tuple[float, np.ndarray]], e: float, z_start: np.ndarray, warm: bool
) -> list[np.ndarray]:
    """Starts for the bound ``e``: warm, a secant predictor along the front (in log f2) from
    the last two solutions, then the last solution itself, then the start gains; cold, the
    start gains only."""
    starts: list[np.ndarray] = []
    if warm and len(history) >= 2:
        (l0, z0), (l1, z1) = history[-2], history[-1]
        if l1 != l0:
            starts.append(z1 + (z1 - z0) * (math.log(e) - l1) / (l1 - l0))
    if warm and history:
        starts.append(history[-1][1])
    starts.append(z_start)
    return starts


def _best_of(
    problem: TuneProblem,
    mode: str,
    index: int,
    e: float,
    starts: Sequence[np.ndarray],
    f1_prev: float,
) -> tuple[ParetoPoint, np.ndarray | None]:
    """min f1 s.t. f2 <= ``e`` from each start in turn until a feasible result is no worse
    than ``f1_prev``; the best feasible result (else the last), with the iterations and time
    of every start, and its z (None when none was feasible)."""
    iters, secs = 0, 0.0
    best: tuple[ParetoPoint, np.ndarray] | None = None
    last: ParetoPoint | None = None
    for z0 in starts:
        p, z = _point(problem, mode, index, z0, e, (1.0, 0.0))
        iters, secs, last = iters + p.iterations, secs + p.time_s, p
        if z is not None and (best is None or p.f1 < best[0].f1):
            best = (p, z)
        if best is not None and best[0].f1 <= f1_prev * (1 + 1e-6):
            break
    chosen = best[0] if best is not None else last
    z_best = best[1] if best is not None else None
    return dataclasses.replace(chosen, iterations=iters, time_s=secs), z_best


# --------------------------------------------------------------------------- exact
def exact_worst(
    Ks: Sequence[np.ndarray],
    scenarios: list[FlexibleLinkParams],
    cfg: TuneConfig,
    *,
    executor: Executor | None = None,
    progress: Progress | None = None,
) -> list[dict[str, float]]:
    """Worst (and for settling also mean) exact metrics over ``scenarios`` per gain row."""
    if not Ks:
        return []
    P = np.array([p.to_vector() for p in scenarios])
    S = P.shape[0]
    K = np.vstack([np.tile(np.asarray(k, dtype=float), (S, 1)) for k in Ks])
    M = evaluate_metrics(
        K, np.tile(P, (len(Ks), 1)), cfg.spec, executor=executor, progress=progress
    ).reshape(len(Ks), S, len(METRIC_NAMES))
    out = []
    for block in M:
        d = {f"worst_{n}": float(np.max(block[:, j])) for j, n in enumerate(METRIC_NAMES)}
        ts = block[:, METRIC_NAMES.index("settling_time_s")]
        d["settled_fraction"] = float(np.mean(np.isfinite(ts)))
        d["mean_settling_time_s"] = float(np.mean(ts)) if np.all(np.isfinite(ts)) else math.inf
        out.append(d)
    return out


def non_dominated(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points (both coordinates minimised) no other point dominates.

    q dominates p when q <= p in both coordinates and q < p in at least one. Non-finite
    points are never on the front. Returned in increasing first coordinate.
    """
    idx = []
    for i, (x, y) in enumerate(points):
        if not (math.isfinite(x) and math.isfinite(y)):
            continue
        dominated = any(
            (qx <= x and qy <= y and (qx < x or qy < y))
            for j, (qx, qy) in enumerate(points)
            if j != i and math.isfinite(qx) and math.isfinite(qy)
        )
        duplicate = any(
            (qx, qy) == (x, y) for j, (qx, qy) in enumerate(points) if j < i
        )  # keep the first of exact ties
        if not dominated and not duplicate:
            idx.append(i)
    return sorted(idx, key=lambda i: (points[i][0], points[i][1]))


# --------------------------------------------------------------------------- grid
@dataclass(frozen=True)
class GridResult:
    """Exact worst-case metrics over an (epsilon, c0) grid at fixed a1..a3."""

    epsilon: np.ndarray
    c0: np.ndarray
    base: CLGains
    metrics: dict[str, np.ndarray]  # name -> (n_c0, n_eps)
    scenarios: int
    time_s: float


def grid_heatmaps(
    cfg: TuneConfig,
    scenarios: list[FlexibleLinkParams],
    pcfg: ParetoConfig,
    *,
    base: CLGains = PAPER_GAINS,
    executor: Executor | None = None,
    progress: Progress = lambda _: None,
) -> GridResult:
    """Worst-over-scenario exact metrics on a log grid of (epsilon, c0), a1..a3 of ``base``."""
    eps = np.geomspace(*pcfg.grid_epsilon, pcfg.grid)
    c0 = np.geomspace(*pcfg.grid_c0, pcfg.grid)
    scen = scenarios[: pcfg.grid_scenarios] if pcfg.grid_scenarios else scenarios
    E, C = np.meshgrid(eps, c0)  # rows: c0, columns: epsilon
    G = np.column_stack(
        [
            np.full(E.size, base.a1),
            np.full(E.size, base.a2),
            np.full(E.size, base.a3),
            E.ravel(),
            C.ravel(),
        ]
    )
    Kfun = cl_gain_function(cfg.friction).map(E.size)
    K = np.array(Kfun(G.T, np.tile(cfg.nominal.to_vector()[:, None], (1, E.size)))).reshape(
        E.size, 4
    )
    progress(
        f"pareto: heat maps, {pcfg.grid}x{pcfg.grid} gains x {len(scen)} scenarios = "
        f"{E.size * len(scen)} simulations"
    )
    t0 = time.perf_counter()
    rows = exact_worst(list(K), scen, cfg, executor=executor)
    keys = ("worst_settling_time_s", "worst_peak_tip_deflection_deg", "worst_peak_command_V")
    metrics = {k: np.array([r[k] for r in rows]).reshape(E.shape) for k in keys}
    return GridResult(
        epsilon=eps,
        c0=c0,
        base=base,
        metrics=metrics,
        scenarios=len(scen),
        time_s=time.perf_counter() - t0,
    )


# --------------------------------------------------------------------------- driver
def run_pareto(
    cfg: TuneConfig,
    pcfg: ParetoConfig,
    out: Path,
    *,
    executor: Executor | None = None,
    progress: Progress = lambda _: None,
    optimum_gains: CLGains | None = None,
) -> dict[str, Any]:
    """Sweep every mode, re-evaluate exactly, filter, write ``pareto.json``, ``pareto.png``
    and (``pcfg.grid`` > 0) ``heatmaps.png`` / ``heatmaps.json``; returns the document."""
    t0 = time.perf_counter()
    cfg = on_design_model(cfg)
    executor = executor or SerialExecutor()
    scenarios = cfg.box.sample(
        cfg.scenarios, seed=cfg.seed, method=cfg.sampler, corners=cfg.corners
    )
    sweeps = {m: sweep(cfg, scenarios, pcfg, m, progress=progress) for m in pcfg.modes}
    points, paper = _exact_points(sweeps, scenarios, cfg, executor, progress)
    front, rejected = _fronts(points, sweeps, pcfg.modes)
    front = front_stability(cfg, front)
    doc: dict[str, Any] = {
        "points": [p.document() for mode in pcfg.modes for p in front[mode]],
        "rejected": rejected,
        "paper": {
            name: {"gains": g.to_dict(), "exact_worst": paper[name]}
            for name, g in PAPER_LAWS.items()
        },
        "settings": _settings(cfg, pcfg, len(scenarios)),
        "timing": {
            mode: {
                "solve_time_s": sw.solve_time_s,
                "build_time_s": sw.build_time_s,
                "iterations": sw.iterations,
            }
            for mode, sw in sweeps.items()
        },
        "executor": executor.describe(),
    }
    out.mkdir(parents=True, exist_ok=True)
    fig = plot_front(
        sweeps, front, paper, spec=cfg.spec, aggregate=cfg.aggregate, n_scenarios=len(scenarios)
    )
    save_figure(fig, out / "pareto.png")
    if pcfg.grid:
        doc["heatmaps"] = _write_heatmaps(
            cfg, scenarios, pcfg, sweeps, out, executor, progress, optimum_gains
        )
    doc["time_s"] = time.perf_counter() - t0
    atomic_write_json(out / "pareto.json", doc)
    return doc


def _exact_points(
    sweeps: Mapping[str, SweepResult],
    scenarios: list[FlexibleLinkParams],
    cfg: TuneConfig,
    executor: Executor,
    progress: Progress,
) -> tuple[list[ParetoPoint], dict[str, dict[str, float]]]:
    """The feasible points of every sweep with their exact worst-case metrics, and the
    exact worst-case metrics of :data:`PAPER_LAWS` (by name), in one batch."""
    feasible = [p for sw in sweeps.values() for p in sw.points if p.feasible and p.K is not None]
    gain_fn = cl_gain_function(cfg.friction)
    paper_K = [
        np.array(gain_fn(g.to_vector(), cfg.nominal.to_vector())).ravel()
        for g in PAPER_LAWS.values()
    ]
    progress(f"pareto: exact metrics of {len(feasible)} points + the paper's gains")
    rows = exact_worst([p.K for p in feasible] + paper_K, scenarios, cfg, executor=executor)
    points = [dataclasses.replace(p, exact=r) for p, r in zip(feasible, rows, strict=False)]
    paper = {name: rows[len(feasible) + i] for i, name in enumerate(PAPER_LAWS)}
    return points, paper


def _fronts(
    points: Sequence[ParetoPoint], sweeps: Mapping[str, SweepResult], modes: Sequence[str]
) -> tuple[dict[str, list[ParetoPoint]], list[dict[str, Any]]]:
    """Each mode's non-dominated points (exact worst settling time and peak |alpha|), and
    the rejected ones with the reason: not settled, dominated, or the solver failed."""
    front: dict[str, list[ParetoPoint]] = {}
    rejected: list[dict[str, Any]] = []
    for mode in modes:
        pts = [p for p in points if p.mode == mode]
        coords = [
            (p.exact["worst_settling_time_s"], p.exact["worst_peak_tip_deflection_deg"])
            for p in pts
        ]
        keep = non_dominated(coords)
        front[mode] = [pts[i] for i in keep]
        for i, p in enumerate(pts):
            if i not in keep:
                reason = (
                    "does not settle on every scenario"
                    if not math.isfinite(coords[i][0])
                    else "dominated on exact worst settling time and peak |alpha|"
                )
                rejected.append({**p.document(), "reason": reason})
    for sw in sweeps.values():
        for p in sw.points:
            if not p.feasible:
                rejected.append({**p.document(), "reason": f"solver: {p.status}"})
    return front, rejected


def front_stability(
    cfg: TuneConfig, front: Mapping[str, Sequence[ParetoPoint]]
) -> dict[str, list[ParetoPoint]]:
    """The ``front`` points with their :attr:`ParetoPoint.stability`: the loop that runs
    (``cfg.loop``) and the same loop with :data:`~tuner.tuning.hifi_check.HIFI_MODES` link
    modes, for every hold-out scenario and box corner, both alpha readings (exact
    eigenvalues; the sets discretised once, and not at all for an empty front)."""
    if not any(front.values()):
        return {mode: list(pts) for mode, pts in front.items()}
    sets = cfg.scenario_sets()
    gate_sets = {"holdout": sets["holdout"], "corners": sets["corners"]}
    loops = {
        "loop_check": cfg.loop,
        "hifi_loop_check": dataclasses.replace(cfg.loop, n_modes=max(HIFI_MODES, cfg.loop.n_modes)),
    }
    gates = {key: discretise_sets(loop, gate_sets) for key, loop in loops.items()}
    out: dict[str, list[ParetoPoint]] = {}
    for mode, pts in front.items():
        out[mode] = []
        for p in pts:
            checks = {k: stability_check(p.K, loops[k], gates[k]) for k in loops}
            stability = {k: c.record() for k, c in checks.items()}
            stability["stable"] = all(c.passed for c in checks.values())
            out[mode].append(dataclasses.replace(p, stability=stability))
    return out


def _settings(cfg: TuneConfig, pcfg: ParetoConfig, n_scenarios: int) -> dict[str, Any]:
    """The ``settings`` of ``pareto.json``: the sweep and the experiment."""
    return {
        "model": DESIGN_MODEL_LABEL,
        "aggregate": cfg.aggregate,
        "modes": list(pcfg.modes),
        "points_per_front": pcfg.points,
        "scenarios": n_scenarios,
        "seed": cfg.seed,
        "primary_f1": pcfg.primary.to_dict(),
        "secondary_f2": pcfg.secondary.to_dict(),
        "warm_start": pcfg.warm,
        "experiment": {
            "step_deg": math.degrees(cfg.spec.theta_d),
            "duration_s": cfg.spec.duration,
            "dt_s": cfg.spec.dt,
            "voltage_limit_V": cfg.spec.v_max,
        },
    }


def _write_heatmaps(
    cfg: TuneConfig,
    scenarios: list[FlexibleLinkParams],
    pcfg: ParetoConfig,
    sweeps: Mapping[str, SweepResult],
    out: Path,
    executor: Executor,
    progress: Progress,
    optimum_gains: CLGains | None,
) -> dict[str, Any]:
    """``heatmaps.png`` and ``heatmaps.json`` over the (epsilon, c0) grid; returns the
    ``heatmaps`` entry of ``pareto.json``."""
    grid = grid_heatmaps(cfg, scenarios, pcfg, executor=executor, progress=progress)
    opt = _heatmap_optimum(cfg, scenarios, pcfg, optimum_gains, progress)
    eps_c0 = sweeps.get("epsilon,c0")
    fig = plot_heatmaps(
        grid,
        spec=cfg.spec,
        paper_points=PAPER_POINTS,
        optimum=opt,
        front=[p for p in eps_c0.points if p.feasible] if eps_c0 is not None else [],
    )
    save_figure(fig, out / "heatmaps.png")
    atomic_write_json(
        out / "heatmaps.json",
        {
            "epsilon": grid.epsilon.tolist(),
            "c0": grid.c0.tolist(),
            "a": [grid.base.a1, grid.base.a2, grid.base.a3],
            "scenarios": grid.scenarios,
            "rows": "c0",
            "columns": "epsilon",
            **{k: v.tolist() for k, v in grid.metrics.items()},
            "optimum": None if opt is None else {"epsilon": opt[0], "c0": opt[1]},
            "time_s": grid.time_s,
        },
    )
    return {"file": "heatmaps.png", "optimum": opt, "time_s": grid.time_s}


def _heatmap_optimum(
    cfg: TuneConfig,
    scenarios: list[FlexibleLinkParams],
    pcfg: ParetoConfig,
    gains: CLGains | None,
    progress: Progress,
) -> tuple[float, float] | None:
    """The (epsilon, c0) to mark on the heat maps: of ``gains``, else of the epsilon,c0 tune
    (``pcfg.optimum = "tune"``) or of the gains file ``pcfg.optimum``; None for
    ``"none"`` or for gains whose a1..a3 are not the paper's (not on the maps)."""
    if gains is None and pcfg.optimum == "tune":
        progress("pareto: tuning (epsilon,c0) with the config's objective for the heat maps")
        gains = tune(cfg, scenarios, mode="epsilon,c0", progress=progress).gains
    elif gains is None and pcfg.optimum != "none":
        gains = load_gains_file(pcfg.optimum, require_validation=False).gains
    if gains is not None and (gains.a1, gains.a2, gains.a3) == (
        PAPER_GAINS.a1,
        PAPER_GAINS.a2,
        PAPER_GAINS.a3,
    ):
        return gains.epsilon, gains.c0
    return None
