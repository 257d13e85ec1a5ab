"""The cases a validation runs: the nominal plant and iid uniform samples of the box.

``cltune validate --fidelity high`` (:func:`tuner.analysis.high_fidelity.validate_high_fidelity`)
and the tune's high-fidelity check (:mod:`tuner.tuning.hifi_check`) build their cases here, so
both run the same plants with the same noise seeds: the samples are iid uniform points of the
unit cube (:func:`iid_unit_samples`, not the quasi-random Sobol points the tuner uses: the
binomial bound of a validation needs iid samples), and case i's high-fidelity spec
(:func:`case_spec`) carries its own noise seed and the sample's loop quantities.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from plant.hifi_sim import HifiSpec
from plant.parameters import FlexibleLinkParams
from plant.uncertainty import Scenario, UncertaintyBox
from plant.validation import whole

__all__ = ["Case", "case_spec", "iid_unit_samples", "validation_cases"]

Case = tuple[str, FlexibleLinkParams, Scenario | None]
"""A case of the validation: its name, its plant parameters and its box sample (None for
the nominal plant)."""


def iid_unit_samples(dimension: int, n: int, seed: int) -> np.ndarray:
    """``n`` iid uniform points of the unit cube [0, 1)^dimension (numpy PCG64, seeded)."""
    n = whole("samples", n, lo=1)
    seed = whole("seed", seed, lo=0)
    return np.random.default_rng(seed).random((n, dimension))


def validation_cases(
    nominal: FlexibleLinkParams, box: UncertaintyBox, samples: int, seed: int
) -> list[Case]:
    """The nominal plant, then ``samples`` iid uniform samples of ``box`` (``seed``)."""
    cases: list[Case] = [("nominal", nominal, None)]
    if samples:
        scen = box.scenarios_at_unit(iid_unit_samples(box.dimension, samples, seed))
        cases += [(f"sample {i}", s.params, s) for i, s in enumerate(scen)]
    return cases


def case_spec(hifi: HifiSpec, scenario: Scenario | None, varied: set[str], i: int) -> HifiSpec:
    """The high-fidelity spec of case ``i``: its own noise seed and, for the loop quantities
    the box varies, the scenario's modal damping and gauge calibration error."""
    changes: dict[str, Any] = {"seed": hifi.seed + i}
    if scenario is not None and "modal_damping" in varied:
        changes["modal_damping"] = scenario.modal_damping
    if scenario is not None and "gauge_gain" in varied:
        err = (1.0 + hifi.sensors.gauge_gain_error) * scenario.gauge_gain - 1.0
        changes["sensors"] = dataclasses.replace(hifi.sensors, gauge_gain_error=err)
    return dataclasses.replace(hifi, **changes)
