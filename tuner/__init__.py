"""Control and tuning of the flexible link: the user-facing API of cltune, loaded on use.

``import tuner`` is cheap and has no side effects: it imports neither CasADi, cvxpy nor
matplotlib, and it does not touch matplotlib's backend. Each name of :data:`__all__` is
imported from its module the first time it is used, e.g. ``tuner.simulate`` is
:func:`tuner.sim.closed_loop.simulate`. The plain names are the defaults: ``tuner.tune`` runs
the tune job (:func:`tuner.tuning.job.tune_study`: the spec objective on the sampled loop,
as ``cltune tune``), ``tuner.certify`` is the sampled-loop certificate
(:func:`tuner.analysis.certificate.certify_sampled`; the design model's is
``tuner.certify_design``) and ``tuner.simulate`` the design model's step response, as
``cltune simulate``. The subpackages and their layers are described in
docs/design.md: ``control`` (gains, laws, the gains file), ``sim`` (closed loops, metrics),
``plots``, ``tuning``, ``analysis`` and ``hardware``, and ``cli`` on top.
"""

from __future__ import annotations

from plant._lazy import lazy_api

_API: dict[str, str] = {
    # name -> "module" (the module's object of that name) or "module:attribute"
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
    "tune": "tuner.tuning.job:tune_study",
    "TuneOutcome": "tuner.tuning.job",
    "run_tune_job": "tuner.tuning.job",
    # analysis: certificates, Monte Carlo, high fidelity, studies
    "Certificate": "tuner.analysis.certificate",
    "certify": "tuner.analysis.certificate:certify_sampled",
    "certify_design": "tuner.analysis.certificate:certify",
    "SampledCertificate": "tuner.analysis.certificate",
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

__all__ = sorted(_API)

__getattr__, __dir__ = lazy_api(__name__, _API, globals())
