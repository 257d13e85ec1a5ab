"""Physics and hardware of the flexible link: parameters, models, sensors, rigs.

``plant`` imports nothing from ``tuner``. ``import plant`` is cheap: each name of
:data:`__all__` is imported from its module the first time it is used (PEP 562), so a
numpy-only module such as :mod:`plant.sensors` can be imported without CasADi or scipy.
"""

from __future__ import annotations

from plant._lazy import lazy_api

_API: dict[str, str] = {
    "AM_PARAM_NAMES": "plant.assumed_modes",
    "AssumedModesParams": "plant.assumed_modes",
    "assumed_modes_dynamics": "plant.assumed_modes",
    "exact_free_hub_frequencies": "plant.assumed_modes",
    "free_hub_frequencies": "plant.assumed_modes",
    "hub_clamped_frequencies": "plant.assumed_modes",
    "linearise_assumed_modes": "plant.assumed_modes",
    "measure_outputs": "plant.assumed_modes",
    "STATE_NAMES": "plant.design_model",
    "LagrangianTerms": "plant.design_model",
    "design_dynamics": "plant.design_model",
    "design_terms": "plant.design_model",
    "linearise": "plant.design_model",
    "CltuneError": "plant.errors",
    "ConfigError": "plant.errors",
    "GainsError": "plant.errors",
    "GainsFileError": "plant.errors",
    "SolverError": "plant.errors",
    "HifiPlant": "plant.hifi_sim",
    "HifiSpec": "plant.hifi_sim",
    "INCH": "plant.parameters",
    "PARAM_NAMES": "plant.parameters",
    "FlexibleLinkParams": "plant.parameters",
    "back_emf_damping": "plant.parameters",
    "equivalent_damping": "plant.parameters",
    "link_inertia": "plant.parameters",
    "symbolic_params": "plant.parameters",
    "voltage_to_torque": "plant.parameters",
    "Measurement": "plant.rig",
    "QuanserRig": "plant.rig",
    "Rig": "plant.rig",
    "RigError": "plant.rig",
    "SimulatedRig": "plant.rig",
    "Sensors": "plant.sensors",
    "SensorSpec": "plant.sensors",
    "DEFAULT_BOX_SPEC": "plant.uncertainty",
    "UncertaintyBox": "plant.uncertainty",
}
"""Where each public name lives."""

__all__ = sorted(_API)

__getattr__, __dir__ = lazy_api(__name__, _API, globals())
