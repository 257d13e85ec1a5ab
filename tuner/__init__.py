"""Control and tuning: gains, the CL law and baselines, closed loop, metrics, files, CLI."""

from tuner.control.baselines import lqr_law, pfl_law
from tuner.control.cl_gains import GAIN_NAMES, PAPER_GAINS, CLGains, positivity_violations
from tuner.control.cl_law import cl_construction, cl_energy_function, cl_gain_function, cl_law
from tuner.control.gains_file import LoadedGains, load_gains_file, write_gains_file
from tuner.control.linear_law import FRICTION_MODES, LinearLaw
from tuner.sim.closed_loop import (
    Poles,
    SimulationResult,
    SimulationSpec,
    closed_loop_poles,
    closed_loop_rhs,
    simulate,
    simulate_batch,
    trajectory_function,
)
from tuner.sim.metrics import METRIC_NAMES, StepMetrics, step_metrics
from tuner.tuning.config import TuneConfig, load_tune_config
from tuner.tuning.job import run_tune_job
from tuner.tuning.objective import ObjectiveWeights
from tuner.tuning.optimiser import TuneProblem, TuneResult, build_problem, tune

__all__ = [
    "FRICTION_MODES",
    "GAIN_NAMES",
    "METRIC_NAMES",
    "PAPER_GAINS",
    "CLGains",
    "LinearLaw",
    "LoadedGains",
    "ObjectiveWeights",
    "Poles",
    "SimulationResult",
    "SimulationSpec",
    "StepMetrics",
    "TuneConfig",
    "TuneProblem",
    "TuneResult",
    "build_problem",
    "cl_construction",
    "cl_energy_function",
    "cl_gain_function",
    "cl_law",
    "closed_loop_poles",
    "closed_loop_rhs",
    "load_gains_file",
    "load_tune_config",
    "lqr_law",
    "pfl_law",
    "positivity_violations",
    "run_tune_job",
    "simulate",
    "simulate_batch",
    "step_metrics",
    "trajectory_function",
    "tune",
    "write_gains_file",
]
