"""Validation streamed in chunks (tuner/analysis/montecarlo.py, tuner/analysis/high_fidelity.py,
tuner/sim/parallel.py): the same result for any chunk size and any executor.

The references are independent of the chunked runner: the run's iid points are
``iid_unit_samples`` of the whole run (as before chunking), the sampled-loop rows are
``spec_rows`` of all plants at once, and 1 vs 2 worker processes (and a Dask cluster) must
write the same files, byte for byte but the fields that say where and how long the run took
(``time_s`` and ``executor`` of montecarlo.json; ``files`` of hifi_metrics.json, the output
paths). Memory: a high-fidelity run keeps the traces of the nominal case and the worst few
samples only; a Monte Carlo result holds per-plant metric rows, no traces.
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from _configs import NARROW_BOX
from _shared import STABLE, TABLE1

from plant.hifi_sim import HifiSpec
from plant.uncertainty import UncertaintyBox
from tuner.analysis.defaults import HIFI_DEFAULT_SAMPLES, MONTE_CARLO_SAMPLES, samples_for_bound
from tuner.analysis.high_fidelity import (
    HifiChunk,
    _run_cases,
    linear_loop_of,
    validate_high_fidelity,
)
from tuner.analysis.montecarlo import (
    DEFAULT_CONFIDENCE,
    Candidate,
    run_monte_carlo,
    violation_bound,
)
from tuner.cli import main
from tuner.control.cl_law import cl_law
from tuner.control.gains_file import load_gains_file, write_gains_file
from tuner.sim.closed_loop import SimulationSpec
from tuner.sim.parallel import LocalPoolExecutor, SerialExecutor
from tuner.sim.sampled_loop import LoopModel, discretise
from tuner.sim.validation_cases import iid_unit_samples
from tuner.tuning.specification import Specification, spec_rows

BOX = UncertaintyBox.default()
LAW = cl_law(STABLE)
EXP = SimulationSpec(duration=1.0)
SPEC = Specification(steps_deg=(50.0, 20.0))
HIFI_TOML = (
    "[experiment]\nduration_s = 1.0\n" + NARROW_BOX + "R_m = { rel = 0.1 }\n"
)  # a short step: the high-fidelity cases stay cheap
WHERE = ("time_s", "executor")
"""The montecarlo.json fields that say where and how long the run took (not compared; nor
is ``margins.elapsed_s``)."""


def _document(res) -> dict:
    doc = res.document()
    for key in WHERE:
        doc.pop(key)
    return doc


# --------------------------------------------------------------------------- chunk size
def test_sampled_chunks_of_7_equal_one_batch_of_every_plant():
    """Chunks of 7 plants on the sampled loop: the run's iid points and the worst-step rows
    of spec_rows over all 20 plants at once, bit for bit."""
    loop = LoopModel(n_modes=2)
    cands = [Candidate("stable", LAW, EXP)]
    small = run_monte_carlo(cands, BOX, specification=SPEC, loop=loop, samples=20, seed=3, chunk=7)
    big = run_monte_carlo(cands, BOX, specification=SPEC, loop=loop, samples=20, seed=3, chunk=1000)
    unit = iid_unit_samples(BOX.dimension, 20, 3)
    np.testing.assert_array_equal(small.unit, unit)
    plants = discretise(BOX.scenarios_at_unit(unit), loop)
    rows = spec_rows(LAW.K, plants, SPEC, duration=EXP.duration, v_max=EXP.v_max)
    with np.errstate(invalid="ignore"):
        ref = rows.reshape(2, 20, -1).max(axis=0)
    np.testing.assert_array_equal(small.controllers["stable"].metrics, ref)
    assert _document(small) == _document(big)


def test_design_model_chunks_of_7_equal_chunks_of_1000():
    cands = [Candidate("stable", LAW, EXP), Candidate("paper", cl_law(), EXP)]
    a = run_monte_carlo(cands, BOX, specification=SPEC, samples=15, seed=4, chunk=7)
    b = run_monte_carlo(cands, BOX, specification=SPEC, samples=15, seed=4, chunk=1000)
    for name in ("stable", "paper"):
        np.testing.assert_array_equal(a.controllers[name].metrics, b.controllers[name].metrics)
    assert _document(a) == _document(b)


def test_a_monte_carlo_result_holds_metric_rows_only():
    """No traces: every array of the result is a per-plant row (points, parameters, metrics,
    pass flags), so memory grows by a few hundred bytes per plant, not by records."""
    res = run_monte_carlo(
        [Candidate("stable", LAW, EXP)], BOX, loop=LoopModel(n_modes=2), samples=30, seed=1
    )
    c = res.controllers["stable"]
    arrays = [res.unit, res.P, c.metrics, c.passed]
    assert all(a.shape[0] == 30 for a in arrays)
    assert sum(a.nbytes for a in arrays) < 30 * 8 * 64  # vs 2 steps x 1001 samples per plant


# --------------------------------------------------------------------------- high fidelity
def _hifi_task(tmp_path_factory, samples: int, keep: int) -> HifiChunk:
    """The whole run of ``samples`` box samples (1 s steps) as one task keeping ``keep``."""
    path = tmp_path_factory.mktemp("g") / "gains.json"
    write_gains_file(path, STABLE, TABLE1)
    loaded = load_gains_file(path, require_validation=False)
    box = UncertaintyBox.default(loaded.params)
    unit = iid_unit_samples(box.dimension, samples, 6)
    spec = SimulationSpec(duration=1.0, v_max=loaded.voltage_limit_V)
    hifi = HifiSpec()
    linear = linear_loop_of(hifi)
    return HifiChunk(loaded.K, loaded.params, box, unit, 0, hifi, linear, spec, None, keep)


@pytest.mark.slow
def test_hifi_keeps_the_nominal_and_the_worst_traces_whatever_the_chunks(tmp_path_factory):
    """7 samples, 2 kept: chunks of 3 keep the traces of the nominal case and of the two
    worst samples (failing first, then the last to settle, then the largest tip difference),
    the same as picked here from a run that keeps them all; every record is kept."""
    task = _hifi_task(tmp_path_factory, 7, keep=2)
    rec, traces = _run_cases(task, 7, SerialExecutor(), 3, lambda _: None)
    rec_all, traces_all = _run_cases(dataclasses.replace(task, keep=7), 7, None, 1000, print)
    assert rec == rec_all and len(rec) == 8 and len(traces_all) == 8

    def badness(r: dict) -> tuple:
        ts, diff = r["hifi_true"]["settling_time_s"], r["max_tip_difference_deg"]
        return (r["check"]["passed"], -ts, -diff)

    worst = sorted(sorted(range(7), key=lambda i: (*badness(rec[i + 1]), i))[:2])
    expected = [traces_all[0]] + [traces_all[i + 1] for i in worst]
    assert len(traces) == 3
    for (design, hf), (d_ref, h_ref) in zip(traces, expected, strict=True):
        np.testing.assert_array_equal(hf.x, h_ref.x)
        np.testing.assert_array_equal(design.x, d_ref.x)


@pytest.mark.slow
def test_hifi_chunks_and_workers_write_the_same_file(tmp_path_factory, tmp_path):
    """Chunks of 3 in this process and chunks of 7 on 2 worker processes: the same
    hifi_metrics.json but its ``files`` (the output paths)."""
    path = tmp_path_factory.mktemp("g") / "gains.json"
    write_gains_file(path, STABLE, TABLE1)
    loaded = load_gains_file(path, require_validation=False)
    box = UncertaintyBox.default(loaded.params)
    spec = SimulationSpec(duration=1.0, v_max=loaded.voltage_limit_V)
    args = {"box": box, "samples": 18, "seed": 5, "spec": spec, "limits": Specification()}
    docs = []
    with LocalPoolExecutor(2) as ex:
        for i, kw in enumerate(({"chunk": 3}, {"chunk": 7, "executor": ex})):
            validate_high_fidelity(loaded, out=tmp_path / str(i), **args, **kw)
            doc = json.loads((tmp_path / str(i) / "hifi_metrics.json").read_text())
            doc.pop("files")
            docs.append(doc)
    assert docs[0] == docs[1]
    assert docs[0]["verdict"]["cases"] == 19


# --------------------------------------------------------------------------- workers (CLI)
def _validate(tmp_path, name: str, *flags: str) -> dict:
    out = tmp_path / name
    code = main(["validate", *flags, "--out", str(out), "-q"])
    assert code in (0, 10)
    return out


@pytest.mark.slow
def test_validate_1_and_2_workers_write_the_same_files(tmp_path):
    """The sampled loop (the default), 300 plants (two chunks): montecarlo.json the same but
    time_s and executor, the npz's arrays the same; then --fidelity high, 70 plants (two
    chunks): hifi_metrics.json the same but files."""
    gains = tmp_path / "g.json"
    write_gains_file(gains, STABLE, TABLE1)
    cfg = tmp_path / "short.toml"
    cfg.write_text(HIFI_TOML, encoding="utf-8")
    common = [str(gains), "--config", str(cfg)]
    docs, arrays = [], []
    for w in ("1", "2"):
        out = _validate(tmp_path, f"s{w}", *common, "--samples", "300", "--workers", w)
        doc = json.loads((out / "montecarlo.json").read_text())
        doc["margins"].pop("elapsed_s")
        assert doc.pop("executor").endswith(f"({w} worker{'s' if w == '2' else ''})")
        doc.pop("time_s")
        docs.append(doc)
        with np.load(out / "montecarlo_samples.npz") as z:
            arrays.append({k: z[k] for k in z.files})
    assert docs[0] == docs[1]
    assert arrays[0].keys() == arrays[1].keys()
    for k in arrays[0]:
        np.testing.assert_array_equal(arrays[0][k], arrays[1][k])
    hifi = []
    for w in ("1", "2"):
        flags = ["--fidelity", "high", "--samples", "70", "--workers", w]
        out = _validate(tmp_path, f"h{w}", *common, *flags)
        doc = json.loads((out / "hifi_metrics.json").read_text())
        doc.pop("files")
        doc["margins"].pop("elapsed_s")
        hifi.append(doc)
    assert hifi[0] == hifi[1] and hifi[0]["samples"] == 70


@pytest.mark.slow
def test_validate_on_a_dask_cluster_writes_the_same_file(tmp_path):
    """--scheduler of a local Dask cluster (2 worker processes): the same montecarlo.json as
    in this process (but time_s and executor)."""
    distributed = pytest.importorskip("distributed")
    gains = tmp_path / "g.json"
    write_gains_file(gains, STABLE, TABLE1)
    cfg = tmp_path / "short.toml"
    cfg.write_text(HIFI_TOML, encoding="utf-8")
    common = [str(gains), "--config", str(cfg), "--samples", "300"]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True) as cluster:
        dask = _validate(tmp_path, "d", *common, "--scheduler", cluster.scheduler_address)
    local = _validate(tmp_path, "l", *common, "--workers", "1")
    docs = []
    for out in (dask, local):
        doc = json.loads((out / "montecarlo.json").read_text())
        doc["margins"].pop("elapsed_s")
        for key in WHERE:
            doc.pop(key)
        docs.append(doc)
    assert docs[0] == docs[1]


# --------------------------------------------------------------------------- defaults
@pytest.mark.parametrize(("bound", "confidence"), [(0.001, 0.99), (0.01, 0.99), (0.05, 0.9)])
def test_samples_for_bound_is_the_fewest_plants_for_the_bound(bound, confidence):
    n = samples_for_bound(bound, confidence)
    assert violation_bound(0, n, confidence) <= bound < violation_bound(0, n - 1, confidence)
    # the closed form, typed here: 1 - (1 - c)^(1/N)
    assert 1 - (1 - confidence) ** (1 / n) <= bound


def test_the_default_sample_counts_meet_their_rule():
    """validate's default: 0 violations bound P(violation) by 0.5 % at the default
    confidence (99 %); --fidelity high's by 1 %."""
    assert DEFAULT_CONFIDENCE == 0.99
    assert violation_bound(0, MONTE_CARLO_SAMPLES, DEFAULT_CONFIDENCE) <= 0.005
    assert violation_bound(0, HIFI_DEFAULT_SAMPLES, DEFAULT_CONFIDENCE) <= 0.01
    assert MONTE_CARLO_SAMPLES == 1000 and HIFI_DEFAULT_SAMPLES == 500
    assert math.isclose(samples_for_bound(0.005, 0.99), 919)


def test_validate_runs_the_sampled_loop_in_this_process_by_default(tmp_path):
    """Without --workers, the sampled loop runs in this process (its C kernel uses both
    cores; a pool only added its start-up), also when the run has several chunks; a
    high-fidelity run of more than VALIDATE_POOL_MIN_HIFI_CASES cases gets one worker per
    core (the rule itself)."""
    from tuner.analysis.defaults import VALIDATE_POOL_MIN_HIFI_CASES, validate_workers

    gains = tmp_path / "g.json"
    write_gains_file(gains, STABLE, TABLE1)
    cfg = tmp_path / "short.toml"
    cfg.write_text(HIFI_TOML, encoding="utf-8")
    out = _validate(tmp_path, "s", str(gains), "--config", str(cfg), "--samples", "300")
    assert json.loads((out / "montecarlo.json").read_text())["executor"] == "in-process (1 worker)"
    assert validate_workers("high", VALIDATE_POOL_MIN_HIFI_CASES - 1) == 1
    assert validate_workers("high", VALIDATE_POOL_MIN_HIFI_CASES) is None
    assert validate_workers("design", 10) is None
