"""The defaults and choices of the analyses, in one module that loads no model.

:mod:`tuner.analysis.certificate`, :mod:`tuner.analysis.montecarlo`,
:mod:`tuner.analysis.pareto` and :mod:`tuner.analysis.spec_pareto` take their defaults from
here, and so do the flags of ``cltune certify``, ``validate``, ``robustness`` and ``pareto``:
``cltune --help`` shows them without loading cvxpy or CasADi.
"""

from __future__ import annotations

from tuner.tuning.defaults import default_config_document

__all__ = [
    "CERTIFICATE_SAMPLES",
    "CERTIFICATE_SEED",
    "CERTIFICATE_VALIDATION_SAMPLES",
    "CERTIFICATE_VALIDATION_SEED",
    "CERTIFY_MODELS",
    "HIFI_DEFAULT_SAMPLES",
    "MONTE_CARLO_CONFIDENCE",
    "MONTE_CARLO_SAMPLES",
    "MONTE_CARLO_SEED",
    "PARETO_ALPHA_LIMITS",
    "PARETO_GRID",
    "PARETO_POINTS",
    "ROA_DECAY",
    "SDP_SOLVERS",
    "VALIDATE_POOL_MIN_HIFI_CASES",
    "samples_for_bound",
    "validate_workers",
]

# --------------------------------------------------------------------------- certificates
CERTIFY_MODELS: tuple[str, ...] = ("sampled", "design")
"""What ``cltune certify --model`` certifies: the sampled N-mode loop (default) or the
continuous design model."""
SDP_SOLVERS: tuple[str, ...] = ("CLARABEL", "SCS")
"""The SDP solvers (cvxpy names); the first is the default."""
CERTIFICATE_SAMPLES = 256
"""Default number of scrambled-Sobol scenarios in addition to the box vertices."""
CERTIFICATE_SEED = 7
"""Default seed of those scenarios."""
CERTIFICATE_VALIDATION_SAMPLES = 2000
"""Default number of fresh iid scenarios checked against a certificate afterwards."""
CERTIFICATE_VALIDATION_SEED = 8
"""Default seed of those (differs from :data:`CERTIFICATE_SEED`)."""
ROA_DECAY = 0.01
"""Default decay rate the design certificate's invariant ellipsoid must guarantee [1/s]."""

# --------------------------------------------------------------------------- Monte Carlo
_MONTECARLO = default_config_document()["montecarlo"]
MONTE_CARLO_SAMPLES: int = _MONTECARLO["samples"]
"""Default number of iid plants of a validation: the default study's ``[montecarlo]``
table (``tuner/tuning/default_study.toml``, the one source of these three numbers). The
rule: enough plants for the bound it prints, 0 violations at the default confidence (99 %)
bounding the violation probability by 0.5 % (``samples_for_bound(0.005, 0.99)`` = 919,
rounded up to 1000). Not 0.1 % (4603 plants): the default tune's gains sit on the peak
deflection limit, and about 0.16 % of the box's plants exceed it by up to 0.13 deg (8 of 5000
at seed 2027, docs/performance.md), which the tune's own hold-out (256 plants) cannot see; a
default that fails the default tune's gains waits for a tune whose checks are as strong."""
MONTE_CARLO_SEED: int = _MONTECARLO["seed"]
"""Default seed of those plants (differs from the tune's seeds), from the same table."""
MONTE_CARLO_CONFIDENCE: float = _MONTECARLO["confidence"]
"""Default confidence of the Clopper-Pearson bound on the violation probability, from the
same table."""

HIFI_DEFAULT_SAMPLES = 500
"""Default number of iid plants of ``validate --fidelity high``: 0 violations at 99 %
confidence bound the violation probability by 1 % (``samples_for_bound(0.01, 0.99)`` = 459,
rounded up to 500); fewer than the sampled loop's :data:`MONTE_CARLO_SAMPLES`: the batched
high-fidelity loop costs ~5 ms per plant, and the design model runs beside it."""


VALIDATE_POOL_MIN_HIFI_CASES = 512
"""Fewest high-fidelity cases for which ``validate`` starts a worker per core by default:
starting two spawned workers costs about 6 s of CPU, which a 500-case run does not win back
(9.9 s in this process against 10.1 s on 2 workers) and a 2000-case run does (32.7 s against
21.8 s; idle 2-core machine, 2026-12-22)."""


def validate_workers(fidelity: str, samples: int) -> int | None:
    """``validate``'s default ``--workers``: 1 (this process) on the sampled loop, whose C
    kernel already runs on both cores (10 000 plants: 17.2 s in this process against 18.9 s on
    2 workers, measured as above), and for a high-fidelity run of at most
    :data:`VALIDATE_POOL_MIN_HIFI_CASES` cases; None (one per core) otherwise."""
    if fidelity == "sampled" or (
        fidelity == "high" and samples + 1 <= VALIDATE_POOL_MIN_HIFI_CASES
    ):
        return 1
    return None


def samples_for_bound(bound: float, confidence: float) -> int:
    """The fewest iid plants for which 0 violations bound the violation probability by
    ``bound`` at ``confidence``: the smallest N with 1 - (1 - confidence)^(1/N) <= bound,
    N = ceil(ln(1 - confidence) / ln(1 - bound)) (the zero-violation case of
    :func:`tuner.analysis.montecarlo.violation_bound`)."""
    import math

    return math.ceil(math.log1p(-confidence) / math.log1p(-bound) - 1e-9)


# --------------------------------------------------------------------------- Pareto fronts
PARETO_ALPHA_LIMITS: tuple[float, ...] = (12.0, 10.0, 8.0, 6.0, 4.0, 3.0, 2.0)
"""The deflection limits [deg] of the spec sweep, loosest first."""
PARETO_POINTS = 15
"""Default points per front of the weighted sweep."""
PARETO_GRID = 25
"""Default heat-map cells per axis of the weighted sweep."""
