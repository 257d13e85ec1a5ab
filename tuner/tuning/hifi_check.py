"""The spec job's high-fidelity check: spec rows of gain rows on the high-fidelity loop.

The loop is :func:`tuner.sim.hifi_loop.simulate_high_fidelity` (more modes, quantised
sensors, noise), each case built as ``cltune validate --fidelity high`` builds it
(:func:`tuner.sim.validation_cases.validation_cases`, ``case_spec``); the rows are
:func:`tuner.tuning.specification.spec_columns` of its records, as on the sampled loop.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from plant.hifi_sim import HifiSpec
from plant.sensors import SensorSpec
from tuner.sim.hifi_loop import simulate_high_fidelity
from tuner.sim.parallel import process_pool
from tuner.sim.sampled_loop import LoopRecords
from tuner.sim.validation_cases import case_spec, validation_cases
from tuner.tuning.config import TuneConfig
from tuner.tuning.specification import spec_columns

__all__ = ["HIFI_MODES", "hifi_cases", "hifi_spec_rows"]

HIFI_MODES = 5
"""Link modes of the high-fidelity check (the tuning loop has ``loop.n_modes`` = 3)."""


def _hifi_case(args: tuple) -> list[float]:
    """One record's spec row (:data:`tuner.tuning.specification.SPEC_COLUMNS`)."""
    K, params, hs, step, duration, v_max, spec = args
    r = simulate_high_fidelity(
        K, hs.plant_params(params), theta_d=step, duration=duration, v_max=v_max, spec=hs
    )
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
    workers: int = 2,
) -> dict[str, np.ndarray]:
    """Spec rows (:data:`tuner.tuning.specification.SPEC_COLUMNS`) of each law's K on the
    high-fidelity loop, every case of :func:`hifi_cases` at every step size (two processes)."""
    spec = cfg.specification
    cases = hifi_cases(cfg, samples, seed)
    jobs, keys = [], []
    for name, K in laws.items():
        for step in spec.steps_rad:
            for params, hs in cases:
                jobs.append(
                    (
                        np.asarray(K),
                        params,
                        hs,
                        float(step),
                        cfg.spec.duration,
                        cfg.spec.v_max,
                        spec,
                    )
                )
                keys.append(name)
    if workers > 1 and len(jobs) > 4:
        with process_pool(max_workers=workers) as pool:  # Ctrl-C: workers stopped at once
            rows = list(pool.map(_hifi_case, jobs, chunksize=max(1, len(jobs) // (4 * workers))))
    else:
        rows = [_hifi_case(j) for j in jobs]
    out: dict[str, list] = {name: [] for name in laws}
    for k, r in zip(keys, rows, strict=True):
        out[k].append(r)
    return {k: np.array(v) for k, v in out.items()}
