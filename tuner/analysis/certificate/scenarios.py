"""The scenario sets of both certificates and the fresh iid check afterwards.

- :func:`scenario_set` (design model: parameter rows) and :func:`sampled_scenario_set`
  (sampled loop: whole scenarios) are two views of the one builder: the box's vertices over
  some of its dimensions, then scrambled-Sobol samples, each with a tag (``vertex 0110``,
  ``sample 3``).
- :class:`FreshSet` draws the fresh iid scenarios a certificate is checked against, and
  counts what fails with the Clopper-Pearson bound on its share.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.uncertainty import LOOP_PARAM_NAMES, Scenario, UncertaintyBox
from tuner.analysis.certificate.options import DEFAULT_SEED, ScenarioOptions
from tuner.analysis.montecarlo import box_matrix, iid_unit_samples, violation_bound

__all__ = [
    "FreshSet",
    "design_dimensions",
    "no_fresh_samples",
    "sampled_scenario_set",
    "scenario_set",
]


def design_dimensions(box: UncertaintyBox) -> list[int]:
    """Indices of the box's intervals that enter the design model (every one but the loop
    quantities :data:`plant.uncertainty.LOOP_PARAM_NAMES`)."""
    return [j for j, iv in enumerate(box.intervals) if iv.name not in LOOP_PARAM_NAMES]


def _scenarios(
    box: UncertaintyBox, dims: list[int], *, vertices: bool, samples: int, seed: int
) -> tuple[list[Scenario], list[str]]:
    """The vertices over the dimensions ``dims`` (the others at mid-range) and ``samples``
    Sobol points, with a tag per scenario (a vertex's bits follow ``dims`` in the box's
    order: 0 = min, 1 = max)."""
    scenarios: list[Scenario] = []
    tags: list[str] = []
    if vertices:
        bits = np.array(list(itertools.product((0.0, 1.0), repeat=len(dims)))).reshape(
            -1, len(dims)
        )
        corners = np.full((bits.shape[0], box.dimension), 0.5)
        corners[:, dims] = bits
        scenarios += box.scenarios_at_unit(corners)
        tags += ["vertex " + "".join(str(int(c)) for c in row) for row in bits]
    if samples:
        scenarios += box.sample_scenarios(samples, seed=seed)
        tags += [f"sample {i}" for i in range(samples)]
    return scenarios, tags


def scenario_set(
    box: UncertaintyBox, *, vertices: bool = True, samples: int = 0, seed: int = DEFAULT_SEED
) -> tuple[np.ndarray, list[str]]:
    """Design-model parameter rows (n, 11) of the vertices and Sobol samples, with a tag per
    row. The vertices are those of the design dimensions (:func:`design_dimensions`): the
    loop quantities do not enter the design model, so their corners would only repeat
    plants; a vertex tag's bits follow those dimensions in the box's order."""
    scenarios, tags = _scenarios(
        box, design_dimensions(box), vertices=vertices, samples=samples, seed=seed
    )
    return np.array([s.params.to_vector() for s in scenarios]), tags


def sampled_scenario_set(
    box: UncertaintyBox, *, vertices: bool = True, samples: int = 0, seed: int = DEFAULT_SEED
) -> tuple[list[Scenario], list[str]]:
    """Scenarios of the box's 2^d vertices (every dimension, loop quantities included) and
    ``samples`` Sobol points, with a tag per scenario (a vertex's bits follow
    ``box.intervals``: 0 = min, 1 = max)."""
    dims = list(range(box.dimension))
    return _scenarios(box, dims, vertices=vertices, samples=samples, seed=seed)


def no_fresh_samples() -> dict[str, Any]:
    """The ``validation`` block of a certificate checked on no fresh scenario."""
    return {"samples": 0}


@dataclass(frozen=True)
class FreshSet:
    """The fresh iid scenarios of the box a certificate is checked against afterwards
    (``validation_samples`` points, uniform on the unit cube, seeded apart from the Sobol
    samples)."""

    box: UncertaintyBox
    units: np.ndarray
    """The points on the unit cube, (n, box.dimension)."""
    seed: int
    confidence: float

    @classmethod
    def draw(cls, box: UncertaintyBox, opts: ScenarioOptions) -> FreshSet | None:
        """The fresh set of ``opts`` (``None`` when ``validation_samples`` is 0)."""
        n = opts.validation_samples
        if not n:
            return None
        units = iid_unit_samples(box.dimension, n, opts.validation_seed)
        return cls(box=box, units=units, seed=opts.validation_seed, confidence=opts.confidence)

    @property
    def samples(self) -> int:
        """Number of fresh scenarios."""
        return int(self.units.shape[0])

    def parameter_rows(self) -> np.ndarray:
        """Design-model parameter rows (n, 11) (the loop quantities do not enter)."""
        return box_matrix(self.box, self.units)

    def scenarios(self) -> list[Scenario]:
        """Whole scenarios (parameters, modal damping, gauge gain)."""
        return self.box.scenarios_at_unit(self.units)

    def head(self, sampling: str) -> dict[str, Any]:
        """The first entries of a ``validation`` block: count, seed and how they were drawn."""
        return {"samples": self.samples, "seed": self.seed, "sampling": sampling}

    def tally(self, name: str, fails: np.ndarray | None, *, bound: bool = True) -> dict[str, Any]:
        """``{name: count}`` of the fresh scenarios that fail (``fails``: a boolean per
        scenario; ``None``: every one, e.g. no Lyapunov matrix to check against) and, with
        ``bound``, ``{name}_bound``: the Clopper-Pearson bound on the share that fails."""
        n = self.samples
        count = n if fails is None else int(np.count_nonzero(fails))
        out: dict[str, Any] = {name: count}
        if bound:
            out[f"{name}_bound"] = violation_bound(count, n, self.confidence)
        return out
