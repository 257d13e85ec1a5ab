"""Shared test helpers: the in-process command-line runner and the tiny-study loader.

``_cli.run_cli(argv, capsys)`` (also the fixture ``cli``) runs ``tuner.cli.main`` in this process
and returns (exit code, stdout, stderr); ``study_config(text)`` writes a study TOML to a
fresh folder and loads it as a :class:`~tuner.tuning.config.TuneConfig` (the tiny studies are
in ``_configs``); ``gains_file`` is a validated file of ``_shared.GOOD``.

Shared constants live in helper modules the tests import: ``_shared`` (Table 1 as the code's
defaults, the step, named gain sets, validation records), ``_configs`` (tiny study TOML),
``_reference`` (the paper's Table 1 and formulas typed by hand, independent of the code).

Slow tests carry ``@pytest.mark.slow`` (``--strict-markers`` refuses unknown marks);
``pytest -m "not slow"`` is the fast local loop, CI runs every test (README, "Set-up"), on
both cores with pytest-xdist (``-n 2``; plain ``pytest`` works too); the hook at the end
groups and orders the tests for it.

Every test process uses one BLAS thread, as ``cltune`` does (``tuner/cli/_blas.py``, run here
before any test module imports numpy; a thread count set by the user is kept): two xdist
workers with two OpenBLAS threads each would oversubscribe the two cores.
"""

from __future__ import annotations

import runpy
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from _cli import run_cli

ROOT = Path(__file__).resolve().parents[1]
runpy.run_path(str(ROOT / "tuner" / "cli" / "_blas.py"))  # not `import`: tuner.cli is heavy


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str]) -> Callable[[list[str]], tuple[int, str, str]]:
    """``cli(argv)`` -> (exit code, stdout, stderr) of ``cltune argv``, run in-process."""
    return lambda argv: run_cli(argv, capsys)


@pytest.fixture(scope="session")
def study_config(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Any]:
    """``study_config(text, overrides=None)``: write ``text`` as ``tiny.toml`` in a fresh
    folder and return ``load_tune_config`` of it (a :class:`TuneConfig`)."""
    from tuner.tuning.config import load_tune_config

    def load(text: str, overrides: dict[str, Any] | None = None) -> Any:
        path = tmp_path_factory.mktemp("study") / "tiny.toml"
        path.write_text(text, encoding="utf-8")
        return load_tune_config(path, overrides=overrides)

    return load


@pytest.fixture(scope="module")
def gains_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A gains file of ``_shared.GOOD`` on Table 1 with the ``PASSED`` record (one per module)."""
    from _shared import GOOD, PASSED, TABLE1

    from tuner.control.gains_file import write_gains_file

    path = tmp_path_factory.mktemp("gains") / "gains.json"
    write_gains_file(path, GOOD, TABLE1, validation=PASSED)
    return path


SHARED = {
    "test_certificate.py": {"good", "bad", "sampled_good"},
    "test_export.py": {"sequences"},
    "test_hifi_validate.py": {"loaded"},
    "test_identify.py": {"logs"},
    "test_montecarlo.py": {"mc"},
    "test_optimiser.py": {"problems", "results"},
    "test_pareto.py": {"problem", "warm", "run"},
    "test_sensitivity.py": {"result"},
    "test_spec_tuning.py": {"tiny_job"},
    "test_tune_cli.py": {"base_run"},
}
"""The module-scoped fixtures that take seconds (a tune, a certificate, simulated rig runs),
by test file: under xdist the tests that use one run on one worker (cheap fixtures, such as
a gains file, are simply made again on the other worker). A test file can also mark its
tests ``xdist_group`` itself (test_readme_examples.py: one group per folder of examples)."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Spread the suite over pytest-xdist's workers (``--dist loadgroup``, pyproject.toml).

    The tests of a module that use one of its :data:`SHARED` fixtures form one group
    (``xdist_group``: one worker runs them, so the fixture is computed once, not once per
    worker); every other test is a unit of its own. In a worker, the units are ordered by
    their number of slow tests, most first (the longest work starts first and the short tests
    fill the end; otherwise in pytest's order). A plain run keeps pytest's order."""
    for item in items:
        module = item.nodeid.split("::")[0]
        if SHARED.get(Path(module).name, set()) & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.xdist_group(module))
    if not hasattr(config, "workerinput"):
        return
    units: dict[str, list[pytest.Item]] = {}
    for item in items:
        mark = item.get_closest_marker("xdist_group")
        units.setdefault(mark.args[0] if mark else item.nodeid, []).append(item)
    ordered = sorted(
        units.values(),
        key=lambda unit: -sum(i.get_closest_marker("slow") is not None for i in unit),
    )
    items[:] = [item for unit in ordered for item in unit]
