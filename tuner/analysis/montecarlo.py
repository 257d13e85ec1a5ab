"""Monte Carlo validation of fixed gains on fresh plant samples, with a statistical bound.

A validation draws N plants **independently and uniformly** from the uncertainty box (not
the quasi-random Sobol points the tuner uses: the binomial bound below needs iid samples),
simulates every controller on the same plants (exact clamp), takes the exact metrics
(:mod:`tuner.sim.metrics`) and checks them against a
:class:`tuner.tuning.specification.Specification` (``cltune validate``: the one recorded in
the gains file, else the study's ``[spec]``). The loop is the sampled multi-mode loop that
runs on the rig (``loop``, a :class:`tuner.sim.sampled_loop.LoopModel`: every step of the
spec, the records of :func:`tuner.tuning.specification.spec_rows`, as the tune's hold-out)
or, without ``loop``, the design model (the experiment's step; the gauge's reading is not
judged there: the design model has no gauge). A plant passes when its records at every step
are settled and inside every limit of the spec.

For a fixed design and N iid samples with k violations, the one-sided Clopper-Pearson bound
eps_u (:func:`violation_bound`) satisfies P(violation probability <= eps_u) >= confidence;
with k = 0 it is eps_u = 1 - (1 - confidence)^(1/N) (the scenario-approach bound for a
design that was not fitted to these samples). It says nothing about plants outside the box.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.stats

from plant._io import atomic_write_bytes, atomic_write_json
from plant.errors import ConfigError
from plant.parameters import PARAM_NAMES
from plant.resources import require_memory
from plant.uncertainty import LOOP_PARAM_NAMES, UncertaintyBox
from plant.validation import probability, whole
from tuner.analysis import defaults
from tuner.control.linear_law import LinearLaw
from tuner.plots.montecarlo import plot_ecdf, plot_histograms, plot_yield
from tuner.progress import format_yield
from tuner.sim.closed_loop import DESIGN_MODEL_LABEL, SimulationSpec, batch_backend
from tuner.sim.metrics import METRIC_NAMES, metric_summary
from tuner.sim.parallel import (
    Executor,
    MetricsTask,
    SerialExecutor,
    run_metrics_task,
    stream_chunks,
)
from tuner.sim.sampled_kernel import backend_label as sampled_backend
from tuner.sim.sampled_loop import LoopModel, discretise
from tuner.sim.validation_cases import iid_unit_samples
from tuner.tuning.specification import SPEC_COLUMNS, Specification, spec_rows

__all__ = [
    "DEFAULT_CONFIDENCE",
    "DEFAULT_SAMPLES",
    "DEFAULT_SEED",
    "MONTE_CARLO_BYTES_PER_SAMPLE",
    "MONTE_CARLO_CHUNK",
    "Candidate",
    "ControllerResult",
    "MonteCarloChunk",
    "MonteCarloResult",
    "box_matrix",
    "require_monte_carlo_memory",
    "run_monte_carlo",
    "run_monte_carlo_chunk",
    "summary_markdown",
    "verdict_line",
    "violation_bound",
    "write_monte_carlo",
]

Progress = Callable[[str], None]

DEFAULT_SAMPLES = defaults.MONTE_CARLO_SAMPLES
DEFAULT_SEED = defaults.MONTE_CARLO_SEED
DEFAULT_CONFIDENCE = defaults.MONTE_CARLO_CONFIDENCE
MONTE_CARLO_CHUNK = 256
"""Plants per chunk of a validation (one task of the executor; bounds the records held at
once). The plants of a chunk are rows of the run's iid points, so the result is the same for
any chunk size and executor."""
MONTE_CARLO_BYTES_PER_SAMPLE = 1024
"""Memory of a validation per sample and per controller [bytes]: the arrays that live for
the whole run (unit points and parameter rows, 8 x (d + 11) bytes; per controller the tiled
gains and plants, the metrics and their copy, 8 x (4 + 11 + 2 x 8)) and the npz written at
the end (the same arrays again, compressed in memory); the records themselves are simulated
in bounded chunks. Measured once as the peak RSS of ``cltune validate`` (one controller, 2
workers, 4 s at 1 ms) at 1000, 8000 and 24000 samples: 186, 199 and 212 MiB, 0.8 kB per
sample over the last interval (1.9 kB over the first, where the allocator's steps show);
rounded up to 1 KiB. 1e9 samples need about 954 GiB."""


# --------------------------------------------------------------------------- bound
def violation_bound(violations: int, samples: int, confidence: float = DEFAULT_CONFIDENCE) -> float:
    """One-sided Clopper-Pearson upper bound on a violation probability.

    For a fixed design evaluated on ``samples`` iid plants with ``violations`` failures:
    with probability at least ``confidence`` (over the draw of the samples), the true
    violation probability is at most the returned eps, the largest eps with
    P(Binomial(samples, eps) <= violations) >= 1 - confidence. For ``violations = 0`` this
    is 1 - (1 - confidence)^(1/samples).

    Raises
    ------
    ConfigError
        If ``samples`` < 1, ``violations`` is not in [0, samples] or ``confidence`` is not
        in (0, 1).
    """
    samples = whole("samples", samples, lo=1)
    violations = whole("violations", violations, lo=0, hi=samples)
    confidence = probability("confidence", confidence)
    if violations == samples:
        return 1.0
    if violations == 0:
        return float(-math.expm1(math.log1p(-confidence) / samples))
    return float(scipy.stats.beta.ppf(confidence, violations + 1, samples - violations))


# --------------------------------------------------------------------------- sampling
def box_matrix(box: UncertaintyBox, u: np.ndarray) -> np.ndarray:
    """Design-model parameter vectors at unit-cube points ``u`` (n, d), shape (n, 11).

    The same map as :meth:`plant.uncertainty.UncertaintyBox.at_unit` (tied parameters
    included), without building one dataclass per row. The loop quantities of the box
    (:data:`plant.uncertainty.LOOP_PARAM_NAMES`: modal damping, gauge gain) are not design
    parameters: their columns of ``u`` are ignored (the design model has neither).
    """
    u = np.atleast_2d(np.asarray(u, dtype=float))
    if u.ndim != 2 or u.shape[1] != box.dimension:
        raise ConfigError(f"u: expected {box.dimension} columns, got shape {u.shape}")
    P = np.tile(box.nominal.to_vector(), (u.shape[0], 1))
    for j, iv in enumerate(box.intervals):
        if iv.name in LOOP_PARAM_NAMES:
            continue
        value = iv.lo + u[:, j] * (iv.hi - iv.lo)
        for name in (iv.name, *iv.tied):
            P[:, PARAM_NAMES.index(name)] = value
    return P


# --------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Candidate:
    """A controller to validate.

    Every candidate of a run is simulated on the same plants, each in its own experiment.

    Attributes
    ----------
    name : str
        Short name for files and legends (e.g. ``tuned``, ``paper``, ``lqr``).
    law : LinearLaw
    spec : SimulationSpec
        The experiment (its ``v_max`` is the controller's voltage limit).
    """

    name: str
    law: LinearLaw
    spec: SimulationSpec


@dataclass(frozen=True)
class ControllerResult:
    """One controller's Monte Carlo outcome.

    Pass or fail per sample is the run's :class:`~tuner.tuning.specification.Specification`
    on the exact metrics.

    Attributes
    ----------
    name, label : str
    K : ndarray, (4,)
    metrics : ndarray, (N, len(columns))
        Exact metrics per sample (on the sampled loop: the worst over the spec's steps).
    passed : ndarray of bool, (N,)
    violations : int
    yield_fraction : float
        Share of samples meeting the spec.
    bound : float
        Clopper-Pearson upper bound on the violation probability at ``confidence``.
    v_max : float
        Voltage limit used [V].
    """

    name: str
    label: str
    K: np.ndarray
    metrics: np.ndarray
    passed: np.ndarray
    violations: int
    yield_fraction: float
    bound: float
    v_max: float
    columns: tuple[str, ...] = METRIC_NAMES
    """The names of the columns of ``metrics``."""

    def column(self, metric: str) -> np.ndarray:
        """One metric over the samples."""
        return self.metrics[:, self.columns.index(metric)]

    def summary(self, confidence: float) -> dict[str, Any]:
        """Plain-dict summary (:func:`tuner.sim.metrics.metric_summary` of the metrics, yield,
        bound) for JSON."""
        return {
            "label": self.label,
            "K": self.K.tolist(),
            "voltage_limit_V": self.v_max,
            "samples": int(self.passed.size),
            "violations": self.violations,
            "yield": self.yield_fraction,
            "violation_probability_bound": self.bound,
            "confidence": confidence,
            "settled_fraction": float(np.mean(np.isfinite(self.column("settling_time_s")))),
            "metrics": metric_summary(self.metrics, self.columns),
        }


@dataclass(frozen=True)
class MonteCarloResult:
    """A Monte Carlo validation (see the module docstring).

    Attributes
    ----------
    samples, seed : int
    unit : ndarray, (N, d)
        The iid unit-cube points.
    P : ndarray, (N, 11)
        Plant parameters per sample (order of PARAM_NAMES).
    box : UncertaintyBox
    specification : Specification
        What every plant must meet.
    spec_source : str
        Where that specification comes from (printed and in montecarlo.json).
    model : str
        The loop simulated (the sampled loop's label or the design model's).
    confidence : float
    controllers : dict of str to ControllerResult
        In the order given; the first is the one under test.
    spec : SimulationSpec
        The first controller's experiment.
    time_s : float
        Wall time of the simulations [s].
    executor : str
        Where they ran.
    backend : str
        ``compiled C`` or ``CasADi VM``.
    """

    samples: int
    seed: int
    unit: np.ndarray
    P: np.ndarray
    box: UncertaintyBox
    specification: Specification
    spec_source: str
    model: str
    confidence: float
    controllers: dict[str, ControllerResult]
    spec: SimulationSpec
    time_s: float
    executor: str
    backend: str
    margins: dict[str, Any] | None = None

    @property
    def passed(self) -> bool:
        """Every sample of the first controller (the one under test) meets the spec, and so do
        its stability margins when they were computed (``margins``)."""
        margins_met = self.margins is None or bool(self.margins["met"])
        return next(iter(self.controllers.values())).violations == 0 and margins_met

    def document(self) -> dict[str, Any]:
        """The ``montecarlo.json`` document."""
        return {
            "samples": self.samples,
            "seed": self.seed,
            "sampling": "iid uniform on the box (numpy default_rng(seed).random)",
            "box": self.box.to_spec(),
            "experiment": {
                "step_deg": math.degrees(self.spec.theta_d),
                "duration_s": self.spec.duration,
                "dt_s": self.spec.dt,
                "clamp": self.spec.clamp,
            },
            "model": self.model,
            "spec": self.specification.to_dict(),
            "spec_source": self.spec_source,
            "verdict": {"passed": self.passed, "line": verdict_line(self)},
            "confidence": self.confidence,
            "bound": "one-sided Clopper-Pearson upper bound on the violation probability; "
            "k = 0: 1 - (1 - confidence)^(1/N)",
            "controllers": {
                name: c.summary(self.confidence) for name, c in self.controllers.items()
            },
            "time_s": self.time_s,
            "executor": self.executor,
            "backend": self.backend,
            **({"margins": self.margins} if self.margins is not None else {}),
        }


def require_monte_carlo_memory(samples: int, controllers: int, field: str = "samples") -> None:
    """Refuse ``samples`` Monte Carlo samples of ``controllers`` controllers that cannot fit in
    memory (:data:`MONTE_CARLO_BYTES_PER_SAMPLE`); the message starts with ``field``."""
    require_memory(
        field,
        float(samples) * controllers * MONTE_CARLO_BYTES_PER_SAMPLE,
        f"{samples} Monte Carlo samples x {controllers} controller(s)",
    )


def run_monte_carlo(
    candidates: Sequence[Candidate],
    box: UncertaintyBox,
    *,
    specification: Specification | None = None,
    spec_source: str = "the default study's [spec]",
    loop: LoopModel | None = None,
    samples: int = DEFAULT_SAMPLES,
    seed: int = DEFAULT_SEED,
    confidence: float = DEFAULT_CONFIDENCE,
    executor: Executor | None = None,
    jit: bool = True,
    chunk: int = MONTE_CARLO_CHUNK,
    progress: Progress = lambda _: None,
) -> MonteCarloResult:
    """Validate every candidate on the same ``samples`` iid plants of ``box`` against
    ``specification`` (default: ``Specification()``), on the sampled ``loop`` or (None) the
    design model (module docstring), in chunks of ``chunk`` plants on ``executor`` (default:
    this process; the numbers do not depend on ``chunk`` nor on the executor);
    :class:`ConfigError` for bad arguments (:func:`_checked_run`)."""
    spec = specification or Specification()
    samples, confidence = _checked_run(candidates, samples, confidence)
    chunk = whole("chunk", chunk, lo=1)
    unit = iid_unit_samples(box.dimension, samples, seed)
    executor = executor or SerialExecutor()
    where = executor.describe()
    backend, model = (
        (batch_backend(candidates[0].spec, jit), DESIGN_MODEL_LABEL)
        if loop is None
        else (sampled_backend(), loop.label)
    )
    progress(
        f"validate: {samples} iid samples (seed {seed}) x {len(candidates)} controller(s), "
        f"{candidates[0].spec.duration:g} s on the {model}, {backend}, on {where}"
    )
    t0 = time.perf_counter()
    P = box_matrix(box, unit)
    columns = METRIC_NAMES if loop is None else SPEC_COLUMNS
    metrics = _simulate_chunks(
        candidates,
        box,
        unit,
        loop,
        spec,
        executor=executor,
        jit=jit,
        chunk=chunk,
        progress=progress,
    )
    elapsed = time.perf_counter() - t0
    results = {
        c.name: _controller_result(c, metrics[c.name], columns, spec, confidence, progress)
        for c in candidates
    }
    return MonteCarloResult(
        samples=samples,
        seed=seed,
        unit=unit,
        P=P,
        box=box,
        specification=spec,
        spec_source=spec_source,
        model=model,
        confidence=confidence,
        controllers=results,
        spec=candidates[0].spec,
        time_s=elapsed,
        executor=where,
        backend=backend,
    )


@dataclass(frozen=True)
class MonteCarloChunk:
    """A picklable chunk of a validation: every candidate on the plants at the unit-cube
    points ``unit`` (a row range of the run's iid points), on the sampled ``loop`` or (None)
    the design model, judged columns as :func:`run_monte_carlo_chunk` returns them."""

    candidates: tuple[Candidate, ...]
    box: UncertaintyBox
    unit: np.ndarray
    loop: LoopModel | None
    specification: Specification
    jit: bool = True


def run_monte_carlo_chunk(task: MonteCarloChunk) -> dict[str, np.ndarray]:
    """One chunk (in any process): per candidate, the metric rows of its plants. On the
    sampled loop the worst over the spec's steps of :data:`~tuner.tuning.specification.
    SPEC_COLUMNS` (the records of :func:`~tuner.tuning.specification.spec_rows`, the tune's
    hold-out check); on the design model :data:`~tuner.sim.metrics.METRIC_NAMES` of the
    experiment's step (:func:`~tuner.sim.parallel.run_metrics_task`). Each plant's row
    depends on that plant only, so the rows do not depend on how the run is cut."""
    out: dict[str, np.ndarray] = {}
    if task.loop is None:
        P = box_matrix(task.box, task.unit)
        for c in task.candidates:
            out[c.name] = run_metrics_task(MetricsTask(K=c.law.K, P=P, spec=c.spec, jit=task.jit))
        return out
    plants = discretise(task.box.scenarios_at_unit(task.unit), task.loop)
    steps, n = len(task.specification.steps_deg), task.unit.shape[0]
    for c in task.candidates:
        rows = spec_rows(
            c.law.K, plants, task.specification, duration=c.spec.duration, v_max=c.spec.v_max
        )
        with np.errstate(invalid="ignore"):
            out[c.name] = rows.reshape(steps, n, -1).max(axis=0)
    return out


def _simulate_chunks(
    candidates: Sequence[Candidate],
    box: UncertaintyBox,
    unit: np.ndarray,
    loop: LoopModel | None,
    spec: Specification,
    *,
    executor: Executor,
    jit: bool,
    chunk: int,
    progress: Progress,
) -> dict[str, np.ndarray]:
    """Metric rows of every candidate on the plants at ``unit``: :class:`MonteCarloChunk`
    tasks of ``chunk`` consecutive rows on ``executor``, streamed back and put together in
    row order (:func:`~tuner.sim.parallel.stream_chunks`)."""
    n = unit.shape[0]
    starts = range(0, n, chunk)
    tasks = [
        MonteCarloChunk(tuple(candidates), box, unit[s : s + chunk], loop, spec, jit)
        for s in starts
    ]
    sizes = [t.unit.shape[0] * len(candidates) for t in tasks]  # simulations per chunk
    parts: dict[str, list[np.ndarray]] = {c.name: [] for c in candidates}
    desc = "validate: simulations" if loop is None else "validate: plants"
    for result in stream_chunks(
        run_monte_carlo_chunk, tasks, sizes, executor=executor, progress=progress, desc=desc
    ):
        for name, rows in result.items():
            parts[name].append(rows)
    return {name: np.vstack(rows) for name, rows in parts.items()}


def _checked_run(
    candidates: Sequence[Candidate], samples: Any, confidence: Any
) -> tuple[int, float]:
    """The checked candidates (:func:`_check_candidates`), ``samples`` (within memory) and
    ``confidence`` of a run."""
    _check_candidates(candidates)
    confidence = probability("confidence", confidence)
    samples = whole("samples", samples, lo=1)
    require_monte_carlo_memory(samples, len(candidates))
    return samples, confidence


def _check_candidates(candidates: Sequence[Candidate]) -> None:
    """At least one candidate, with distinct names."""
    if not candidates:
        raise ConfigError("controllers: expected at least one controller to validate")
    names = [c.name for c in candidates]
    if len(set(names)) != len(names):
        raise ConfigError(f"controllers: names must be distinct, got {names}")


def _controller_result(
    c: Candidate,
    metrics: np.ndarray,
    columns: tuple[str, ...],
    spec: Specification,
    confidence: float,
    progress: Progress,
) -> ControllerResult:
    """One candidate's yield and bound from its metrics (``columns``) over the samples."""
    ok = spec.passed(metrics, columns)
    k = int(np.count_nonzero(~ok))
    n = int(ok.size)
    result = ControllerResult(
        name=c.name,
        label=c.law.label,
        K=c.law.K,
        metrics=metrics,
        passed=ok,
        violations=k,
        yield_fraction=float(np.mean(ok)),
        bound=violation_bound(k, n, confidence),
        v_max=c.spec.v_max,
        columns=columns,
    )
    progress(
        f"  {c.name}: yield {format_yield(n - k, n)} "
        f"({k} of {n} violate {spec.describe()}); violation probability "
        f"<= {100 * result.bound:.3g}% at {100 * confidence:g}% confidence"
    )
    return result


def write_monte_carlo(res: MonteCarloResult, out: Path) -> list[str]:
    """Write ``montecarlo.json``, ``montecarlo_samples.npz`` and the three figures."""
    import io

    from tuner.plots.common import save_figure

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "montecarlo.json", res.document())
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        unit=res.unit,
        parameters=res.P,
        parameter_names=np.array(PARAM_NAMES),
        metric_names=np.array(next(iter(res.controllers.values())).columns),
        **{f"metrics_{n}": c.metrics for n, c in res.controllers.items()},
    )
    atomic_write_bytes(out / "montecarlo_samples.npz", buf.getvalue())
    save_figure(plot_histograms(res), out / "montecarlo_hist.png")
    save_figure(plot_ecdf(res), out / "montecarlo_ecdf.png")
    save_figure(plot_yield(res), out / "montecarlo_yield.png")
    return [
        "montecarlo.json",
        "montecarlo_samples.npz",
        "montecarlo_hist.png",
        "montecarlo_ecdf.png",
        "montecarlo_yield.png",
    ]


_DEFLECTIONS = ("peak_tip_deflection_deg", "peak_alpha_read_deg")
"""The deflection columns of the table's peak alpha (true and, on the sampled loop, read)."""


def verdict_line(res: MonteCarloResult) -> str:
    """PASS when every sample of the first controller (the one under test) meets the spec,
    else FAIL; the line names the model, the spec and where the spec comes from."""
    name, c = next(iter(res.controllers.items()))
    n, k = int(c.passed.size), c.violations
    what = "every plant meets" if k == 0 else f"{k} of {n} plants violate"
    margins = ""
    if res.margins is not None:
        margins = "; margins " + (
            "met" if res.margins["met"] else "NOT met: " + "; ".join(res.margins["violations"])
        )
    return (
        f"{'PASS' if res.passed else 'FAIL'} on the {res.model}: {name}, {n} iid box samples, "
        f"{what} the spec ({res.specification.describe()}; {res.spec_source}); violation "
        f"probability <= {100 * c.bound:.3g}% at {100 * res.confidence:g}% confidence "
        f"(Clopper-Pearson){margins}"
    )


def summary_markdown(res: MonteCarloResult) -> str:
    """The verdict (:func:`verdict_line`) and a short markdown table of the Monte Carlo
    result."""
    lines = [
        f"**{verdict_line(res)}**",
        "",
        f"{res.samples} iid plants of the box (seed {res.seed}); bound at "
        f"{100 * res.confidence:g}% confidence (Clopper-Pearson). {res.time_s:.1f} s on "
        f"{res.executor} ({res.backend}).",
        "",
        "| controller | yield | violations | P(violation) ≤ | settled | median / max settling [s]"
        " | max peak α [deg] | max peak V_cmd [V] |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, c in res.controllers.items():
        ts = c.column("settling_time_s")
        peak = [c.column(m) for m in _DEFLECTIONS if m in c.columns]
        lines.append(
            f"| {name}: {c.label} | {format_yield(c.passed.size - c.violations, c.passed.size)} | "
            f"{c.violations} | {100 * c.bound:.3g}% | "
            f"{format_yield(int(np.count_nonzero(np.isfinite(ts))), ts.size)} | "
            f"{_fmt(float(np.quantile(ts, 0.5, method='lower')))} / {_fmt(float(np.max(ts)))} | "
            f"{np.max(peak):.2f} | "
            f"{np.max(c.column('peak_command_V')):.2f} |"
        )
    if res.margins is not None:
        from tuner.analysis.margin_study import margin_lines

        name = next(iter(res.controllers))
        lines += ["", f"Stability margins of {name} on the loop that runs (the same plants):"]
        lines += [f"- {line}" for line in margin_lines(res.margins)]
    return "\n".join(lines)


def _fmt(v: float) -> str:
    return "inf" if v == math.inf else f"{v:.3f}"
