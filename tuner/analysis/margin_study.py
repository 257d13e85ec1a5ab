"""Worst stability margins over scenario sets and the uncertainty box (docs/margins.md).

:func:`margin_study` computes the margins of :mod:`tuner.sim.margins` for a gain row
on every scenario of some sets (e.g. the hold-out samples and the box corners), for both
alpha readings, finds the worst of each margin with its plant, and searches the box locally
from the worst samples (:func:`tuner.sim.margin_search.worst_case_search`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plant.errors import ConfigError
from plant.resources import require_memory
from plant.uncertainty import Scenario, UncertaintyBox
from tuner.control.gains_format import disk_guarantee
from tuner.sim.margin_search import scenario_parameters, worst_case_search
from tuner.sim.margins import (
    DELAY_MAX_SAMPLES,
    METRICS,
    LoopMargins,
    _chunked,
    _disk,
    _gain,
    _modal,
    frequency_grid,
    frequency_response,
    loop_margins,
)
from tuner.sim.sampled_loop import (
    ALPHA_SOURCES,
    LoopModel,
    closed_loop_matrices,
    discretise,
    discretise_sets,
)

__all__ = [
    "MARGINS_BYTES_PER_SCENARIO",
    "SEARCH_METRICS",
    "MarginStudy",
    "margin_cell",
    "margin_lines",
    "margin_study",
    "margin_summary",
    "mode_damping",
    "require_margin_memory",
    "write_margins",
]

SEARCH_METRICS: tuple[str, ...] = ("disk", "delay_s")
"""The margins :func:`margin_study` searches the box for."""
MARGINS_BYTES_PER_SCENARIO = 320 * 1024
"""Memory of :func:`margin_study` per scenario (sample or corner) [bytes]. Measured once as
the peak RSS of ``cltune margins --no-corners --no-search`` on the default tune's gains: 259
MiB at 200 samples, 774 MiB at 2000, 1.85 GiB at 6000 (286 KiB per scenario: its frequency
grid and response and the discretised plants of a reading); rounded up to 320 KiB."""


def require_margin_memory(samples: int, corners: int) -> None:
    """Refuse, before any sampling, a margin study of ``samples`` box samples and ``corners``
    corners that cannot fit in memory (:data:`MARGINS_BYTES_PER_SCENARIO`); the message
    names ``samples``."""
    require_memory(
        "samples",
        (float(samples) + corners) * MARGINS_BYTES_PER_SCENARIO,
        f"the margins of {samples} box samples and {corners} corners",
    )


# --------------------------------------------------------------------------- the study
ROWS: dict[str, str] = {
    "disk": "disk margin α (balanced)",
    "modulus": "modulus margin (least distance of L to -1)",
    "gain_lower": "lower gain margin",
    "gain_upper": "upper gain margin",
    "phase_deg": "phase margin",
    "delay_s": "delay margin",
}
"""Row names of the margins table, per metric of :data:`METRICS`."""

CURVE_POINTS = 2000
"""Frequencies of the common grid of the disk-margin envelope (0.05 Hz to Nyquist)."""


@dataclass(frozen=True)
class MarginStudy:
    """Margins of one gain row over scenario sets, both alpha readings.

    Attributes
    ----------
    K : ndarray (4,)
    labels : dict
        Per reading: the loop's :attr:`LoopModel.label` (named in every verdict line).
    margins : dict
        ``{reading: LoopMargins}`` of every scenario, the sets one after the other.
    set_names : list
        (set name, index in the set) of each of those scenarios.
    counts : dict
        Scenarios per set.
    worst : dict
        ``{reading: {metric: {"value", "set", "index", "freq_hz", "parameters"}}}`` (set,
        index and parameters None when no scenario has that margin: no crossing, or a delay
        margin beyond the scan).
    search : dict
        ``{reading: {metric: worst_case_search result}}`` (empty when not searched).
    curves : dict
        Per reading, what the figures draw: ``w`` [rad/s] and ``L``, (S, n), every set's
        scenarios in order, each on its :func:`frequency_grid`; ``f_hz`` (n',) [Hz] with
        ``disk_worst`` and ``disk_median`` (n',) over the scenarios; ``worst`` (the row of
        the worst disk margin) and ``worst_L``, its L on a dense grid; ``mode_bands_hz``
        (N, 2), each link mode's range [Hz].
    dt : float
        Loop period [s].
    elapsed_s : float
    """

    K: np.ndarray
    labels: dict[str, str]
    margins: dict[str, LoopMargins]
    set_names: list[tuple[str, int]]
    counts: dict[str, int]
    worst: dict[str, dict[str, dict[str, Any]]]
    search: dict[str, dict[str, dict[str, Any]]]
    curves: dict[str, dict[str, Any]]
    dt: float
    elapsed_s: float
    poles: dict[str, dict[str, Any]] = field(default_factory=dict)

    def document(self) -> dict[str, Any]:
        """Everything but the curves, as plain data (margins.json)."""
        return {
            "K": self.K.tolist(),
            "convention": "loop broken at the plant input (applied voltage), unsaturated, "
            "negative feedback: closed loop 1 / (1 + L); docs/margins.md",
            "models": self.labels,
            "scenarios": self.counts,
            "delay_scan_limit_samples": DELAY_MAX_SAMPLES,
            "worst": self.worst,
            "worst_case_search": self.search,
            "worst_plant_poles": self.poles,
            "elapsed_s": self.elapsed_s,
        }

    def markdown(self) -> str:
        """The table per reading (worst over the sets, where, and the box search)."""
        sets = ", ".join(f"{name} {n}" for name, n in self.counts.items())
        lines = [f"Stability margins of K = {np.round(self.K, 6).tolist()} over {sets}."]
        for src, label in self.labels.items():
            lines += [
                "",
                f"### {src} reading: {label}",
                "",
                "| margin | worst | where | at | worst-case search |",
                "|---|---|---|---|---|",
            ]
            for metric in METRICS:
                w = self.worst[src][metric]
                found = self.search.get(src, {}).get(metric)
                lines.append(
                    f"| {ROWS[metric]} | {_show(metric, w['value'], self.dt)} | "
                    f"{_where(metric, w)} | {_hz(w['freq_hz'])} | "
                    + (_show(metric, found["value"], self.dt) if found else "-")
                    + " |"
                )
            if src in self.poles:
                lines += ["", *_poles_table(self.poles[src])]
        return "\n".join(lines)

    def verdicts(self) -> list[str]:
        """One line per reading naming the model: the worst disk, modulus and delay margins."""
        out = []
        for src, label in self.labels.items():
            w = self.worst[src]
            found = self.search.get(src, {})
            disk, delay = (
                min([w[k]["value"], *([found[k]["value"]] if k in found else [])])
                for k in ("disk", "delay_s")
            )
            out.append(
                f"margins on the {label}: worst disk margin {_show('disk', disk, self.dt)}, "
                f"modulus margin {w['modulus']['value']:.3f}, delay margin "
                f"{_show('delay_s', delay, self.dt)} (sets and box search)"
            )
        return out


def _where(metric: str, w: dict[str, Any]) -> str:
    """Set and index of the worst scenario; '-' when no scenario has the margin (no
    crossing, or a delay margin beyond the scan: ``set`` None)."""
    return "-" if w["set"] is None else f"{w['set']} #{w['index']}"


def _hz(f: float) -> str:
    return f"{f:.2f} Hz" if math.isfinite(f) else "-"


def _show(metric: str, v: float, dt: float) -> str:
    """A margin for the table, with its unit."""
    if metric == "disk":
        db, deg = disk_guarantee(v)
        return f"{v:.3f} (±{db:.2f} dB, ±{deg:.1f} deg)"
    if metric in ("gain_lower", "gain_upper"):
        if v == 0 or not math.isfinite(v):
            return "none" if v == 0 or v == math.inf else "-"
        return f"{v:.3f} ({20 * math.log10(v):+.2f} dB)"
    if metric == "phase_deg":
        return f"{v:.1f} deg" if math.isfinite(v) else "none (|L| never 1)"
    if metric == "delay_s":
        if not math.isfinite(v):
            return f"> {DELAY_MAX_SAMPLES * dt * 1e3:g} ms (> {DELAY_MAX_SAMPLES:g} samples)"
        return f"{v * 1e3:.3f} ms ({v / dt:.3f} samples)"
    return f"{v:.3f}"


def _freq_of(m: LoopMargins, metric: str, i: int) -> float:
    attr = {
        "disk": "disk_freq_hz",
        "modulus": "modulus_freq_hz",
        "gain_lower": "gain_lower_freq_hz",
        "gain_upper": "gain_upper_freq_hz",
        "phase_deg": "phase_freq_hz",
    }.get(metric)
    return float(getattr(m, attr)[i]) if attr else math.nan


def _mode_bands(plants: Any) -> np.ndarray:
    """Frequency range [Hz] of each flexible mode over the scenarios, (N, 2)."""
    nx = 2 * plants.loop.n_modes + 2
    s = np.log(np.linalg.eigvals(plants.F[:, :nx, :nx]).astype(complex)) / plants.loop.dt
    f = np.sort(np.where(s.imag > 0, np.abs(s), np.nan), axis=1)[:, : plants.loop.n_modes]
    return np.column_stack([np.nanmin(f, 0), np.nanmax(f, 0)]) / (2 * np.pi)


def _curves(K: np.ndarray, plants: Any, worst: int, w: np.ndarray, L: np.ndarray) -> dict:
    """What the figures draw (:attr:`MarginStudy.curves`); (w, L) on each plant's grid."""
    model = _modal(K, plants)
    f_hz = np.logspace(np.log10(0.05), np.log10(0.5 / plants.loop.dt), CURVE_POINTS)
    dm = np.empty((2, f_hz.size))
    for a in range(0, f_hz.size, 500):  # the envelope, in blocks of frequencies
        d = _disk(_chunked(model, 2 * np.pi * f_hz[a : a + 500]))
        dm[:, a : a + 500] = d.min(0), np.median(d, 0)
    one = plants.subset([worst])
    w1 = np.sort(np.concatenate([frequency_grid(one, 20000)[0], w[worst]]))
    return {
        "w": w,
        "L": L,
        "f_hz": f_hz,
        "disk_worst": dm[0],
        "disk_median": dm[1],
        "worst": worst,
        "worst_L": frequency_response(K, one, w1)[0],
        "mode_bands_hz": _mode_bands(plants),
    }


def margin_study(
    K: Any,
    loop: LoopModel,
    sets: dict[str, list[Scenario]],
    box: UncertaintyBox,
    *,
    search: bool = True,
    progress: Callable[[str], None] = lambda _: None,
) -> MarginStudy:
    """The margins of ``K`` on ``loop`` for every scenario of ``sets`` (non-empty lists),
    gauge and tip reading, the worst of each with its plant and, with ``search``, a
    :func:`worst_case_search` of the disk and delay margins from the 3 worst scenarios."""
    t0 = time.perf_counter()
    K = _gain(K)
    sets = {name: sc for name, sc in sets.items() if sc}
    if not sets:
        raise ConfigError("sets: expected at least one non-empty scenario set")
    every = [s for sc in sets.values() for s in sc]
    names = [(name, i) for name, sc in sets.items() for i in range(len(sc))]
    out: dict[str, LoopMargins] = {}
    worst: dict[str, dict[str, dict[str, Any]]] = {}
    found: dict[str, dict[str, dict[str, Any]]] = {}
    curves: dict[str, dict[str, Any]] = {}
    poles: dict[str, dict[str, Any]] = {}
    labels = {src: loop.reading(src).label for src in ALPHA_SOURCES}
    for src in ALPHA_SOURCES:
        lp = loop.reading(src)
        progress(f"margins: {len(every)} scenarios, {src} reading")
        plants = discretise(every, lp)
        w = frequency_grid(plants)
        L = frequency_response(K, plants, w)
        m = out[src] = loop_margins(K, plants, response=(w, L))
        worst[src] = {}
        for metric in METRICS:
            i = m.worst(metric)
            v = float(getattr(m, metric)[i])
            has = math.isfinite(v) and not (metric == "gain_lower" and v == 0)
            worst[src][metric] = {
                "value": v,
                "set": names[i][0] if has else None,
                "index": names[i][1] if has else None,
                "freq_hz": _freq_of(m, metric, i),
                "parameters": scenario_parameters(box, every[i]) if has else None,
                **(
                    {"gain_db": float(m.disk_gain_db[i]), "phase_deg": float(m.disk_phase_deg[i])}
                    if metric == "disk"
                    else {}
                ),
            }
        if search:
            found[src] = {}
            for metric in SEARCH_METRICS:
                values = getattr(m, metric)
                if not np.isfinite(values).any():
                    continue  # beyond the scan: nothing to search for
                starts = [every[i] for i in np.argsort(values)[:3]]
                progress(f"margins: worst-case search of the {src} {ROWS[metric]}")
                found[src][metric] = worst_case_search(K, box, lp, starts, metric=metric)
        curves[src] = _curves(K, plants, m.worst("disk"), w, L)
        i = m.worst("disk")
        poles[src] = {
            "where": f"{names[i][0]} #{names[i][1]}",
            "modes": mode_damping(K, plants.subset([i])),
        }
    return MarginStudy(
        K=K,
        labels=labels,
        margins=out,
        set_names=names,
        counts={name: len(sc) for name, sc in sets.items()},
        worst=worst,
        search=found,
        curves=curves,
        dt=loop.dt,
        elapsed_s=time.perf_counter() - t0,
        poles=poles,
    )


# --------------------------------------------------------------------------- poles
def _damping_pct(s: complex) -> float:
    return float(-100 * s.real / abs(s)) if s else 100.0


def mode_damping(K: Any, plant: Any) -> list[dict[str, Any]]:
    """The closed-loop pole of each flexible link mode of the one scenario ``plant``
    (SampledPlants of size 1), from the discrete poles z as s = ln(z) / T: per mode (by its
    open-loop frequency) the open-loop and closed-loop natural frequency [Hz] and damping
    ratio [%], and |z|. Each mode takes the closed-loop pole (upper half plane) nearest in s
    to its open-loop pole, one pole per mode; a last row ``slowest`` is the closed-loop pole
    of largest |z| (whatever it belongs to)."""
    K = _gain(K)
    T, N = plant.loop.dt, plant.loop.n_modes
    nx = 2 * N + 2
    ol = np.log(np.linalg.eigvals(plant.F[0, :nx, :nx]).astype(complex)) / T
    ol = sorted((s for s in ol if s.imag > 0), key=abs)[:N]
    z = np.linalg.eigvals(closed_loop_matrices(K, plant)[0]).astype(complex)
    cl = np.log(z) / T
    free = [j for j in range(z.size) if cl[j].imag > 0]
    rows = []
    for k, s0 in enumerate(ol):
        j = min(free, key=lambda j: abs(cl[j] - s0))
        free.remove(j)
        rows.append(
            {
                "mode": k + 1,
                "open_loop_hz": float(abs(s0) / (2 * np.pi)),
                "open_loop_damping_pct": _damping_pct(s0),
                "closed_loop_hz": float(abs(cl[j]) / (2 * np.pi)),
                "closed_loop_damping_pct": _damping_pct(cl[j]),
                "z_abs": float(abs(z[j])),
            }
        )
    j = int(np.argmax(np.abs(z)))
    rows.append(
        {
            "mode": "slowest",
            "open_loop_hz": None,
            "open_loop_damping_pct": None,
            "closed_loop_hz": float(abs(cl[j]) / (2 * np.pi)),
            "closed_loop_damping_pct": _damping_pct(cl[j]),
            "z_abs": float(abs(z[j])),
        }
    )
    return rows


def _poles_table(poles: dict[str, Any]) -> list[str]:
    """The closed-loop damping of each flexible mode at the worst-disk-margin plant."""
    lines = [
        f"Closed-loop poles at the worst disk-margin plant ({poles['where']}), s = ln(z) / T:",
        "",
        "| mode | open loop | closed loop | \\|z\\| |",
        "|---|---|---|---|",
    ]
    for r in poles["modes"]:
        ol = (
            "-"
            if r["open_loop_hz"] is None
            else f"{r['open_loop_hz']:.2f} Hz, ζ {r['open_loop_damping_pct']:.2f} %"
        )
        lines.append(
            f"| {r['mode']} | {ol} | {r['closed_loop_hz']:.2f} Hz, "
            f"ζ {r['closed_loop_damping_pct']:.3f} % | {r['z_abs']:.6f} |"
        )
    return lines


# --------------------------------------------------------------------------- summaries
def margin_summary(
    K: Any,
    cfg: Any,
    sets: dict[str, list[Scenario]] | None = None,
    *,
    plants: dict[str, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """The worst balanced disk margin and worst delay margin of ``K`` on the loop that runs
    (``cfg.loop``, gauge and tip readings) over the scenario ``sets``, and whether they meet
    ``cfg``'s ``[spec]`` margins: the ship check's reading
    (:func:`tuner.tuning.margin_terms.margin_record` without the box search, fast where a
    scenario is far from a limit, exact for the worst), with ``models`` (the loop of each
    reading), ``met`` and ``elapsed_s``. What ``validate``, ``robustness`` and ``pareto``
    report next to their step metrics; JSON-ready. ``plants``: the sets already
    discretised (:func:`tuner.sim.sampled_loop.discretise_sets` of ``cfg.loop``) instead."""
    from tuner.tuning.margin_terms import margin_record

    t0 = time.perf_counter()
    if plants is None:
        plants = discretise_sets(cfg.loop, sets or {})
    if not plants:
        raise ConfigError("sets: expected at least one non-empty scenario set")
    doc = margin_record(K, cfg, plants, search=False)
    return {
        "models": {src: cfg.loop.reading(src).label for src in ALPHA_SOURCES},
        **doc,
        "met": doc["verdict"] == "pass",
        "dt": cfg.loop.dt,
        "elapsed_s": time.perf_counter() - t0,
    }


def margin_lines(doc: dict[str, Any]) -> list[str]:
    """One line per reading of a :func:`margin_summary`: the worst disk margin (±dB, ±deg)
    and delay margin, where, against the spec's margins."""
    sets = ", ".join(f"{name} {n}" for name, n in doc["sets"].items())
    spec = f"disk >= {doc['disk_margin_min']:g}, delay >= {doc['delay_margin_s_min'] * 1e3:g} ms"
    out = []
    for src, label in doc["models"].items():
        w = doc["worst"][src]
        disk, delay = w["disk"]["value"], w["delay_s"]["value"]
        text = (
            f"unstable at {w['disk']['where']}: no margin"
            if disk == 0
            else f"disk margin {_show('disk', disk, doc['dt'])} at {w['disk']['where']}, "
            f"delay margin {_show('delay_s', math.inf if delay is None else delay, doc['dt'])}"
            + (f" at {w['delay_s']['where']}" if delay is not None else "")
        )
        out.append(f"margins on the {label} ({sets}): worst {text}")
    verdict = "met" if doc["met"] else "NOT met: " + "; ".join(doc["violations"])
    out.append(f"spec margins ({spec}): {verdict}")
    return out


def margin_cell(doc: dict[str, Any]) -> str:
    """A :func:`margin_summary` in a table cell: the worst disk margin and delay margin over
    both readings and whether they meet the spec ('unstable: none' when a loop is)."""
    disk = min(w["disk"]["value"] for w in doc["worst"].values())
    delays = [w["delay_s"]["value"] for w in doc["worst"].values()]
    delay = min((math.inf if v is None else v) for v in delays)
    if disk == 0:
        return "unstable: none"
    return (
        f"{_show('disk', disk, doc['dt'])}, {_show('delay_s', delay, doc['dt'])} "
        f"({'met' if doc['met'] else 'not met'})"
    )


def write_margins(study: MarginStudy, out: Any) -> list[str]:
    """Write ``margins.json``, ``margins.md``, ``margins_nyquist.png`` and
    ``margins_disk.png`` into the folder ``out``; returns the names."""
    from plant._io import atomic_write_json, atomic_write_text
    from tuner.plots.common import save_figure
    from tuner.plots.margins import plot_disk_envelope, plot_nyquist

    atomic_write_json(out / "margins.json", study.document())
    atomic_write_text(out / "margins.md", "# Stability margins\n\n" + study.markdown() + "\n")
    save_figure(plot_nyquist(study), out / "margins_nyquist.png")
    save_figure(plot_disk_envelope(study), out / "margins_disk.png")
    return ["margins.json", "margins.md", "margins_nyquist.png", "margins_disk.png"]
