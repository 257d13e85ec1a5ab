"""The search of the spec tuner (:mod:`tuner.tuning.spec_tuning` is its problem): the solves
from the starts and the scenario exchange of :func:`tune_to_spec`, and the diagnosis of a
spec no gains meet.

The tuning scenarios cover the box only as well as 32 samples can; :func:`tune_to_spec`
therefore exchanges scenarios: it checks the result on a pool of fresh box samples (never
the hold-out set), adds the worst offenders to the tuning set and re-solves from the last
result, until the pool meets the spec or a few rounds have passed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from plant.uncertainty import Scenario
from tuner.progress import counting
from tuner.sim.sampled_loop import ALPHA_SOURCES, SampledPlants
from tuner.tuning.margin_terms import margin_check, margin_offenders, margin_violations
from tuner.tuning.shipping import CORNERS_PER_ROUND, slow_corners
from tuner.tuning.spec_tuning import SpecProblem, SpecSolve, shared_plants
from tuner.tuning.specification import Specification, spec_rows, spec_summary

__all__ = ["EXCHANGE_ROUNDS", "SpecTuneResult", "tune_to_spec"]

Progress = Callable[[str], None]

EXCHANGE_ROUNDS = 4
"""Most re-solves of the scenario exchange of :func:`tune_to_spec`."""
EXCHANGE_PER_CRITERION = 2
"""Pool scenarios added per criterion (settling, overshoot, each deflection) and round."""
MARGIN_WORDS = ("disk margin", "delay margin")
"""How the lines of :func:`tuner.tuning.margin_terms.margin_violations` begin."""
SETTLING_SLACK_S = 0.002
"""A pool record counts as slower than the tuning set's worst only beyond this [s]."""


# --------------------------------------------------------------------------- the driver
@dataclass
class SpecTuneResult:
    """What :func:`tune_to_spec` found for one family of K."""

    friction: str
    structure: str
    best: SpecSolve | None
    problem: SpecProblem
    solves: list[SpecSolve] = field(default_factory=list)
    exchange: list[str] = field(default_factory=list)
    pool: dict[str, Any] | None = None
    diagnosis: list[str] = field(default_factory=list)
    time_s: float = 0.0
    closest: dict[str, Any] | None = None
    """Without a stable start (``best`` None): the exact summary (:meth:`SpecProblem.exact`)
    of the start whose loop is nearest to stable, for the report's limit table."""

    @property
    def evidence(self) -> dict[str, Any] | None:
        """The exact summary the report's limit table reads: the best result's, else the
        closest start's (None: no start at all)."""
        return self.best.exact if self.best is not None else self.closest

    @property
    def met(self) -> bool:
        """The spec holds (exact) on the final tuning set and on the exchange pool."""
        return (
            self.best is not None
            and self.best.met
            and (self.pool is None or bool(self.pool["met"]))
        )


def _better(a: SpecSolve, b: SpecSolve | None) -> bool:
    """a beats b: meeting the spec first, then shorter worst settling, then less violation."""
    if b is None:
        return True
    if a.met != b.met:
        return a.met
    if a.met:
        return a.worst_settling_s < b.worst_settling_s
    return a.max_violation < b.max_violation


def _pool_offenders(rows: np.ndarray, S: int, spec: Specification, target: float) -> list[int]:
    """Pool scenarios (indices) to add: the worst few per criterion that breaks the spec or
    settles slower than ``target`` (the tuning set's worst)."""
    n_steps = rows.shape[0] // S
    per = rows.reshape(n_steps, S, -1).max(axis=0)  # worst over the step sizes
    crit = [
        per[:, 0] - max(target, 0.0) - SETTLING_SLACK_S,
        per[:, 1] - spec.overshoot_pct_max,
        per[:, 2] - spec.peak_alpha_deg_max,
        per[:, 3] - spec.peak_alpha_deg_max,
    ]
    if math.isfinite(spec.settling_s_max):
        crit.append(per[:, 0] - spec.settling_s_max)
    picks: set[int] = set()
    for c in crit:
        c = np.where(np.isnan(c), np.inf, c)
        order = np.argsort(-c, kind="stable")
        picks |= {int(i) for i in order[:EXCHANGE_PER_CRITERION] if c[i] > 0}
    return sorted(picks)


def _excess(summary: dict[str, Any], cfg: Any) -> float:
    """How far an exact summary is from the spec: the largest ratio of overshoot or peak
    deflection (either reading) to its limit, plus 1 if not settled (<= 1: met)."""
    spec, w = cfg.specification, summary["worst"]
    ratio = max(
        w["overshoot_pct"] / max(spec.overshoot_pct_max, 1e-3),
        max(w["peak_tip_deflection_deg"], w["peak_alpha_read_deg"]) / spec.peak_alpha_deg_max,
    )
    return float(ratio + (0.0 if math.isfinite(w["settling_time_s"]) else 1.0))


def _pool_record(cfg: Any, settling_s: float) -> float:
    """Length of the pool's records [s]: the optimiser's horizon, or longer when the tuning
    set's worst settling time plus the hold (and 0.5 s) needs it; at most the experiment."""
    spec = cfg.specification
    need = settling_s + spec.settle_hold_s + 0.5 if math.isfinite(settling_s) else math.inf
    return min(cfg.spec.duration, max(spec.horizon_s, need))


def _diagnose(problem: SpecProblem, z: np.ndarray, progress: Progress) -> list[str]:
    """Why no gains meet the spec: for each limit, the best value reachable with the other
    limits enforced (a relaxed solve from z, checked with the exact metrics), and what the
    exact check of that result still breaks. A limit that cannot be met that way is
    marked BINDING."""
    spec, tol = problem.spec, 1e-3
    lim = {
        "overshoot": spec.overshoot_pct_max,
        "peak_alpha": spec.peak_alpha_deg_max,
        "settling": spec.settling_s_max,
    }
    units = {"overshoot": "%", "peak_alpha": "deg", "settling": "s"}
    names = {
        "overshoot": "overshoot",
        "peak_alpha": "peak deflection (gauge and true)",
        "settling": "settling time",
    }
    record_end = spec.horizon_s - spec.settle_hold_s

    def values(sol: SpecSolve) -> dict[str, float]:
        w = sol.exact["worst"]
        return {
            "overshoot": w["overshoot_pct"],
            "peak_alpha": max(w["peak_tip_deflection_deg"], w["peak_alpha_read_deg"]),
            "settling": w["settling_time_s"],
        }

    items = ["peak_alpha", "overshoot"] + (["settling"] if math.isfinite(lim["settling"]) else [])
    lines = []
    for item in items:
        if item == "settling":
            sol = problem.solve(z, settling_cap=False)
        else:
            sol = problem.solve(z, objective=item)
        v = values(sol)
        others = [k for k in items if k != item]
        held = " and ".join(f"{k.replace('_', ' ')} <= {lim[k]:g} {units[k]}" for k in others)
        line = f"{names[item]} {v[item]:.3g} {units[item]} at best with {held}"
        broken = [
            f"{k.replace('_', ' ')} {v[k]:.3g} {units[k]}"
            for k in others
            if v[k] > lim[k] * (1 + tol) + tol
        ]
        if not math.isfinite(v["settling"]) or v["settling"] > record_end + tol:
            broken.append(f"the move does not settle within {record_end:g} s")
        if broken:
            line += " - but even then " + ", ".join(broken)
        line += f" (limit {lim[item]:g} {units[item]})"
        if v[item] > lim[item] * (1 + tol) + tol or broken:
            line += ": BINDING"
        lines.append(line)
        progress(f"tune: diagnosis: {line}")
    return lines


def tune_to_spec(
    cfg: Any,
    scenarios: list[Scenario],
    pool: list[Scenario],
    *,
    friction: str,
    structure: str = "cl",
    starts: list[np.ndarray] | None = None,
    start_K: list[np.ndarray] | None = None,
    corners: list[Scenario] | None = None,
    corner_plants: dict[str, SampledPlants] | None = None,
    stability_extra: list[Scenario] | None = None,
    progress: Progress = lambda _: None,
    max_iter: int = 100,
    diagnose: bool = True,
    exchange_rounds: int = EXCHANGE_ROUNDS,
    max_evaluations: int | None = None,
) -> SpecTuneResult:
    """Solve the spec problem for one family of K, then exchange scenarios from ``pool``.

    Starts: the given z (``starts``), z reproducing each gain row of ``start_K`` (e.g. the
    LQR baseline's, which is stable on the loop), and the study's start gains; the best
    result (meeting the spec, then fastest) continues. The pool (fresh box samples, not
    the hold-out set) is checked with the exact metrics after each solve; the worst
    offenders join the tuning set and the problem is re-solved from the last result, at
    most ``exchange_rounds - 1`` times (default :data:`EXCHANGE_ROUNDS` = 4 checks).
    Likewise the box ``corners`` (``corner_plants``: their discretised loops per alpha
    reading): those whose loop decays slower than
    sigma_min join the decay constraints only (the corners are far outside what the
    samples cover, and stability, not the spec, is what must hold there).
    """
    t_start = time.perf_counter()
    search = _Exchange(
        cfg=cfg,
        friction=friction,
        structure=structure,
        pool=pool,
        corners=corners or [],
        corner_plants=corner_plants or {},
        extra=list(stability_extra or []),
        solve_kw={"max_iter": max_iter, "max_evaluations": max_evaluations},
        progress=progress,
    )
    problem = search.problem(scenarios)
    result = SpecTuneResult(friction=friction, structure=structure, best=None, problem=problem)
    zs = _start_points(problem, cfg, starts, start_K, structure)
    search.solve_starts(result, zs)
    if result.best is None:
        result.diagnosis = ["no start gives a stable loop on every tuning scenario"]
        result.closest = _closest_start(problem, zs)
        result.time_s = time.perf_counter() - t_start
        return result
    for round_ in range(1, exchange_rounds + 1):
        if not search.exchange_round(result, round_, exchange_rounds):
            break
    if search.pool_plants is not None and search.pool_checked is not result.best:
        search.check_pool(result, result.best)
    if result.pool is not None and result.best.met:
        search.check_pool_margins(result)
    if not result.best.met and diagnose:
        result.diagnosis = _diagnose(result.problem, result.best.z, progress)
        # a margin the best result still breaks on its own tuning set binds as well
        for line in result.best.exact["violations"]:
            if line.startswith(MARGIN_WORDS):
                result.diagnosis.append(f"{line}, with the step spec enforced: BINDING")
                progress(f"tune: diagnosis: {result.diagnosis[-1]}")
    result.time_s = time.perf_counter() - t_start
    return result


def _closest_start(problem: SpecProblem, zs: list[np.ndarray]) -> dict[str, Any] | None:
    """The exact summary of the start in ``zs`` whose loop decays fastest (none is stable:
    the least unstable one), or None without starts."""
    if not zs:
        return None
    Ks = [problem.K_of(z)[0] for z in zs]
    K = max(Ks, key=problem.slowest_rate)
    with np.errstate(over="ignore", invalid="ignore"):
        return problem.exact(K)


def _start_points(
    problem: SpecProblem,
    cfg: Any,
    starts: list[np.ndarray] | None,
    start_K: list[np.ndarray] | None,
    structure: str,
) -> list[np.ndarray]:
    """The given z, the z that reproduce the gain rows ``start_K``, the study's start gains."""
    zs = [np.asarray(z, dtype=float) for z in (starts or [])]
    for K in start_K or []:
        z = problem.match(K)
        if z is not None:
            zs.append(z)
    if structure == "cl":
        zs.append(problem.z_of_gains(cfg.start))
    return zs


@dataclass
class _Exchange:
    """The settings of one family's search (:func:`tune_to_spec`) and its steps: the solves
    from the starts, and the rounds of the scenario exchange (``extra``: the box corners
    exchanged in so far, for the decay constraints only)."""

    cfg: Any
    friction: str
    structure: str
    pool: list[Scenario]
    corners: list[Scenario]
    corner_plants: dict[str, SampledPlants]
    extra: list[Scenario]
    solve_kw: dict[str, Any]
    progress: Progress

    def __post_init__(self) -> None:
        self.label = self.friction if self.structure == "cl" else "unstructured K"
        self.pool_checked: SpecSolve | None = None  # the solve result.pool summarises

    @cached_property
    def pool_plants(self) -> SampledPlants | None:
        """The pool's discretised loops (None without a pool)."""
        return shared_plants(self.pool, self.cfg.loop) if self.pool else None

    def problem(self, scenarios: list[Scenario]) -> SpecProblem:
        """The spec problem over ``scenarios`` and the corners exchanged in so far."""
        return SpecProblem(
            self.cfg,
            scenarios,
            friction=self.friction,
            structure=self.structure,
            stability_extra=self.extra,
        )

    def _report(self, what: str, sol: SpecSolve) -> None:
        self.progress(
            f"tune [{self.label}]: {what}: {sol.status.lower()} after {sol.iterations} "
            f"iterations ({sol.time_s:.1f} s): exact worst settling {sol.worst_settling_s:.3f} "
            f"s, spec {'met' if sol.met else 'NOT met'}"
        )

    def solve_starts(self, result: SpecTuneResult, zs: list[np.ndarray]) -> None:
        """Solve from the stable starts, nearest-to-the-spec first (the exact worst excess
        over the limits), until one meets the spec; the best goes to ``result.best``."""
        problem = result.problem
        # unstable starts teach nothing; a start that meets the spec ends the search
        Ks = [problem.K_of(z)[0] for z in zs]
        checked = [
            (z, problem.exact(K))
            for z, K in zip(zs, Ks, strict=True)
            if problem.slowest_rate(K) > 0
        ]
        desc = f"tune [{self.label}] starts"
        with counting(self.progress, len(checked), desc) as advance:
            ordered = sorted(checked, key=lambda c: _excess(c[1], self.cfg))
            for k, (z0, ex) in enumerate(ordered, 1):
                # T starts at the start's own exact worst settling time (where it is feasible)
                t0 = ex["worst"]["settling_time_s"]
                sol = problem.solve(z0, t0 if math.isfinite(t0) else None, **self.solve_kw)
                result.solves.append(sol)
                self._report(f"start {len(result.solves)}", sol)
                if _better(sol, result.best):
                    result.best = sol
                # a start that meets the spec ends the search: the rest are not needed
                advance(len(ordered) - k + 1 if sol.met else 1)
                if sol.met:
                    break

    def check_pool(self, result: SpecTuneResult, best: SpecSolve) -> np.ndarray:
        """Spec rows of the pool for ``best`` (records of the optimiser's length: the pool
        picks offenders; the hold-out set, full records, is the independent check); their
        summary becomes ``result.pool``."""
        rows = spec_rows(
            best.K,
            self.pool_plants,
            self.cfg.specification,
            duration=_pool_record(self.cfg, best.worst_settling_s),
            v_max=self.cfg.spec.v_max,
        )
        result.pool = spec_summary(rows, self.cfg.specification)
        self.pool_checked = best
        return rows

    @cached_property
    def pool_readings(self) -> list[SampledPlants]:
        """The pool's loops for both alpha readings (the margins' exchange)."""
        loop = self.cfg.loop
        return [shared_plants(self.pool, loop.reading(s)) for s in ALPHA_SOURCES]

    def _margin_limits(self) -> dict[str, float]:
        spec = self.cfg.specification
        return {"disk_min": spec.disk_margin_min, "delay_min_s": spec.delay_margin_s_min}

    def _margins_on(self) -> bool:
        return any(v > 0 for v in self._margin_limits().values())

    def pool_margin_offenders(self, K: np.ndarray) -> list[int]:
        """Pool scenarios whose margins break the constraints (either reading)."""
        if self.pool_plants is None or not self._margins_on():
            return []
        return margin_offenders(
            K, self.pool_readings, per=EXCHANGE_PER_CRITERION, **self._margin_limits()
        )

    def check_pool_margins(self, result: SpecTuneResult) -> None:
        """The exact margins of the best result on the pool, both readings (the exchange
        read them fast); a margin below its limit there breaks ``result.pool``."""
        if not self._margins_on():
            return
        check = margin_check(
            result.best.K,
            {"pool": dict(zip(ALPHA_SOURCES, self.pool_readings, strict=True))},
            **self._margin_limits(),
        )
        lines = margin_violations(check["worst"], dt=self.cfg.loop.dt, **self._margin_limits())
        result.pool["margins_met"] = not lines
        if lines:
            result.pool["met"] = False
            result.pool["violations"] = result.pool["violations"] + lines

    def slow_corners(self, K: np.ndarray) -> list[Scenario]:
        """Box corners not yet exchanged in whose loop decays slower than sigma_min or
        whose margins break the constraints."""
        slow = slow_corners(K, self.corners, self.corner_plants, self.cfg, self.extra)
        if self.corner_plants and self._margins_on():
            idx = margin_offenders(
                K,
                list(self.corner_plants.values()),
                per=CORNERS_PER_ROUND,
                **self._margin_limits(),
            )
            slow += [
                self.corners[i]
                for i in idx
                if self.corners[i] not in self.extra and self.corners[i] not in slow
            ]
        return slow

    def exchange_round(self, result: SpecTuneResult, round_: int, rounds: int) -> bool:
        """Check the best result on the pool and the corners; add the offenders and re-solve
        from it. False when the exchange ends (nothing to add, the last round, or a re-solve
        that no longer meets the spec: the previous result is kept)."""
        best = result.best
        if not best.met:
            return False
        picks: list[int] = []
        if self.pool_plants is not None:
            rows = self.check_pool(result, best)
            picks = _pool_offenders(
                rows, len(self.pool), self.cfg.specification, best.worst_settling_s
            )
            picks = sorted(set(picks) | set(self.pool_margin_offenders(best.K)))
        new_corners = self.slow_corners(best.K)
        if not picks and not new_corners:
            return False
        if round_ == rounds:
            result.exchange.append(
                f"after {rounds - 1} exchanges {len(picks)} pool scenarios and "
                f"{len(new_corners)} box corners still exceed the tuning set's worst case, the "
                "spec or the decay limit"
            )
            return False
        scenarios = result.problem.scenarios + [self.pool[i] for i in picks]
        self.extra += new_corners
        result.exchange.append(
            f"round {round_}: {_exchange_reason(result, len(picks), len(new_corners))}; "
            f"re-solving on {len(scenarios)} scenarios (+ {len(self.extra)} corners for "
            "stability)"
        )
        self.progress(f"tune [{self.label}]: exchange {result.exchange[-1]}")
        problem = self.problem(scenarios)
        sol = problem.solve(best.z, best.worst_settling_s, **self.solve_kw)
        result.solves.append(sol)
        self._report("re-solve", sol)
        if not sol.met:
            result.exchange.append("the re-solve did not meet the spec; kept the previous result")
            return False
        result.best, result.problem = sol, problem
        return True


def _exchange_reason(result: SpecTuneResult, n_added: int, n_corners: int) -> str:
    """Why a round of the exchange re-solves: the pool offenders, the slow corners."""
    why = []
    if n_added:
        why.append(
            f"{n_added} pool scenarios exceed the tuning worst case or the spec ("
            + ("; ".join(result.pool["violations"]) or "slower settling")
            + ")"
        )
    if n_corners:
        why.append(f"{n_corners} box corners decay slower than sigma_min or break a margin")
    return " and ".join(why)
