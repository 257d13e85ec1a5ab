"""The verdicts of both certificates and their reports: ``certificate.json`` (``document``),
the markdown summary, the verdict lines and the files of the sampled-loop certificate.

No solver is imported here (nor matplotlib, until :func:`write_sampled_certificate` draws
the poles): reading a verdict does not load cvxpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plant.parameters import ACTUATOR_LIMIT_V
from plant.uncertainty import LOOP_PARAM_NAMES, UncertaintyBox
from tuner.analysis.certificate.diagnosis import CriticalMode, PairTest
from tuner.sim.closed_loop import DESIGN_MODEL_LABEL
from tuner.sim.sampled_loop import LoopModel

__all__ = [
    "STEP_SHOWN_MAX_DEG",
    "Certificate",
    "ReadingCertificate",
    "RegionOfAttraction",
    "SampledCertificate",
    "certified_step_text",
    "coverage_text",
    "diagnosis_document",
    "joint_label",
    "pairs_text",
    "sampled_verdict",
    "write_sampled_certificate",
]

STEP_SHOWN_MAX_DEG = 180.0
"""Largest certified step a summary prints as a number [deg]; beyond it, "more than 180 deg"
(the design model has no hub-angle limit, so its ellipsoid may reach thousands of degrees)."""


def certified_step_text(amplitude_deg: float) -> str:
    """The largest certified step of a region of attraction in words, said plainly to be the
    certificate's region on the design model and not a limit or a move to make on a rig
    (the rig's own angle limits and the spec decide that)."""
    if amplitude_deg <= 0:
        return "none"
    value = (
        f"{amplitude_deg:.3g} deg"
        if amplitude_deg <= STEP_SHOWN_MAX_DEG
        else f"more than {STEP_SHOWN_MAX_DEG:g} deg"
    )
    return f"{value} (the certificate's region on the design model, not a limit or a usable move)"


@dataclass(frozen=True)
class RegionOfAttraction:
    """A verified invariant ellipsoid of the clamped loop (or why there is none).

    Attributes
    ----------
    status : str
        ``certified`` or the reason there is no ellipsoid.
    amplitude_deg : float
        Largest step (deg) from rest whose initial error lies in the ellipsoid (0 if none).
    covers_step : bool
        ``amplitude_deg >= step_deg``.
    step_deg : float
        The experiment's step [deg].
    P : ndarray or None, (4, 4)
        Ellipsoid {e : e^T P e <= 1} in error-state units (rad, rad/s), level included.
    H : ndarray or None, (4,)
        The auxiliary feedback of the Hu-Lin construction [V per state unit].
    decay_rate : float
        Verified decay rate of V inside the ellipsoid [1/s].
    solver_status : str
    """

    status: str
    amplitude_deg: float
    covers_step: bool
    step_deg: float
    P: np.ndarray | None = None
    H: np.ndarray | None = None
    decay_rate: float = 0.0
    solver_status: str = ""

    def document(self) -> dict[str, Any]:
        """JSON-ready dict."""
        P, H = (None if m is None else m.tolist() for m in (self.P, self.H))
        return {
            "status": self.status,
            "amplitude_deg": self.amplitude_deg,
            "covers_step": self.covers_step,
            "step_deg": self.step_deg,
            "P": P,
            "H": H,
            "decay_rate_per_s": self.decay_rate,
            "solver_status": self.solver_status,
        }


@dataclass(frozen=True)
class Certificate:
    """Outcome of :func:`certify` (see the module docstring for what each part means).

    Attributes
    ----------
    certified : bool
        A verified common Lyapunov function with decay rate > 0 exists over the scenarios
        and the shaped-energy Hessian is positive definite in every scenario.
    message : str
        One line saying what is (not) certified and why.
    decay_rate : float
        Best verified decay rate alpha [1/s] (0 if none).
    eigen_bound : float
        min over scenarios of -max Re(eig A_cl) [1/s]: no quadratic certificate can beat it.
    P : ndarray or None, (4, 4)
        The Lyapunov matrix of the best decay rate, error-state units, scaled to
        lambda_min = 1.
    n_scenarios, n_vertices, n_samples : int
    max_real_part : ndarray, (n,)
        Largest real part of the poles of each scenario [1/s].
    unstable : list of str
        Tags of scenarios with a pole in the closed right half-plane.
    hessian_min_eig : ndarray, (n,)
        Smallest eigenvalue of the shaped-energy Hessian (39) per scenario.
    roa : RegionOfAttraction
    validation : dict
        Fresh-sample check of P (and of the ellipsoid).
    nominal : dict
        The same analysis on the nominal plant alone.
    lmi_log : list of dict
        Every LMI solve: decay rate tried, status, verified rate.
    """

    certified: bool
    message: str
    decay_rate: float
    eigen_bound: float
    P: np.ndarray | None
    n_scenarios: int
    n_vertices: int
    n_samples: int
    tags: list[str]
    max_real_part: np.ndarray
    unstable: list[str]
    hessian_min_eig: np.ndarray
    roa: RegionOfAttraction
    validation: dict[str, Any]
    nominal: dict[str, Any]
    state_scale: float
    solver: str
    time_s: float
    lmi_log: list[dict[str, Any]] = field(default_factory=list)
    poles: np.ndarray | None = None
    scenario_parameters: np.ndarray | None = None
    K: np.ndarray | None = None
    v_max: float = ACTUATOR_LIMIT_V
    nominal_roa: RegionOfAttraction | None = None
    nominal_parameters: np.ndarray | None = None

    @property
    def verdict(self) -> str:
        """The verdict line, naming the model: ``CERTIFIED on the design model (...): ...``."""
        head = "CERTIFIED" if self.certified else "NOT CERTIFIED"
        return f"{head} on the {DESIGN_MODEL_LABEL}: {self.message}"

    def document(self) -> dict[str, Any]:
        """The ``certificate.json`` document."""
        worst = int(np.argmax(self.max_real_part))
        h_worst = int(np.argmin(self.hessian_min_eig))
        return {
            "certified": self.certified,
            "model": DESIGN_MODEL_LABEL,
            "verdict": self.verdict,
            "message": self.message,
            "what_is_certified": (
                "the unsaturated loop e' = A_cl e for every matrix in the convex hull of "
                f"A_cl(p) over {self.n_scenarios} scenarios ({self.n_vertices} box vertices "
                f"+ {self.n_samples} Sobol samples); not the whole box (A_cl is not affine "
                "in the parameters): see 'validation' for fresh box samples"
            ),
            "decay_rate_per_s": self.decay_rate,
            "eigenvalue_bound_per_s": self.eigen_bound,
            "lyapunov_P": None if self.P is None else self.P.tolist(),
            "lyapunov_condition_number": None if self.P is None else float(np.linalg.cond(self.P)),
            "scenarios": {
                "count": self.n_scenarios,
                "vertices": self.n_vertices,
                "samples": self.n_samples,
                "worst_max_real_part_per_s": float(self.max_real_part[worst]),
                "worst": self.tags[worst],
                "unstable": self.unstable,
            },
            "energy_hessian_eq45": {
                "positive_definite_everywhere": bool(np.all(self.hessian_min_eig > 0)),
                "smallest_eigenvalue": float(self.hessian_min_eig[h_worst]),
                "at": self.tags[h_worst],
            },
            "region_of_attraction": self.roa.document(),
            "validation": self.validation,
            "nominal_plant_only": self.nominal,
            "state_scale_rad_per_s": self.state_scale,
            "solver": self.solver,
            "time_s": self.time_s,
            "lmi_solves": self.lmi_log,
        }

    def markdown(self) -> str:
        """A short human summary."""
        d = self.document()
        roa = self.roa
        v = self.validation
        hess_text = (
            "positive definite in every scenario"
            if np.all(self.hessian_min_eig > 0)
            else "NOT positive definite everywhere"
        )
        lines = [
            f"**{self.verdict}**",
            "",
            f"- Scenarios: {self.n_vertices} vertices + {self.n_samples} Sobol samples; "
            f"worst max Re(pole) {d['scenarios']['worst_max_real_part_per_s']:.4f} /s "
            f"({d['scenarios']['worst']}); {len(self.unstable)} unstable.",
            f"- Common quadratic Lyapunov function: decay rate {self.decay_rate:.4g} /s "
            f"(eigenvalue bound {self.eigen_bound:.4g} /s) over the convex hull of the "
            "scenarios' closed-loop matrices.",
            f"- Shaped-energy Hessian (39)/(45): smallest eigenvalue "
            f"{d['energy_hessian_eq45']['smallest_eigenvalue']:.4g} "
            f"({hess_text}).",
            f"- Region of attraction with the ±V_max clamp: {roa.status}; largest certified "
            f"step {certified_step_text(roa.amplitude_deg)} "
            f"({'covers' if roa.covers_step else 'does not cover'} the {roa.step_deg:g} deg step).",
        ]
        if v.get("samples"):
            lines.append(
                f"- Fresh box samples: {v['samples']} iid plants, {v['unstable']} unstable by "
                f"eigenvalues, {v['not_covered']} not covered by P; share of uncovered plants "
                f"<= {100 * v['not_covered_bound']:.3g}% at {100 * v['confidence']:g}% confidence."
            )
        nom = self.nominal
        lines.append(
            f"- Nominal plant alone: decay rate {nom['decay_rate_per_s']:.4g} /s, certified step "
            f"{certified_step_text(nom['roa_amplitude_deg'])}."
        )
        return "\n".join(lines)


@dataclass(frozen=True)
class ReadingCertificate:
    """The certificate of one alpha reading (one loop) of :func:`certify_sampled`.

    Attributes
    ----------
    loop : LoopModel
        The loop certified (its ``label`` names it in verdicts).
    status : str
        ``certified``, ``unstable`` (some scenario by eigenvalues), ``no_common_lyapunov``
        (the SDP is infeasible on a working set), ``not_found`` (no verified P within the
        cutting-plane / bisection budget) or ``solver_failed``.
    message : str
        One line: what holds and why.
    decay_rate : float
        Verified decay rate -ln(rho_P) rate_hz of the best P [1/s] (0 if none).
    contraction : float
        Its rho_P = max_i ||L^T A_i L^-T||_2 over the scenario set [-] (nan if none).
    eigen_radius : ndarray, (S,)
        Spectral radius of every scenario's closed loop [-].
    eigen_decay : float
        -ln(max eigen_radius) rate_hz [1/s]: no quadratic certificate can beat it (< 0:
        unstable).
    unstable : list of str
        Tags of the scenarios with spectral radius >= 1.
    P : ndarray or None, (m, m)
        Lyapunov matrix on the loop state xi (plant, filters[, held voltage]), scaled to
        lambda_min = 1.
    working_set : list of str
        The scenarios the last SDP saw (for ``no_common_lyapunov``: a subset of the scenario
        set on which no common quadratic Lyapunov function exists).
    validation : dict
        Fresh iid scenarios: unstable by eigenvalues, not covered by P, and bounds.
    lmi_log : list of dict
        Every SDP solve: target decay [1/s], working-set size, status, verified decay.
    poles : ndarray, (S, m)
        Continuous-equivalent poles ln(lambda) rate_hz of every scenario [1/s] (for plots).
    diagnosis : dict
        Why no certificate can exist, in numbers (:mod:`tuner.analysis.certificate.diagnosis`):
        the critical mode and the pair test of the slowest scenarios (empty when unstable).
    """

    loop: LoopModel
    status: str
    message: str
    decay_rate: float
    contraction: float
    eigen_radius: np.ndarray
    eigen_decay: float
    unstable: list[str]
    P: np.ndarray | None
    working_set: list[str]
    validation: dict[str, Any]
    lmi_log: list[dict[str, Any]]
    poles: np.ndarray
    diagnosis: dict[str, Any] = field(default_factory=dict)

    @property
    def certified(self) -> bool:
        """A verified common quadratic Lyapunov function with decay > 0 exists."""
        return self.status == "certified"

    def document(self, tags: list[str]) -> dict[str, Any]:
        """JSON-ready dict (``tags`` of the scenario set, for the worst scenario)."""
        worst = int(np.argmax(self.eigen_radius))
        return {
            "loop": self.loop.to_dict(),
            "label": self.loop.label,
            "status": self.status,
            "certified": self.certified,
            "message": self.message,
            "decay_rate_per_s": self.decay_rate,
            "contraction_per_sample": None if math.isnan(self.contraction) else self.contraction,
            "eigenvalue_bound_per_s": self.eigen_decay,
            "max_spectral_radius": float(self.eigen_radius[worst]),
            "worst": tags[worst],
            "unstable": self.unstable,
            "lyapunov_P": None if self.P is None else self.P.tolist(),
            "lyapunov_condition_number": None if self.P is None else float(np.linalg.cond(self.P)),
            "working_set": self.working_set,
            "validation": self.validation,
            "lmi_solves": self.lmi_log,
            "diagnosis": self.diagnosis,
        }


@dataclass(frozen=True)
class SampledCertificate:
    """Outcome of :func:`certify_sampled`: every reading's certificate.

    The gains are certified only if every alpha reading is (each its own loop).

    Attributes
    ----------
    certified : bool
        Every reading is certified.
    verdict : str
        One line naming each loop (``loop.label``) and its decay rate or why it is not
        certified, and what was covered.
    readings : tuple of ReadingCertificate
    tags : list of str
        Scenario tags (vertices, then samples).
    n_vertices, n_samples : int
    box : dict
        The box (:meth:`UncertaintyBox.to_spec`) and the order of a vertex tag's bits.
    K : ndarray, (4,)
    solver : str
    time_s : float
        Wall time [s].
    coverage : str
        What was checked, in words (vertices, samples, dimensions).
    """

    certified: bool
    verdict: str
    readings: tuple[ReadingCertificate, ...]
    tags: list[str]
    n_vertices: int
    n_samples: int
    box: dict[str, Any]
    K: np.ndarray
    solver: str
    time_s: float
    coverage: str = ""

    @property
    def decay_rate(self) -> float:
        """The smallest verified decay rate over the readings [1/s] (0 if any has none)."""
        return min(r.decay_rate for r in self.readings)

    def document(self) -> dict[str, Any]:
        """The ``certificate.json`` document."""
        return {
            "model": "sampled",
            "certified": self.certified,
            "verdict": self.verdict,
            "what_is_certified": (
                "per alpha reading, the unsaturated sampled loop xi_(k+1) = A_cl xi_k for every "
                f"matrix in the convex hull of A_cl(p) over {len(self.tags)} scenarios "
                f"({self.n_vertices} box vertices + {self.n_samples} Sobol samples), by a "
                "common quadratic Lyapunov function verified on every one of them; not the "
                "whole box (A_cl is not affine in the parameters): see each reading's "
                "'validation' for fresh iid scenarios; not the clamped loop"
            ),
            "decay_rate_per_s": self.decay_rate,
            "K": self.K.tolist(),
            "scenarios": {
                "count": len(self.tags),
                "vertices": self.n_vertices,
                "samples": self.n_samples,
                "box": self.box,
            },
            "readings": {r.loop.alpha_source: r.document(self.tags) for r in self.readings},
            "solver": self.solver,
            "time_s": self.time_s,
        }

    def markdown(self) -> str:
        """A short human summary: the verdict, then one table row per reading."""
        lines = [
            f"**{self.verdict}**",
            "",
            "| alpha reading | scenarios | unstable | max spectral radius | eigenvalue bound "
            "[1/s] | certified decay [1/s] | SDP working set | fresh iid: unstable / not "
            "covered |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in self.readings:
            v = r.validation
            fresh = (
                f"{v['unstable']} / {v['not_covered'] if r.P is not None else '- (no P)'} of "
                f"{v['samples']}"
                if v.get("samples")
                else "-"
            )
            lines.append(
                f"| {r.loop.alpha_source} | {len(self.tags)} | {len(r.unstable)} | "
                f"{float(np.max(r.eigen_radius)):.6f} | {r.eigen_decay:.4g} | "
                f"{r.decay_rate:.4g} | {len(r.working_set)} | {fresh} |"
            )
        lines.append("")
        for r in self.readings:
            lines.append(f"- {r.loop.alpha_source}: {r.message}.")
            v = r.validation
            if v.get("samples") and r.P is not None:
                lines.append(
                    f"  Fresh iid scenarios: share not covered by P <= "
                    f"{100 * v['not_covered_bound']:.3g}% at {100 * v['confidence']:g}% "
                    "confidence."
                )
        lines.append(
            f"- Scenarios: {self.coverage} (the ±V_max clamp is not covered); "
            f"{self.time_s:.1f} s ({self.solver})."
        )
        return "\n".join(lines)


def joint_label(loops: list[LoopModel]) -> str:
    """One name for several readings of a loop: the labels' common head, then each tail,
    e.g. '... derivative filters, alpha from the strain gauge and alpha from the tip angle'."""
    labels = [lp.label for lp in loops]
    if len(set(labels)) == 1:
        return labels[0]
    n = 0
    while all(len(lb) > n for lb in labels) and len({lb[n] for lb in labels}) == 1:
        n += 1
    cut = labels[0][:n].rfind(", ")
    if cut < 0:
        return " and ".join(labels)
    return f"{labels[0][:cut]}, " + " and ".join(lb[cut + 2 :] for lb in labels)


def coverage_text(box: UncertaintyBox, n_vert: int, n_samples: int) -> str:
    loop_dims = [iv.name for iv in box.intervals if iv.name in LOOP_PARAM_NAMES]
    incl = f", {' and '.join(loop_dims)} included" if loop_dims else ""
    return (
        f"{n_vert} box vertices (all {box.dimension} dimensions{incl}) + {n_samples} Sobol "
        "samples; unsaturated loop"
    )


def pairs_text(pairs: PairTest, mode: CriticalMode) -> str:
    """'26 of the 28 pairs of the 8 slowest scenarios admit none (e.g. ... at 75.1 Hz and
    ... at 68.2 Hz)'."""
    i, j = pairs.failed[0]
    f = mode.scenario_freq_hz
    return (
        f"{len(pairs.failed)} of the {pairs.pairs} pairs of the {len(pairs.scenarios)} slowest "
        f"scenarios admit none (e.g. the mode at {f[i]:.2f} Hz and at {f[j]:.2f} Hz)"
    )


def diagnosis_document(mode: CriticalMode, pairs: PairTest, tags: list[str]) -> dict[str, Any]:
    """The ``diagnosis`` block of a reading in ``certificate.json`` (``tags``: the scenario
    set's)."""
    f = mode.scenario_freq_hz

    def named(i: int) -> dict[str, Any]:
        return {"scenario": tags[i], "mode_freq_hz": float(f[i])}

    return {
        "critical_mode": {**mode.document(), "slowest_scenario": tags[mode.worst]},
        "pair_test": {
            "what": "pairs of the slowest scenarios without a common P > 0, A_i^T P A_i <= "
            "rho^2 P (a necessary condition of the certificate)",
            "target_contraction": pairs.log[0]["target_contraction"] if pairs.log else None,
            "scenarios": [named(i) for i in pairs.scenarios],
            "pairs": pairs.pairs,
            "failed": [[named(i), named(j)] for i, j in pairs.failed],
            "undecided": [[named(i), named(j)] for i, j in pairs.undecided],
        },
    }


def sampled_verdict(readings: tuple[ReadingCertificate, ...], covered: str) -> str:
    """The verdict line: the loops' joint name, each reading's decay rate or reason, and
    what was checked (``covered``)."""
    joint = joint_label([r.loop for r in readings])
    if all(r.certified for r in readings):
        rates = ", ".join(f"{r.loop.alpha_source} {r.decay_rate:.4g}" for r in readings)
        return (
            f"CERTIFIED on the {joint}: decay >= {min(r.decay_rate for r in readings):.4g} "
            f"1/s ({rates} 1/s; a common quadratic Lyapunov function per reading, verified "
            f"on {covered})"
        )
    messages = [r.message for r in readings]
    if len(readings) > 1 and len(set(messages)) == 1:
        reasons = f"{'both' if len(readings) == 2 else 'all'} readings: {messages[0]}"
    else:
        reasons = "; ".join(f"{r.loop.alpha_source}: {r.message}" for r in readings)
    return f"NOT CERTIFIED on the {joint}: {reasons} (checked: {covered})"


def write_sampled_certificate(cert: SampledCertificate, out: Path) -> list[str]:
    """Write ``certificate.json``, ``certificate.md`` and ``certificate_poles.png``."""
    from plant._io import atomic_write_json, atomic_write_text
    from tuner.plots.certificate import plot_sampled_poles
    from tuner.plots.common import save_figure

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "certificate.json", cert.document())
    atomic_write_text(
        out / "certificate.md", "# Robustness certificate\n\n" + cert.markdown() + "\n"
    )
    save_figure(plot_sampled_poles(cert), out / "certificate_poles.png")
    return ["certificate.json", "certificate.md", "certificate_poles.png"]
