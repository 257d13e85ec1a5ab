"""Physics and hardware of the flexible link: parameters, models, sensors, rigs.

``plant`` imports nothing from ``tuner``.
"""

from plant.assumed_modes import (
    AM_PARAM_NAMES,
    AssumedModesParams,
    assumed_modes_dynamics,
    exact_free_hub_frequencies,
    free_hub_frequencies,
    hub_clamped_frequencies,
    linearise_assumed_modes,
    measure_outputs,
)
from plant.design_model import (
    STATE_NAMES,
    LagrangianTerms,
    design_dynamics,
    design_terms,
    linearise,
)
from plant.errors import CltuneError, ConfigError, GainsError, GainsFileError, SolverError
from plant.hifi_sim import HifiPlant, HifiSpec
from plant.parameters import (
    INCH,
    PARAM_NAMES,
    FlexibleLinkParams,
    back_emf_damping,
    equivalent_damping,
    link_inertia,
    symbolic_params,
    voltage_to_torque,
)
from plant.rig import Measurement, QuanserRig, Rig, RigError, SimulatedRig
from plant.sensors import Sensors, SensorSpec
from plant.uncertainty import DEFAULT_BOX_SPEC, UncertaintyBox

__all__ = [
    "AM_PARAM_NAMES",
    "DEFAULT_BOX_SPEC",
    "INCH",
    "PARAM_NAMES",
    "STATE_NAMES",
    "AssumedModesParams",
    "CltuneError",
    "ConfigError",
    "FlexibleLinkParams",
    "GainsError",
    "GainsFileError",
    "HifiPlant",
    "HifiSpec",
    "LagrangianTerms",
    "Measurement",
    "QuanserRig",
    "Rig",
    "RigError",
    "SensorSpec",
    "Sensors",
    "SimulatedRig",
    "SolverError",
    "UncertaintyBox",
    "assumed_modes_dynamics",
    "back_emf_damping",
    "design_dynamics",
    "design_terms",
    "equivalent_damping",
    "exact_free_hub_frequencies",
    "free_hub_frequencies",
    "hub_clamped_frequencies",
    "linearise",
    "linearise_assumed_modes",
    "link_inertia",
    "measure_outputs",
    "symbolic_params",
    "voltage_to_torque",
]
