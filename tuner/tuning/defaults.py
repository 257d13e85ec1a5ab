"""The embedded default study as a document, in a module that loads neither numpy's
heavy users nor CasADi: :func:`tuner.tuning.config.load_tune_config` overlays it, and the
flags of ``cltune tune`` show its values (``cltune tune --help`` stays light)."""

from __future__ import annotations

from importlib import resources
from typing import Any

from plant._io import read_toml
from plant.parameters import ACTUATOR_LIMIT_V

__all__ = ["default_config_document"]


def default_config_document() -> dict[str, Any]:
    """The embedded default study (``tuner/tuning/default_study.toml``) as a dict, with
    ``experiment.voltage_limit_V`` = :data:`plant.parameters.ACTUATOR_LIMIT_V` (its one
    source; the file leaves it out)."""
    path = resources.files("tuner.tuning").joinpath("default_study.toml")
    doc = read_toml(path, "embedded default study")
    doc["experiment"].setdefault("voltage_limit_V", ACTUATOR_LIMIT_V)
    return doc
