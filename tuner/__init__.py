"""Control and tuning of the flexible link: the user-facing API of cltune, loaded on use.

``import tuner`` is cheap and has no side effects: it imports neither CasADi, cvxpy nor
matplotlib, and it does not touch matplotlib's backend. Each name of :data:`__all__` is
imported from its module the first time it is used, e.g. ``tuner.simulate`` is
:func:`tuner.sim.closed_loop.simulate`. The subpackages and their layers are described in
docs/design.md: ``control`` (gains, laws, the gains file), ``sim`` (closed loops, metrics),
``plots``, ``tuning``, ``analysis`` and ``hardware``, and ``cli`` on top.
"""

from __future__ import annotations

import importlib
from typing import Any

_API: dict[str, str] = {
    # gains, laws and the gains file
    "CLGains": "tuner.control.cl_gains",
    "PAPER_GAINS": "tuner.control.cl_gains",
    "LinearLaw": "tuner.control.linear_law",
    "cl_law": "tuner.control.cl_law",
    "lqr_law": "tuner.control.baselines",
    "pfl_law": "tuner.control.baselines",
    "SampledController": "tuner.control.sampled_law",
    "Controller": "tuner.controller",
    "LoadedGains": "tuner.control.gains_file",
    "load_gains_file": "tuner.control.gains_file",
    "write_gains_file": "tuner.control.gains_file",
    # simulation and metrics
    "SimulationSpec": "tuner.sim.closed_loop",
    "SimulationResult": "tuner.sim.closed_loop",
    "simulate": "tuner.sim.closed_loop",
    "simulate_batch": "tuner.sim.closed_loop",
    "LoopModel": "tuner.sim.sampled_loop",
    "StabilityCheck": "tuner.sim.sampled_loop",
    "stability_check": "tuner.sim.sampled_loop",
    "HifiResult": "tuner.sim.hifi_loop",
    "simulate_high_fidelity": "tuner.sim.hifi_loop",
    "StepMetrics": "tuner.sim.metrics",
    "step_metrics": "tuner.sim.metrics",
    "to_statespace": "tuner.sim.statespace",
    # tuning
    "TuneConfig": "tuner.tuning.config",
    "load_tune_config": "tuner.tuning.config",
    "TuneResult": "tuner.tuning.optimiser",
    "tune": "tuner.tuning.optimiser",
    "TuneOutcome": "tuner.tuning.job",
    "run_tune_job": "tuner.tuning.job",
    # analysis: certificates, Monte Carlo, high fidelity, studies
    "Certificate": "tuner.analysis.certificate",
    "certify": "tuner.analysis.certificate",
    "SampledCertificate": "tuner.analysis.certificate",
    "certify_sampled": "tuner.analysis.certificate",
    "Specification": "tuner.tuning.specification",
    "MonteCarloResult": "tuner.analysis.montecarlo",
    "run_monte_carlo": "tuner.analysis.montecarlo",
    "validate_high_fidelity": "tuner.analysis.high_fidelity",
    "run_study": "tuner.analysis.studies",
    # hardware
    "RunSpec": "tuner.hardware.runner",
    "RunResult": "tuner.hardware.runner",
    "run_rig": "tuner.hardware.runner",
    "read_log": "tuner.hardware.log",
    "IdentifyResult": "tuner.hardware.identify",
    "identify_log": "tuner.hardware.identify",
    # errors (one hierarchy, shared with plant)
    "CltuneError": "plant.errors",
    "ConfigError": "plant.errors",
    "GainsError": "plant.errors",
    "GainsFileError": "plant.errors",
    "SolverError": "plant.errors",
    "RigError": "plant.errors",
    "RigUnavailableError": "plant.errors",
}
"""The user-facing API: name -> the module that defines it."""

_ALSO: dict[str, str] = {
    "FRICTION_MODES": "tuner.control.linear_law",
    "GAIN_NAMES": "tuner.control.cl_gains",
    "METRIC_NAMES": "tuner.sim.metrics",
    "ObjectiveWeights": "tuner.tuning.objective",
    "Poles": "tuner.sim.closed_loop",
    "TuneProblem": "tuner.tuning.optimiser",
    "build_problem": "tuner.tuning.optimiser",
    "cl_construction": "tuner.control.cl_law",
    "cl_energy_function": "tuner.control.cl_law",
    "cl_gain_function": "tuner.control.cl_law",
    "closed_loop_poles": "tuner.sim.closed_loop",
    "closed_loop_rhs": "tuner.sim.closed_loop",
    "positivity_violations": "tuner.control.cl_gains",
    "trajectory_function": "tuner.sim.closed_loop",
}
"""Names ``tuner`` exported before its API was trimmed (constants, CasADi builders): still
importable from ``tuner``, but not part of ``__all__``; import them from their modules."""

__all__ = sorted(_API)


def __getattr__(name: str) -> Any:
    """Import ``name`` from its module on first use and keep it (PEP 562)."""
    module = _API.get(name) or _ALSO.get(name)
    if module is None:
        raise AttributeError(f"module 'tuner' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """The module's own names and the user-facing API (:data:`__all__`)."""
    return sorted({*globals(), *__all__})
