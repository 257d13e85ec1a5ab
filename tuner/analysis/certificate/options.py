"""The settings of both certificates (:class:`CertificateOptions` for the design model,
:class:`SampledCertificateOptions` for the sampled loop) and their defaults.

No solver is imported here: the options are checked on construction (the
``certificate.*`` field names of the study file's ``[certificate]`` table) and read by
:mod:`tuner.analysis.certificate.design` and :mod:`tuner.analysis.certificate.sampled`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from plant.errors import ConfigError
from plant.resources import require_memory
from plant.validation import choice, positive, probability, whole
from tuner.analysis import defaults
from tuner.analysis.montecarlo import DEFAULT_CONFIDENCE
from tuner.sim.sampled_loop import ALPHA_SOURCES

__all__ = [
    "CERTIFY_BYTES_PER_SCENARIO",
    "DEFAULT_SAMPLES",
    "DEFAULT_SEED",
    "DEFAULT_VALIDATION_SAMPLES",
    "DEFAULT_VALIDATION_SEED",
    "MODELS",
    "SOLVERS",
    "CertificateOptions",
    "Progress",
    "SampledCertificateOptions",
    "ScenarioOptions",
]

MODELS = defaults.CERTIFY_MODELS
SOLVERS = defaults.SDP_SOLVERS
DEFAULT_SAMPLES = defaults.CERTIFICATE_SAMPLES
DEFAULT_SEED = defaults.CERTIFICATE_SEED
DEFAULT_VALIDATION_SAMPLES = defaults.CERTIFICATE_VALIDATION_SAMPLES
DEFAULT_VALIDATION_SEED = defaults.CERTIFICATE_VALIDATION_SEED
CERTIFY_BYTES_PER_SCENARIO = 8192
"""Memory of a certificate per scenario, Sobol or fresh validation sample [bytes].

Measured once as the peak RSS of ``cltune certify`` (sampled loop, default two readings) on
the paper's gains: 172 MiB at 64 and at 512 Sobol samples, 279 MiB at 16384 (7.1 KB per
scenario: its closed loops and the SDP rows), and 810 MiB against 190 MiB for 100000 fresh
validation samples against none (6.5 KB each); rounded up to 8 KiB."""
Progress = Callable[[str], None]
"""A progress callback: one line of text per call."""


@dataclass(frozen=True, kw_only=True)
class ScenarioOptions:
    """The settings both certificates share: the scenario set, the SDP solver and the check
    on fresh iid scenarios afterwards (documented in :class:`CertificateOptions` and
    :class:`SampledCertificateOptions`)."""

    samples: int = DEFAULT_SAMPLES
    seed: int = DEFAULT_SEED
    vertices: bool = True
    solver: str = SOLVERS[0]
    validation_samples: int = DEFAULT_VALIDATION_SAMPLES
    validation_seed: int = DEFAULT_VALIDATION_SEED
    confidence: float = DEFAULT_CONFIDENCE

    def __post_init__(self) -> None:
        for name in ("samples", "seed", "validation_samples", "validation_seed"):
            self._set(name, whole(f"certificate.{name}", getattr(self, name), lo=0))
        choice("certificate.solver", self.solver, SOLVERS)
        self._set("confidence", probability("certificate.confidence", self.confidence))
        if not self.vertices and self.samples == 0:
            raise ConfigError(
                "certificate: no scenarios (vertices off and samples = 0); "
                "enable vertices or give samples >= 1"
            )

    def require_memory(self) -> None:
        """Refuse, before any sampling, a scenario set and a fresh validation set that cannot
        fit in memory (:data:`CERTIFY_BYTES_PER_SCENARIO`; ``certificate.samples`` is named,
        or ``certificate.validation_samples`` when that is the larger)."""
        big = "samples" if self.samples >= self.validation_samples else "validation_samples"
        require_memory(
            f"certificate.{big}",
            float(self.samples + self.validation_samples) * CERTIFY_BYTES_PER_SCENARIO,
            f"a certificate over {self.samples} Sobol samples and {self.validation_samples} "
            "fresh validation samples",
        )

    def _set(self, name: str, value: Any) -> None:
        """Store a checked value in its canonical type (the options are frozen)."""
        object.__setattr__(self, name, value)

    def _check_bisection(self, rate_rtol: float, *budgets: str) -> None:
        """``rate_rtol`` in (0, 1) and the whole-number ``budgets`` (field names) >= 1."""
        self._set("rate_rtol", probability("certificate.rate_rtol", rate_rtol))
        for name in budgets:
            self._set(name, whole(f"certificate.{name}", getattr(self, name), lo=1))


@dataclass(frozen=True, kw_only=True)
class CertificateOptions(ScenarioOptions):
    """Settings of :func:`certify`.

    Attributes
    ----------
    samples : int
        Scrambled-Sobol scenarios in addition to the vertices (>= 0).
    seed : int
        Seed of those samples.
    vertices : bool
        Include the box's 2^d vertices.
    solver : str
        ``CLARABEL`` (default) or ``SCS``.
    validation_samples : int
        Fresh iid plants of the box checked against the certificate's P afterwards (>= 0).
    validation_seed : int
    confidence : float
        Confidence of the bound on the share of uncovered plants, in (0, 1).
    rate_rtol : float
        Relative width at which the bisection on the decay rate stops.
    max_bisections : int
    roa_decay : float
        Decay rate beta the invariant ellipsoid must guarantee [1/s] (> 0 makes the
        inequalities strict).
    """

    rate_rtol: float = 1e-3
    max_bisections: int = 40
    roa_decay: float = defaults.ROA_DECAY

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_bisection(self.rate_rtol, "max_bisections")
        self._set("roa_decay", positive("certificate.roa_decay", self.roa_decay))


@dataclass(frozen=True, kw_only=True)
class SampledCertificateOptions(ScenarioOptions):
    """Settings of :func:`certify_sampled` (the module docstring, "The sampled loop").

    Attributes
    ----------
    samples : int
        Scrambled-Sobol scenarios in addition to the vertices (>= 0, default 256).
    seed : int
        Seed of those samples (>= 0).
    vertices : bool
        Include the box's 2^d vertices (every dimension, the loop quantities included).
    solver : str
        ``CLARABEL`` (default) or ``SCS``.
    validation_samples : int
        Fresh iid scenarios of the box checked against each reading's P (>= 0).
    validation_seed : int
        Seed of those (>= 0).
    confidence : float
        Confidence of the Clopper-Pearson bounds on the fresh samples, in (0, 1).
    rate_rtol : float
        Relative width of the decay-rate bracket at which the bisection stops, in (0, 1).
    max_bisections : int
        Most bisection steps per reading (>= 1).
    working_set : int
        Scenarios (largest spectral radius first) the first SDP of a reading sees (>= 1).
    cuts_per_round : int
        Worst violators of the last P added to the working set per round (>= 1).
    max_rounds : int
        Most cutting-plane rounds per SDP decision (>= 1).
    readings : tuple of str
        The alpha readings certified, each its own loop (default both: gauge and tip).
    """

    rate_rtol: float = 0.01
    max_bisections: int = 20
    working_set: int = 8
    cuts_per_round: int = 8
    max_rounds: int = 30
    readings: tuple[str, ...] = ALPHA_SOURCES

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_bisection(
            self.rate_rtol, "max_bisections", "working_set", "cuts_per_round", "max_rounds"
        )
        if not isinstance(self.vertices, bool):
            raise ConfigError(
                f"certificate.vertices: expected true or false, got {self.vertices!r}"
            )
        readings = self.readings
        if isinstance(readings, str) or not isinstance(readings, tuple | list):
            raise ConfigError(
                f"certificate.readings: expected a list of {', '.join(ALPHA_SOURCES)}, "
                f"got {readings!r}"
            )
        if (
            not readings
            or len(set(readings)) != len(readings)
            or any(r not in ALPHA_SOURCES for r in readings)
        ):
            raise ConfigError(
                f"certificate.readings: expected distinct entries of {', '.join(ALPHA_SOURCES)}, "
                f"got {list(readings)!r}"
            )
        self._set("readings", tuple(readings))
