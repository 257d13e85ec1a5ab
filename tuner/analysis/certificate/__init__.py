"""Robust-stability certificates of fixed gains over the uncertainty box (LMIs with cvxpy).

Two models, named in every verdict:

- **the sampled N-mode loop** (:func:`certify_sampled`, the default of ``cltune certify``):
  the loop that runs on the rig (:mod:`tuner.analysis.certificate.sampled` says what is
  certified and how).
- **the design model** (:func:`certify`, ``cltune certify --model design``): the
  continuous one-mode model of eqs. (28)-(33) the paper designs on
  (:mod:`tuner.analysis.certificate.design`). It says nothing about the higher link modes
  or the sampling (docs/results.md, "spillover caveat").

The package, by job:

- ``options``: :class:`CertificateOptions`, :class:`SampledCertificateOptions`, defaults;
- ``scenarios``: the one scenario-set builder (:func:`scenario_set`,
  :func:`sampled_scenario_set`) and the one fresh iid check afterwards;
- ``checks``: the numpy checks of a Lyapunov matrix (:func:`decay_rate_of`,
  :func:`lyapunov_contraction`, :func:`spectral_radius_of`);
- ``lmi``: the cvxpy SDPs and the one bisection on the decay rate (the only module that
  imports cvxpy);
- ``design``, ``sampled``: the two certificates;
- ``diagnosis``: why the sampled-loop certificate cannot exist (critical mode, pair test);
- ``report``: the verdicts, ``certificate.json``, the markdown and the files.

Each public name below is imported from its module on first use (PEP 562), so importing
the package, its options or its report loads no solver.
"""

from __future__ import annotations

from plant._lazy import lazy_api

_API: dict[str, str] = {
    "CERTIFY_BYTES_PER_SCENARIO": "options",
    "DEFAULT_SAMPLES": "options",
    "DEFAULT_SEED": "options",
    "DEFAULT_VALIDATION_SAMPLES": "options",
    "DEFAULT_VALIDATION_SEED": "options",
    "MODELS": "options",
    "SOLVERS": "options",
    "CertificateOptions": "options",
    "SampledCertificateOptions": "options",
    "DESIGN_MODEL_LABEL": "report",
    "STEP_SHOWN_MAX_DEG": "report",
    "Certificate": "report",
    "ReadingCertificate": "report",
    "RegionOfAttraction": "report",
    "SampledCertificate": "report",
    "certified_step_text": "report",
    "joint_label": "report",
    "write_sampled_certificate": "report",
    "design_dimensions": "scenarios",
    "sampled_scenario_set": "scenarios",
    "scenario_set": "scenarios",
    "decay_rate_of": "checks",
    "lyapunov_contraction": "checks",
    "spectral_radius_of": "checks",
    "certify": "design",
    "certify_sampled": "sampled",
}
"""The package's API: name -> the module (of this package) that defines it."""

__all__ = sorted(_API)

__getattr__, __dir__ = lazy_api(
    __name__, {name: f"{__name__}.{module}" for name, module in _API.items()}, globals()
)
