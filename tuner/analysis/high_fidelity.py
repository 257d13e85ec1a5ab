"""Validate gains on the higher-fidelity loop over Monte Carlo samples of the uncertainty box.

For the nominal plant and for each sample of the box, the same gains run twice:

- *design model*: ``tuner.sim.closed_loop.simulate`` (continuous law, eqs. 28-33) - the
  prediction the tuner optimised;
- *high fidelity*: :func:`tuner.sim.hifi_loop.simulate_high_fidelity` - N assumed modes built from
  that sample's parameters and modal damping, the law sampled with a zero-order hold,
  encoder and strain-gauge quantisation and noise (the gauge with the sample's calibration
  error), velocities from the derivative filters.

Every record's metrics come from ``tuner.sim.metrics.step_metrics``: the high-fidelity run on the
true tip angle (what the link does) and on the measured one (what a rig log would show).

Pass or fail
------------
A case (the nominal plant or a sample) **fails** when it is

- *unstable*: the spectral radius of its linear sampled loop (:mod:`tuner.sim.sampled_loop`, the
  same modes, rate, delay, filters and gauge as the high-fidelity run, without quantisation,
  noise and clamp) is >= 1, or the record is not finite. (With Coulomb friction, motor
  inductance or exact velocities the linear loop is not the same loop: then only the record
  decides, and the table says "n/a");
- *not settled*: the true tip angle is not inside the 2 % band, and staying, before the
  record ends (``settling_time_s`` is ``inf``);
- *outside the spec*: a limit of the specification (``limits``, a
  :class:`tuner.tuning.specification.Specification`: overshoot, peak tip deflection, settling
  time) is exceeded by the true tip's metrics. Without ``limits`` only stability and settling
  count.

The validation **passes** when no case fails. The samples are iid uniform on the box (as
``cltune validate`` on the design model), so the number k of failing samples out of N gives
the yield (N - k) / N over the box and the one-sided Clopper-Pearson bound on the failure
probability at ``confidence`` (:func:`tuner.analysis.montecarlo.violation_bound`, the bound
of the design-model validation), both in the verdict and in :func:`hifi_markdown`.

``cltune validate GAINS --fidelity high`` calls :func:`validate_high_fidelity` and prints
:func:`hifi_markdown`; it exits 10 on a fail.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from plant._io import atomic_write_json, atomic_write_text
from plant.errors import ConfigError
from plant.hifi_sim import HifiSpec
from plant.parameters import FlexibleLinkParams
from plant.resources import require_memory
from plant.uncertainty import Scenario, UncertaintyBox
from plant.validation import probability, whole
from tuner.analysis.montecarlo import DEFAULT_CONFIDENCE, violation_bound
from tuner.control.gains_file import LoadedGains
from tuner.control.linear_law import LinearLaw
from tuner.plots.common import save_figure
from tuner.plots.high_fidelity import plot_hifi_compare
from tuner.progress import format_yield
from tuner.sim.closed_loop import SimulationResult, SimulationSpec, simulate_batch
from tuner.sim.hifi_loop import HifiResult, simulate_high_fidelity_batch
from tuner.sim.metrics import METRIC_NAMES, StepMetrics, metric_summary, step_metrics
from tuner.sim.parallel import Executor, stream_chunks
from tuner.sim.sampled_loop import LoopModel, discretise, spectral_radius
from tuner.sim.validation_cases import Case, case_spec, iid_unit_samples
from tuner.tuning.specification import Specification

__all__ = [
    "HIFI_BYTES_PER_CASE_SAMPLE",
    "HIFI_BYTES_PER_RECORD",
    "HIFI_CHUNK",
    "HIFI_FIGURE",
    "HIFI_METRICS",
    "HIFI_SUMMARY",
    "HIFI_TRACES",
    "HIFI_TRACES_IN_FLIGHT",
    "HifiChunk",
    "hifi_label",
    "hifi_markdown",
    "hifi_metrics",
    "linear_loop_of",
    "require_hifi_memory",
    "run_hifi_chunk",
    "validate_high_fidelity",
]

HIFI_CHUNK = 64
"""Cases per chunk (one task of the executor) of a high-fidelity validation: one batch of
the batched loop (64 cases took 5.0-5.5 s against 6.4-8.2 s in chunks of 16, 4 s steps,
with wt-hifi's batch, on a loaded machine)."""
HIFI_TRACES = 32
"""Box samples whose traces a high-fidelity validation keeps for its figure: the worst ones
(failing first, then the slowest to settle); every case's record is kept."""
TABLE_ROWS = 32
"""Most cases :func:`hifi_markdown` lists one by one (beyond: the failing ones only)."""

HIFI_BYTES_PER_CASE_SAMPLE = 320
"""Memory of a high-fidelity validation per case whose traces are held and per sample of
its record [bytes]: the traces of the nominal case and the :data:`HIFI_TRACES` worst samples
(the figure's) and those of the chunks in flight (:data:`HIFI_TRACES_IN_FLIGHT`).

Measured once as the peak RSS of ``cltune validate --fidelity high`` (default 4 s step at
1 ms, 4001 samples per record): 185 MiB at 2 box samples, 230 MiB at 40, 1.19 MB per case,
298 bytes per sample; rounded up to 320."""
HIFI_BYTES_PER_RECORD = 8192
"""Memory per case of its record (metrics dicts, check, changed parameters; kept for the
file) [bytes]: an estimate (about 1.5 kB of JSON per record, Python's dicts a few times
that), not a measurement."""
HIFI_TRACES_IN_FLIGHT = HIFI_CHUNK + 4 * (HIFI_TRACES + 1)
"""Cases whose traces are held besides the kept ones: a chunk simulated in this process and
the kept traces of the finished chunks waiting in the executor's window (two per worker of a
2-core machine)."""
HIFI_METRICS = "hifi_metrics.json"
HIFI_FIGURE = "hifi_compare.png"
HIFI_SUMMARY = "hifi_summary.md"
RECORDS: tuple[str, ...] = ("design", "hifi_true", "hifi_measured")
"""design: design-model prediction; hifi_true: high-fidelity loop, true tip angle;
hifi_measured: the same run seen through the sensors (encoder + gauge)."""


def hifi_metrics(result: HifiResult, *, measured: bool = False) -> StepMetrics:
    """Exact metrics of a high-fidelity record, of the true (default) or measured tip angle."""
    if measured:
        tip, alpha = result.tip_measured, result.alpha_meas
    else:
        tip, alpha = result.tip, result.alpha
    return step_metrics(
        result.t, tip, result.theta_d, alpha=alpha, v_cmd=result.v_cmd, v_max=result.v_max
    )


def _changed(p: FlexibleLinkParams, nominal: FlexibleLinkParams) -> dict[str, float]:
    """The parameters of ``p`` that differ from ``nominal`` (what the sample changed)."""
    a, b = p.to_dict(), nominal.to_dict()
    return {k: v for k, v in a.items() if v != b[k]}


def linear_loop_of(hifi: HifiSpec) -> LoopModel | None:
    """The sampled linear loop (:class:`tuner.sim.sampled_loop.LoopModel`) that ``hifi`` runs
    without quantisation, noise and clamp; ``None`` when it is not one (Coulomb friction,
    motor inductance or exact velocities)."""
    if hifi.velocity != "filter" or hifi.coulomb_Nm > 0 or hifi.motor_inductance_H > 0:
        return None
    return LoopModel(
        n_modes=hifi.n_modes,
        rate_hz=hifi.rate_hz,
        delay_samples=hifi.delay_samples,
        filter_cutoff_hz=hifi.filter_cutoff / (2.0 * math.pi),
        filter_damping=hifi.filter_damping,
        gauge_position=0.0 if hifi.gauge_position is None else hifi.gauge_position,
        alpha_source="tip" if hifi.gauge_position is None else "gauge",
        stiffness_match=hifi.stiffness_match,
    )


def hifi_label(hifi: HifiSpec) -> str:
    """A short name of the high-fidelity loop for verdict lines."""
    s = hifi.sensors
    rate = f"{hifi.rate_hz / 1000:g} kHz" if hifi.rate_hz >= 1000 else f"{hifi.rate_hz:g} Hz"
    enc = f"{s.counts_per_rev}-count encoder" if s.counts_per_rev else "ideal encoder"
    adc = f"{s.adc_bits}-bit gauge ADC" if s.adc_bits else "unquantised gauge"
    vel = (
        f"{hifi.filter_cutoff / (2 * math.pi):g} Hz derivative filters"
        if hifi.velocity == "filter"
        else "exact velocities"
    )
    alpha = (
        "alpha from the strain gauge" if hifi.gauge_position is not None else "alpha from the tip"
    )
    extra = "".join(
        (
            ", 1-sample delay" if hifi.delay_samples else "",
            f", Coulomb {hifi.coulomb_Nm:g} N m" if hifi.coulomb_Nm else "",
            f", {hifi.motor_inductance_H * 1e3:g} mH inductance" if hifi.motor_inductance_H else "",
        )
    )
    return (
        f"high-fidelity {hifi.n_modes}-mode loop, {rate} ZOH, {enc}, {adc}, {vel}, {alpha}{extra}"
    )


def validate_high_fidelity(
    loaded: LoadedGains,
    *,
    box: UncertaintyBox,
    samples: int,
    seed: int,
    spec: SimulationSpec,
    out: Path,
    progress: Callable[[str], None] = lambda s: None,
    hifi: HifiSpec | None = None,
    limits: Specification | None = None,
    confidence: float = DEFAULT_CONFIDENCE,
    margins: dict[str, Any] | None = None,
    executor: Executor | None = None,
    chunk: int = HIFI_CHUNK,
) -> dict[str, Any]:
    """Run the gains on the high-fidelity loop and on the design model, nominal + samples,
    and decide pass or fail (module docstring).

    ``loaded``: the gains file (its K; its nominal plant is the first case). ``box``, ``samples``
    (>= 0), ``seed`` (>= 0): the iid box samples (as
    :func:`tuner.sim.validation_cases.iid_unit_samples`; the box's modal damping and gauge gain
    enter each run; case i's sensor noise uses ``hifi.seed + i``). ``spec``: the step
    (theta_d, duration, v_max: pass the file's voltage limit; dt is the design model's). ``out``:
    the folder of ``hifi_metrics.json``, ``hifi_summary.md`` and ``hifi_compare.png``.
    ``hifi``: modes, rate, sensors, filter, friction (default :class:`plant.hifi_sim.HifiSpec`).
    ``limits``: the :class:`~tuner.tuning.specification.Specification` the true tip must meet
    (None: only stability and settling). ``confidence``: of the failure-probability bound.
    ``margins``: the gains' margins on the loop that runs over the same plants
    (:func:`tuner.analysis.margin_study.margin_summary`), written and shown after the table.
    ``executor``: where the :class:`HifiChunk` tasks of ``chunk`` cases run (default: this
    process); the result does not depend on it nor on ``chunk``. Every case's record is kept;
    the traces only of the nominal case and the :data:`HIFI_TRACES` worst samples (the
    figure's).

    Returns the document of ``hifi_metrics.json`` without ``per_sample``, with ``markdown``
    (:func:`hifi_markdown`): ``verdict`` (``passed``, ``line``, counts, ``yield`` and ``bound``,
    None without samples), ``checks`` per case, ``nominal`` records (:data:`RECORDS`),
    ``aggregate`` (:func:`tuner.sim.metrics.metric_summary` per record over the box samples),
    ``difference`` (high fidelity minus design model), the settings and ``files``.

    Raises :class:`ConfigError` for ``samples`` or ``seed`` not a whole number >= 0, a bad
    ``spec``, ``hifi`` or ``limits``, or ``confidence`` not in (0, 1).
    """
    hifi = _checked_arguments(samples, seed, spec, hifi, limits, confidence)
    chunk = whole("chunk", chunk, lo=1)
    unit = iid_unit_samples(box.dimension, samples, seed) if samples else None
    linear = linear_loop_of(hifi)
    task = HifiChunk(loaded.K, loaded.params, box, unit, 0, hifi, linear, spec, limits)
    records, traces = _run_cases(task, samples, executor, chunk, progress)
    settings = {"samples": samples, "seed": seed, "limits": limits, "confidence": confidence}
    summary = _summary(records, loaded, box, hifi, linear, spec, **settings)
    if margins is not None:
        summary["margins"] = margins
    text = _write_outputs(Path(out), summary, traces, loaded, hifi, spec)
    # The returned summary leaves the per-sample records to the file (they can be many).
    return {**{k: v for k, v in summary.items() if k != "per_sample"}, "markdown": text}


@dataclass(frozen=True)
class HifiChunk:
    """A picklable chunk of a high-fidelity validation: the cases ``first`` .. ``first + n -
    1`` of the run (case 0 is the nominal plant, case i >= 1 box sample i - 1 at the run's
    iid point ``unit[i - 1]``). A task of the run carries only its own rows of ``unit``
    (:meth:`cases`)."""

    K: np.ndarray
    nominal: FlexibleLinkParams
    box: UncertaintyBox
    unit: np.ndarray | None
    first: int
    hifi: HifiSpec
    linear: LoopModel | None
    spec: SimulationSpec
    limits: Specification | None
    keep: int = HIFI_TRACES

    def part(self, start: int, stop: int) -> HifiChunk:
        """The chunk of the run's cases ``start`` .. ``stop - 1`` (this task is the run's)."""
        rows = None if self.unit is None else self.unit[max(start - 1, 0) : stop - 1]
        return dataclasses.replace(self, unit=rows, first=start)

    def cases(self) -> list[tuple[int, Case]]:
        """(case index, case) of this chunk (:func:`tuner.sim.validation_cases.validation_cases`
        for its rows)."""
        out: list[tuple[int, Case]] = []
        if self.first == 0:
            out.append((0, ("nominal", self.nominal, None)))
        if self.unit is not None and self.unit.shape[0]:
            scenarios = self.box.scenarios_at_unit(self.unit)
            start = max(self.first, 1)
            out += [
                (start + j, (f"sample {start + j - 1}", sc.params, sc))
                for j, sc in enumerate(scenarios)
            ]
        return out


Kept = list[tuple[tuple[Any, ...], tuple[SimulationResult, HifiResult]]]
"""Traces kept by a chunk: (rank key, (design, high fidelity)); the smallest keys are kept."""


def run_hifi_chunk(task: HifiChunk) -> tuple[list[dict[str, Any]], Kept]:
    """One chunk (in any process): every case's record (:func:`_record`) in case order and
    the traces of the nominal case and of the chunk's ``keep`` worst samples (:func:`_rank`).
    The design model runs the chunk as one batch and the high-fidelity loop as another
    (:func:`tuner.sim.hifi_loop.simulate_high_fidelity_batch`)."""
    indexed = task.cases()
    cases = [c for _, c in indexed]
    varied = {iv.name for iv in task.box.intervals}
    specs = [case_spec(task.hifi, sc, varied, i) for i, (_, _, sc) in indexed]
    radius = _spectral_radii(task.K, cases, specs, task.linear)
    law = LinearLaw(name="cl", K=task.K, label="CL (gains file)")
    designs = simulate_batch(law, [p for _, p, _ in cases], task.spec, threads=1)
    hfs = simulate_high_fidelity_batch(
        task.K,
        [hs.plant_params(p) for (_, p, _), hs in zip(cases, specs, strict=True)],
        theta_d=task.spec.theta_d,
        duration=task.spec.duration,
        v_max=task.spec.v_max,
        specs=specs,
    )
    records, kept = [], []
    for j, (i, case) in enumerate(indexed):
        rec = _record(case, designs[j], hfs[j], task.nominal, varied, radius[j], task.limits)
        records.append(rec)
        kept.append((_rank(i, rec), (designs[j], hfs[j])))
    # copies: a result's arrays are rows of its batch's (simulate_high_fidelity_batch), so a
    # kept view would keep the whole chunk's records alive when the chunks run in-process
    return records, [(k, copy.deepcopy(tr)) for k, tr in _keep(kept, task.keep)]


def _rank(i: int, record: dict[str, Any]) -> tuple[Any, ...]:
    """Sort key of case ``i``'s traces, the most telling first: the nominal case, then the
    failing samples, then the slowest to settle, the largest tip difference; the case index
    breaks ties (so what is kept does not depend on how the run is cut)."""

    def worst_first(x: float) -> float:
        return -x if math.isfinite(x) or x == math.inf else -math.inf

    return (
        i != 0,
        record["check"]["passed"],
        worst_first(record["hifi_true"]["settling_time_s"]),
        worst_first(record["max_tip_difference_deg"]),
        i,
    )


def _keep(kept: Kept, keep: int) -> Kept:
    """The nominal case's traces and those of the ``keep`` worst samples (:func:`_rank`)."""
    return sorted(kept, key=lambda item: item[0])[: keep + 1]


def _run_cases(
    run: HifiChunk,
    samples: int,
    executor: Executor | None,
    chunk: int,
    progress: Callable[[str], None],
) -> tuple[list[dict[str, Any]], list[tuple[SimulationResult, HifiResult]]]:
    """Every case's record in case order and the kept traces (the nominal case first, then
    the samples in case order): :class:`HifiChunk` tasks of ``chunk`` cases of the ``run``
    streamed over ``executor`` (:func:`tuner.sim.parallel.stream_chunks`), the traces
    reduced chunk by chunk (:func:`_keep`) so that memory does not grow with ``samples``."""
    bounds = [(s, min(s + chunk, samples + 1)) for s in range(0, samples + 1, chunk)]
    tasks = [run.part(a, b) for a, b in bounds]
    records: list[dict[str, Any]] = []
    kept: Kept = []
    for part, part_kept in stream_chunks(
        run_hifi_chunk,
        tasks,
        [b - a for a, b in bounds],
        executor=executor,
        progress=progress,
        desc="validate (high fidelity): cases",
    ):
        records += part
        kept = _keep(kept + part_kept, run.keep)
    kept.sort(key=lambda item: item[0][-1])  # case order
    return records, [traces for _, traces in kept]


def _write_outputs(
    out: Path,
    summary: dict[str, Any],
    traces: list[tuple[SimulationResult, HifiResult]],
    loaded: LoadedGains,
    hifi: HifiSpec,
    spec: SimulationSpec,
) -> str:
    """``hifi_metrics.json`` (``summary`` with the ``files`` it adds), ``hifi_summary.md`` and
    ``hifi_compare.png`` in ``out`` (created); returns the markdown."""
    out.mkdir(parents=True, exist_ok=True)
    summary["files"] = {
        "metrics": str(out / HIFI_METRICS),
        "figure": str(out / HIFI_FIGURE),
        "summary": str(out / HIFI_SUMMARY),
    }
    text = hifi_markdown(summary)
    atomic_write_json(out / HIFI_METRICS, summary)
    atomic_write_text(out / HIFI_SUMMARY, "# High-fidelity validation\n\n" + text + "\n")
    figure = plot_hifi_compare(traces, loaded, hifi, spec, samples=summary["samples"])
    save_figure(figure, out / HIFI_FIGURE)
    return text


def _checked_arguments(
    samples: Any,
    seed: Any,
    spec: Any,
    hifi: HifiSpec | None,
    limits: Any,
    confidence: Any,
) -> HifiSpec:
    """Refuse bad arguments of :func:`validate_high_fidelity` (naming them); returns the
    high-fidelity spec (the default one for None)."""
    whole("samples", samples, lo=0)
    whole("seed", seed, lo=0)
    if not isinstance(spec, SimulationSpec):
        raise ConfigError(f"spec: expected a SimulationSpec, got {type(spec).__name__}")
    hifi = HifiSpec() if hifi is None else hifi
    if not isinstance(hifi, HifiSpec):
        raise ConfigError(f"hifi: expected a HifiSpec, got {type(hifi).__name__}")
    if limits is not None and not isinstance(limits, Specification):
        raise ConfigError(f"limits: expected a Specification or None, got {type(limits).__name__}")
    probability("confidence", confidence)
    require_hifi_memory(samples, spec)
    return hifi


def require_hifi_memory(samples: int, spec: SimulationSpec) -> None:
    """Refuse, before any sampling, a high-fidelity validation of ``samples`` box samples
    (plus the nominal case) of ``spec``'s length that cannot fit in memory: every case's
    record (:data:`HIFI_BYTES_PER_RECORD`) and the traces of at most
    ``HIFI_TRACES + 1 + HIFI_TRACES_IN_FLIGHT`` cases (:data:`HIFI_BYTES_PER_CASE_SAMPLE`),
    whatever ``samples``; the message names ``samples``."""
    cases = samples + 1
    traced = min(cases, HIFI_TRACES + 1 + HIFI_TRACES_IN_FLIGHT)
    require_memory(
        "samples",
        float(traced) * (spec.n_steps + 1) * HIFI_BYTES_PER_CASE_SAMPLE
        + float(cases) * HIFI_BYTES_PER_RECORD,
        f"{cases} high-fidelity cases ({traced} traces of {spec.n_steps + 1} samples held)",
    )


def _spectral_radii(
    K: np.ndarray, cases: list[Case], specs: list[HifiSpec], linear: LoopModel | None
) -> list[float | None]:
    """Each case's spectral radius of its linear sampled loop (the case's plant, modal
    damping and gauge gain); all None when the high-fidelity loop is not linear."""
    if linear is None:
        return [None] * len(cases)
    loop_scenarios = [
        Scenario(
            params=params,
            modal_damping=hs.modal_damping,
            gauge_gain=1.0 + hs.sensors.gauge_gain_error,
        )
        for (_, params, _), hs in zip(cases, specs, strict=True)
    ]
    return [float(r) for r in spectral_radius(K, discretise(loop_scenarios, linear))]


def _record(
    case: Case,
    design: SimulationResult,
    hf: HifiResult,
    nominal: FlexibleLinkParams,
    varied: set[str],
    radius: float | None,
    limits: Specification | None,
) -> dict[str, Any]:
    """One case's record from its design-model and high-fidelity traces: the three records'
    metrics, what the sample changed, the largest tip difference, the pass/fail check."""
    name, params, scenario = case
    true_m = hifi_metrics(hf)
    changed = _changed(params, nominal)
    if scenario is not None:
        changed.update(
            {k: getattr(scenario, k) for k in ("modal_damping", "gauge_gain") if k in varied}
        )
    record = {
        "case": name,
        "parameters_changed": changed,
        "design": design.metrics().to_dict(),
        "hifi_true": true_m.to_dict(),
        "hifi_measured": hifi_metrics(hf, measured=True).to_dict(),
        "max_tip_difference_deg": float(
            np.max(np.abs(np.degrees(np.interp(hf.t, design.t, design.tip) - hf.tip)))
        ),
        "check": _check(name, radius, hf, true_m, limits),
    }
    return record


def _summary(
    records: list[dict[str, Any]],
    loaded: LoadedGains,
    box: UncertaintyBox,
    hifi: HifiSpec,
    linear: LoopModel | None,
    spec: SimulationSpec,
    *,
    samples: int,
    seed: int,
    limits: Specification | None,
    confidence: float,
) -> dict[str, Any]:
    """The ``hifi_metrics.json`` document (but its ``files``): the verdict, the checks, the
    settings, the nominal and per-sample records, their aggregates and differences."""
    box_rows = records[1:] or records
    return {
        "verdict": _verdict(records, samples, limits, confidence, hifi_label(hifi)),
        "model": hifi_label(hifi),
        "linear_loop": None if linear is None else linear.to_dict(),
        "checks": [r["check"] for r in records],
        "gains": loaded.gains.to_dict(),
        "K": loaded.K.tolist(),
        "friction": loaded.friction,
        "experiment": {
            "theta_d_deg": math.degrees(spec.theta_d),
            "duration_s": spec.duration,
            "design_dt_s": spec.dt,
            "v_max_V": spec.v_max,
        },
        "hifi": hifi.to_dict(),
        "box": box.to_spec(),
        "samples": samples,
        "seed": seed,
        "sampling": "iid uniform on the box (numpy default_rng(seed).random)",
        "limits": {} if limits is None else limits.to_dict(),
        "confidence": confidence,
        "nominal": records[0],
        "per_sample": records[1:],
        "aggregate": {
            rec: metric_summary([[r[rec][k] for k in METRIC_NAMES] for r in box_rows])
            for rec in RECORDS
        },
        "difference": _differences(records),
        "note": "design: tuner.sim.closed_loop.simulate (design model, continuous law); hifi_true: "
        "plant.hifi_sim (assumed modes, sampled law, sensors, derivative filters), metrics of the "
        "true tip angle; hifi_measured: same run, metrics of the tip angle the sensors report. "
        "All metrics by tuner.sim.metrics.step_metrics. aggregate is over the box samples (or the "
        "nominal case when samples = 0). A case fails when unstable (spectral radius of its "
        "linear sampled loop >= 1, or a non-finite record), not settled (true tip), or outside "
        "the limits.",
    }


def _check(
    name: str,
    radius: float | None,
    hf: HifiResult,
    metrics: StepMetrics,
    limits: Specification | None,
) -> dict[str, Any]:
    """One case's pass/fail (module docstring) and the reasons of a fail."""
    finite = bool(np.all(np.isfinite(hf.x)) and np.all(np.isfinite(hf.v_cmd)))
    stable = finite and (radius is None or radius < 1.0)
    settled = math.isfinite(metrics.settling_time_s)
    limits_of = {} if limits is None else limits.limits()
    bad = [
        f"{k} {getattr(metrics, k):.4g} > {v:g}"
        for k, v in limits_of.items()
        if k in METRIC_NAMES and math.isfinite(v) and not getattr(metrics, k) <= v
    ]
    spec_ok = not bad
    reasons = []
    if not stable:
        reasons.append(
            "unstable"
            + (f" (spectral radius {radius:.6f})" if radius is not None and radius >= 1 else "")
            + ("" if finite else " (record not finite)")
        )
    if not settled:
        reasons.append("not settled")
    if bad:
        reasons.append("outside the spec: " + ", ".join(bad))
    return {
        "case": name,
        "spectral_radius": radius,
        "stable": stable,
        "settled": settled,
        "within_spec": spec_ok,
        "passed": stable and settled and spec_ok,
        "reasons": reasons,
    }


def _verdict(
    records: list[dict[str, Any]],
    samples: int,
    limits: Specification | None,
    confidence: float,
    label: str,
) -> dict[str, Any]:
    checks = [r["check"] for r in records]
    failed = [c for c in checks if not c["passed"]]
    n_unst = sum(not c["stable"] for c in checks)
    n_unset = sum(not c["settled"] for c in checks)
    n_spec = sum(not c["within_spec"] for c in checks)
    k = sum(not c["passed"] for c in checks[1:])  # the box samples (not the nominal case)
    bound = violation_bound(k, samples, confidence) if samples else None
    criteria = "stable and settled" if limits is None else f"stable, {limits.describe()}"
    cases = f"nominal + {samples} iid box samples"
    bound_text = (
        f"; failure probability over the box <= {100 * bound:.3g}% at {100 * confidence:g}% "
        "confidence"
        if bound is not None
        else ""
    )
    radii = [c["spectral_radius"] for c in checks if c["spectral_radius"] is not None]
    if not failed:
        worst = f"; max spectral radius {max(radii):.6f}" if radii else ""
        line = f"PASS on the {label}: {cases}, every case {criteria}{worst}{bound_text}"
    else:
        parts = [f"{n_unst} unstable", f"{n_unset} not settled"]
        if limits is not None:
            parts.append(f"{n_spec} outside the spec")
        first = failed[0]
        line = (
            f"FAIL on the {label}: {len(failed)} of {len(checks)} cases fail "
            f"({', '.join(parts)}; required: {criteria}); first: {first['case']} "
            f"({'; '.join(first['reasons'])}){bound_text}"
        )
    return {
        "passed": not failed,
        "line": line,
        "criteria": criteria,
        "cases": len(checks),
        "failed_cases": len(failed),
        "unstable": n_unst,
        "not_settled": n_unset,
        "outside_spec": n_spec,
        "failed_samples": k,
        "yield": (samples - k) / samples if samples else None,
        "bound": bound,
        "confidence": confidence,
    }


def _fmt(v: Any, digits: str = ".3f") -> str:
    if v is None:
        return "n/a"
    if isinstance(v, str):
        return v
    return "inf" if v == math.inf else format(v, digits)


def hifi_markdown(summary: dict[str, Any]) -> str:
    """The pass/fail verdict and a table of the cases (all of them up to
    :data:`TABLE_ROWS`, else the failing ones) of a ``hifi_metrics.json`` document (the
    returned summary of :func:`validate_high_fidelity` carries it as ``markdown``)."""
    verdict = summary["verdict"]
    rows = [summary["nominal"], *summary["per_sample"]]
    shown = rows if len(rows) <= TABLE_ROWS else [r for r in rows if not r["check"]["passed"]]
    lines = [f"**{verdict['line']}**", ""]
    if verdict["yield"] is not None:
        lines += [_yield_line(verdict, summary["samples"]), ""]
    lines += [
        "| case | spectral radius | settling [s] | overshoot [%] | peak α [deg] | "
        "peak V_cmd [V] | design-model settling [s] | result |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in shown[:TABLE_ROWS]:
        m, c = r["hifi_true"], r["check"]
        result = "pass" if c["passed"] else "FAIL: " + "; ".join(c["reasons"])
        lines.append(
            f"| {r['case']} | {_fmt(c['spectral_radius'], '.6f')} | "
            f"{_fmt(m['settling_time_s'])} | {_fmt(m['overshoot_pct'], '.2f')} | "
            f"{_fmt(m['peak_tip_deflection_deg'], '.2f')} | {_fmt(m['peak_command_V'], '.2f')} | "
            f"{_fmt(r['design']['settling_time_s'])} | {result} |"
        )
    if len(shown) < len(rows):
        lines.append(
            f"\n({len(rows)} cases; {len(shown)} failing shown"
            + (f", the first {TABLE_ROWS}" if len(shown) > TABLE_ROWS else "")
            + "; every case is in hifi_metrics.json)"
        )
    agg = summary["aggregate"]["hifi_true"]
    lines += [
        "",
        f"Box samples ({agg['count']}): settled "
        f"{format_yield(round(agg['settled_fraction'] * agg['count']), agg['count'])}, worst "
        f"settling {_fmt(agg['settling_time_s']['worst'])} s, worst peak α "
        f"{_fmt(agg['peak_tip_deflection_deg']['worst'], '.2f')} deg, worst peak V_cmd "
        f"{_fmt(agg['peak_command_V']['worst'], '.2f')} V (true tip, high fidelity).",
    ]
    if "margins" in summary:
        from tuner.analysis.margin_study import margin_lines

        lines += ["", "Stability margins on the loop that runs (nominal and the same samples):"]
        lines += [f"- {line}" for line in margin_lines(summary["margins"])]
    return "\n".join(lines)


def _yield_line(verdict: dict[str, Any], samples: int) -> str:
    """The yield over the box samples and its bound, in the words of the design-model
    validation's table (:func:`tuner.analysis.montecarlo.summary_markdown`)."""
    return (
        f"Yield over the {samples} box samples ({verdict['criteria']}): "
        f"{format_yield(samples - verdict['failed_samples'], samples)} "
        f"({verdict['failed_samples']} violate); "
        f"P(violation) ≤ {100 * verdict['bound']:.3g}% at {100 * verdict['confidence']:g}% "
        "confidence (Clopper-Pearson)."
    )


def _differences(records: list[dict[str, Any]]) -> dict[str, Any]:
    """High fidelity (true tip) minus design model, per metric, over all cases."""
    out: dict[str, Any] = {}
    for key in METRIC_NAMES:
        d = np.array([r["hifi_true"][key] - r["design"][key] for r in records], dtype=float)
        d = d[np.isfinite(d)]
        out[key] = (
            {"median": float(np.median(d)), "worst_abs": float(np.max(np.abs(d)))}
            if d.size
            else {"median": math.nan, "worst_abs": math.nan}
        )
    return out
