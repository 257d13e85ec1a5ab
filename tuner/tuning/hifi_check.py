"""The spec job's high-fidelity check: spec rows of gain rows on the high-fidelity loop.

The loop is :func:`tuner.sim.hifi_loop.simulate_high_fidelity_batch` (more modes, quantised
sensors, noise; every law, step and case in one batch), each case built as
``cltune validate --fidelity high`` builds it
(:func:`tuner.sim.validation_cases.validation_cases`, ``case_spec``); the rows are
:func:`tuner.tuning.specification.spec_columns` of its records, as on the sampled loop.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from plant.hifi_sim import HifiSpec
from plant.sensors import SensorSpec
from tuner.sim.hifi_loop import HifiResult, simulate_high_fidelity_batch
from tuner.sim.sampled_loop import LoopRecords
from tuner.sim.validation_cases import case_spec, validation_cases
from tuner.tuning.config import TuneConfig
from tuner.tuning.specification import spec_columns

__all__ = ["HIFI_MODES", "hifi_cases", "hifi_spec_rows"]

HIFI_MODES = 5
"""Link modes of the high-fidelity check (the tuning loop has ``loop.n_modes`` = 3)."""


def _spec_row(r: HifiResult, spec: Any) -> list[float]:
    """One record's spec row (:data:`tuner.tuning.specification.SPEC_COLUMNS`)."""
    record = LoopRecords(
        t=r.t,
        tip=r.tip[None],
        alpha=r.alpha[None],
        alpha_meas=r.alpha_meas[None],
        theta=r.x[None, :, 1],
        v_cmd=r.v_cmd[None],
        theta_d=r.theta_d,
        v_max=r.v_max,
    )
    return [float(v) for v in spec_columns(record, spec)[0]]


def hifi_cases(cfg: TuneConfig, samples: int, seed: int) -> list[tuple[Any, HifiSpec]]:
    """Nominal + ``samples`` iid box samples as (parameters, HifiSpec) of the high-fidelity
    loop: :data:`HIFI_MODES` modes, the loop's rate, filters and gauge, 4096-count encoder,
    12-bit gauge ADC with noise, each sample's modal damping and gauge calibration error."""
    # each case as `cltune validate --fidelity high` builds it (its noise seed, the
    # sample's modal damping and gauge calibration error)
    base = cfg.loop.hifi_spec(n_modes=HIFI_MODES, sensors=SensorSpec())
    varied = {iv.name for iv in cfg.box.intervals}
    cases = validation_cases(cfg.nominal, cfg.box, samples, seed)
    return [(p, case_spec(base, sc, varied, i)) for i, (_, p, sc) in enumerate(cases)]


def hifi_spec_rows(
    laws: dict[str, np.ndarray],
    cfg: TuneConfig,
    samples: int,
    seed: int,
) -> dict[str, np.ndarray]:
    """Spec rows (:data:`tuner.tuning.specification.SPEC_COLUMNS`) of each law's K on the
    high-fidelity loop, every case of :func:`hifi_cases` at every step size (all laws, steps
    and cases in one batch)."""
    spec = cfg.specification
    cases = hifi_cases(cfg, samples, seed)
    jobs = [
        (name, np.asarray(K), float(step), params, hs)
        for name, K in laws.items()
        for step in spec.steps_rad
        for params, hs in cases
    ]
    records = simulate_high_fidelity_batch(
        np.array([j[1] for j in jobs]),
        [hs.plant_params(params) for *_, params, hs in jobs],
        theta_d=[j[2] for j in jobs],
        duration=cfg.spec.duration,
        v_max=cfg.spec.v_max,
        specs=[j[4] for j in jobs],
    )
    out: dict[str, list] = {name: [] for name in laws}
    for job, r in zip(jobs, records, strict=True):
        out[job[0]].append(_spec_row(r, spec))
    return {k: np.array(v) for k, v in out.items()}
