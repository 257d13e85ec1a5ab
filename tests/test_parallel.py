"""The batch path (closed_loop.simulate_records / simulate_metrics) and the executors.

Cross-checks:

* the compiled batch records against ``simulate`` (the reference single-record path) and
  against CasADi's virtual machine, value for value;
* batch metrics against ``SimulationResult.metrics()`` of each record;
* the same metrics from the in-process executor, a local process pool and a Dask
  ``LocalCluster``, and for different task sizes: identical numbers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant.errors import ConfigError
from plant.uncertainty import UncertaintyBox
from tuner.control.cl_gains import CLGains
from tuner.control.cl_law import cl_law
from tuner.sim.closed_loop import (
    SimulationSpec,
    batch_backend,
    simulate,
    simulate_metrics,
    simulate_records,
)
from tuner.sim.metrics import METRIC_NAMES
from tuner.sim.parallel import (
    DaskExecutor,
    LocalPoolExecutor,
    SerialExecutor,
    evaluate_metrics,
    make_executor,
)

SPEC = SimulationSpec(duration=1.0)
BOX = UncertaintyBox.default()


@pytest.fixture(scope="module")
def plants():
    ps = BOX.sample(12, seed=5)
    return ps, np.array([p.to_vector() for p in ps])


@pytest.fixture(scope="module")
def K_rows(plants):
    _, P = plants
    laws = [cl_law(), cl_law(CLGains(epsilon=2.2, c0=2.8)), cl_law(CLGains(epsilon=0.5, c0=1.0))]
    return np.array([laws[i % 3].K for i in range(P.shape[0])])


def _metrics_of(result) -> np.ndarray:
    m = result.metrics()
    return np.array([getattr(m, k) for k in METRIC_NAMES])


@pytest.mark.parametrize("jit", [True, False])
@pytest.mark.slow
def test_records_equal_simulate(plants, K_rows, jit):
    ps, P = plants
    t, R = simulate_records(K_rows, P, SPEC, jit=jit)
    assert R.shape == (P.shape[0], 3, SPEC.n_steps + 1)
    for i in (0, 4, 11):
        from tuner.control.linear_law import LinearLaw

        r = simulate(LinearLaw(name="k", K=K_rows[i]), ps[i], SPEC)
        np.testing.assert_allclose(t, r.t, rtol=0, atol=1e-15)
        np.testing.assert_allclose(R[i, 0], r.tip, rtol=0, atol=1e-13)
        np.testing.assert_allclose(R[i, 1], r.alpha, rtol=0, atol=1e-13)
        np.testing.assert_allclose(R[i, 2], r.v_cmd, rtol=0, atol=1e-11)


def test_compiled_and_vm_agree(plants, K_rows):
    _, P = plants
    _, R1 = simulate_records(K_rows, P, SPEC, jit=True)
    _, R2 = simulate_records(K_rows, P, SPEC, jit=False)
    np.testing.assert_allclose(R1, R2, rtol=0, atol=1e-12)
    assert batch_backend(SPEC, jit=False) == "CasADi VM"


def test_batch_metrics_equal_record_metrics(plants, K_rows):
    ps, P = plants
    M = simulate_metrics(K_rows, P, SPEC, chunk=5)
    from tuner.control.linear_law import LinearLaw

    for i in range(P.shape[0]):
        ref = _metrics_of(simulate(LinearLaw(name="k", K=K_rows[i]), ps[i], SPEC))
        np.testing.assert_array_equal(np.isinf(M[i]), np.isinf(ref))
        fin = np.isfinite(ref)
        np.testing.assert_allclose(M[i][fin], ref[fin], rtol=1e-9, atol=1e-12)


def test_one_K_for_all_plants(plants):
    _, P = plants
    K = cl_law().K
    np.testing.assert_array_equal(
        simulate_metrics(K, P, SPEC), simulate_metrics(np.tile(K, (P.shape[0], 1)), P, SPEC)
    )


def test_task_size_does_not_change_results(plants, K_rows):
    _, P = plants
    a = evaluate_metrics(K_rows, P, SPEC, task_size=5)
    b = evaluate_metrics(K_rows, P, SPEC, task_size=100)
    np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_local_pool_equals_in_process(plants, K_rows):
    _, P = plants
    serial = evaluate_metrics(K_rows, P, SPEC, executor=SerialExecutor(), task_size=4)
    with LocalPoolExecutor(2) as pool:
        pooled = evaluate_metrics(K_rows, P, SPEC, executor=pool, task_size=4)
        assert "2 workers" in pool.describe()
    np.testing.assert_array_equal(serial, pooled)


@pytest.mark.slow
def test_dask_local_cluster_equals_in_process(plants, K_rows):
    import distributed  # in the test extra: a missing install must fail, not skip

    _, P = plants
    serial = evaluate_metrics(K_rows, P, SPEC, task_size=4)
    with (
        distributed.LocalCluster(
            processes=False, n_workers=1, threads_per_worker=2, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        ex = DaskExecutor(client=client)
        assert "dask" in ex.describe()
        dasked = evaluate_metrics(K_rows, P, SPEC, executor=ex, task_size=4)
        ex.close()  # the client belongs to the test: not closed by the executor
        assert client.status == "running"
    np.testing.assert_array_equal(serial, dasked)


def test_make_executor_choices():
    assert isinstance(make_executor(1), SerialExecutor)
    ex = make_executor(2)
    assert isinstance(ex, LocalPoolExecutor) and ex.workers == 2
    ex.close()


@pytest.mark.parametrize("workers", [0, -3])
def test_bad_workers(workers):
    with pytest.raises(ConfigError, match=r"^workers: expected a whole number >= 1"):
        make_executor(workers)
    with pytest.raises(ConfigError, match=r"^workers: expected a whole number >= 1"):
        LocalPoolExecutor(workers)


@pytest.mark.slow
def test_unreachable_scheduler_is_one_clear_error():
    with pytest.raises(ConfigError, match=r"^scheduler: cannot connect to 'tcp://127.0.0.1:9'"):
        DaskExecutor("tcp://127.0.0.1:9", timeout=0.5)


def test_bad_batch_shapes(plants):
    _, P = plants
    with pytest.raises(ConfigError, match=r"P: expected parameter rows of shape"):
        simulate_metrics(cl_law().K, P[:, :5], SPEC)
    with pytest.raises(ConfigError, match=r"K: expected 4 finite gains or one row per scenario"):
        simulate_metrics(np.ones((3, 4)), P, SPEC)
    with pytest.raises(ConfigError, match=r"task_size: expected a whole number >= 1"):
        evaluate_metrics(cl_law().K, P, SPEC, task_size=0)
    with pytest.raises(ConfigError, match=r"P: expected parameter rows"):
        evaluate_metrics(cl_law().K, np.zeros((0, 11)), SPEC)


def test_unsettled_records_report_inf(plants):
    """The paper's gains do not settle within 1 s: inf, never a good-looking number."""
    _, P = plants
    M = simulate_metrics(cl_law().K, P, SPEC)
    assert np.all(M[:, METRIC_NAMES.index("settling_time_s")] == math.inf)
