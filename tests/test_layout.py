"""The layout of the project and the top-level API (docs/design.md, "Layers").

``import tuner`` is lazy and has no side effects (checked in a fresh interpreter, through
``sys.modules`` and matplotlib's backend); every name ``tuner`` exports resolves to the
object of its module; the README's layout table, the import-linter layers and the
command table of docs/design.md match the folders and the parser.
"""

from __future__ import annotations

import importlib
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

import tuner

REPO = Path(__file__).resolve().parents[1]

USER_API = (
    "tune run_tune_job simulate simulate_batch load_gains_file write_gains_file "
    "load_tune_config TuneConfig TuneResult CLGains PAPER_GAINS LinearLaw step_metrics "
    "StepMetrics SimulationSpec SimulationResult certify certify_design Certificate "
    "SampledCertificate run_monte_carlo "
    "validate_high_fidelity run_rig CltuneError ConfigError GainsError GainsFileError "
    "SolverError RigError RigUnavailableError"
).split()
"""Names the top-level API must offer (issue 12, "No side effects on import")."""

BUILDERS = {"build_problem", "cl_construction", "closed_loop_rhs", "trajectory_function"}
"""CasADi builders: not part of the API (import them from their modules)."""


def _fresh_python(code: str, **env: str) -> str:
    """stdout of ``python -c code`` in a fresh interpreter with this checkout first on the
    path, without MPLBACKEND unless given in ``env``."""
    environ = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    environ["PYTHONPATH"] = os.pathsep.join([str(REPO), environ.get("PYTHONPATH", "")])
    environ.update(env)
    done = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env=environ,
        cwd=REPO,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def _packages(root: str) -> set[str]:
    """Dotted names of the subpackages (folders with ``__init__.py``) of ``root`` (dotted)."""
    folder = REPO.joinpath(*root.split("."))
    return {f"{root}.{p.name}" for p in folder.iterdir() if (p / "__init__.py").is_file()}


# --------------------------------------------------------------------------- import tuner
def test_import_tuner_loads_neither_casadi_cvxpy_nor_matplotlib() -> None:
    heavy = "('casadi', 'cvxpy', 'matplotlib')"
    code = f"import sys, tuner; print([m for m in {heavy} if m in sys.modules])"
    assert _fresh_python(code) == "[]"


def test_import_tuner_keeps_the_default_matplotlib_backend() -> None:
    default = _fresh_python("import matplotlib; print(matplotlib.get_backend())")
    assert _fresh_python("import tuner, matplotlib; print(matplotlib.get_backend())") == default


@pytest.mark.slow
def test_importing_any_module_keeps_the_users_backend() -> None:
    """No module calls ``matplotlib.use`` when imported (it would switch a notebook's
    backend): import every module of plant and tuner with the user's choice set."""
    code = (
        "import importlib, pkgutil, matplotlib, plant, tuner\n"
        "for pkg in (plant, tuner):\n"
        "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        importlib.import_module(m.name)\n"
        "print(matplotlib.get_backend())"
    )
    assert _fresh_python(code, MPLBACKEND="svg") == "svg"


# --------------------------------------------------------------------------- the API
def test_every_name_of_the_api_map_resolves_to_its_module() -> None:
    for name, where in tuner._API.items():
        module, _, attribute = where.partition(":")
        value = getattr(importlib.import_module(module), attribute or name, None)
        assert value is not None, f"tuner.{name}: {module} has no {attribute or name}"
        assert getattr(tuner, name) is value, name


def test_all_is_the_user_facing_api() -> None:
    assert tuner.__all__ == sorted(tuner._API)
    assert set(USER_API) <= set(tuner.__all__)
    assert not BUILDERS & set(tuner.__all__)
    assert set(tuner.__all__) <= set(dir(tuner))


def test_the_plain_names_are_the_defaults() -> None:
    """tuner.tune is the tune job (the spec objective on the sampled loop by default),
    tuner.certify the sampled-loop certificate, tuner.simulate cltune simulate's model."""
    from tuner.analysis.certificate import certify, certify_sampled
    from tuner.sim.closed_loop import simulate
    from tuner.tuning.job import tune_study

    assert tuner.tune is tune_study
    assert tuner.certify is certify_sampled and tuner.certify_design is certify
    assert tuner.simulate is simulate
    for legacy in ("TuneProblem", "build_problem", "cl_gain_function", "trajectory_function"):
        assert not hasattr(tuner, legacy), legacy


def test_an_unknown_name_is_an_attribute_error() -> None:
    with pytest.raises(AttributeError, match="module 'tuner' has no attribute 'nosuch'"):
        _ = tuner.nosuch
    with pytest.raises(ImportError, match="nosuch"):
        exec("from tuner import nosuch", {})


# --------------------------------------------------------------------------- the layout
def test_readme_layout_table_matches_the_folders() -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    listed = set(re.findall(r"^\| `([a-z_]+(?:/[a-z_]+)?)/` \|", readme, flags=re.M))
    packages = {name.replace(".", "/") for name in _packages("tuner")}
    assert {row for row in listed if row.startswith("tuner/")} == packages
    assert {"plant", "studies", "docs", "tests"} <= listed


def _contracts() -> dict[str, dict]:
    """The import-linter contracts of pyproject.toml by id."""
    config = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    return {c["id"]: c for c in config["tool"]["importlinter"]["contracts"]}


def _modules(root: str) -> set[str]:
    """Dotted names of the top-level modules and subpackages of ``root`` (no ``__init__``)."""
    folder = REPO.joinpath(*root.split("."))
    files = {f"{root}.{p.stem}" for p in folder.glob("*.py") if p.stem != "__init__"}
    return files | _packages(root)


def test_the_import_layers_are_a_strict_order_of_every_subpackage() -> None:
    """One module per layer (no ``:`` or ``|`` siblings that may import each other), every
    subpackage of tuner and ``tuner.progress`` (at the bottom) in one layer, ``tuner.controller``
    outside the layers (its own contract)."""
    layers = _contracts()["layers"]["layers"]
    assert not [layer for layer in layers if re.search(r"[|:]", layer)]
    assert sorted(layers) == sorted(_packages("tuner") | {"tuner.progress"})
    assert layers[-1] == "tuner.progress"
    assert _modules("tuner") - set(layers) == {"tuner.controller"}


def test_the_design_doc_draws_the_import_layers_of_the_contract() -> None:
    design = (REPO / "docs" / "design.md").read_text(encoding="utf-8")
    section = design[design.index("## 7. Layers") : design.index("## 8.")]
    drawn = re.findall(r"^ {4}(tuner\.[a-z_]+)\b.*$", section, flags=re.M)
    assert drawn == _contracts()["layers"]["layers"]
    assert "may import each other" not in section


RUNTIME = {
    "tuner.control.gains_format",
    "tuner.control.sampled_law",
    "tuner.control.cl_closed_form",
    "tuner.control.cl_gains",
    "tuner.control.linear_law",
    "plant._io",
    "plant._lazy",
    "plant.errors",
    "plant.parameters",
    "plant.sensors",
    "plant.validation",
}
"""What ``tuner.controller`` may import: the gains format, the sampled law and the modules of
cltune these two import."""


def test_the_controller_contract_forbids_every_module_it_does_not_need() -> None:
    """A module added to tuner or plant later is forbidden to the controller unless listed
    here: the forbidden list and :data:`RUNTIME` cover every module, without overlap."""
    contract = _contracts()["controller-runtime-only"]
    assert contract["type"] == "forbidden" and contract["source_modules"] == ["tuner.controller"]
    forbidden = set(contract["forbidden_modules"])
    control = _modules("tuner.control")
    every = (_modules("tuner") - {"tuner.control", "tuner.controller"}) | control
    assert not forbidden & RUNTIME
    assert forbidden | RUNTIME == every | _modules("plant")


def test_design_doc_lists_every_command(cli) -> None:
    code, out, _ = cli(["--help"])
    assert code == 0
    commands = set(re.findall(r"^ {4}([a-z]+)(?: |$)", out, flags=re.M))
    design = (REPO / "docs" / "design.md").read_text(encoding="utf-8")
    documented = set(re.findall(r"^\| `cltune ([a-z]+)", design, flags=re.M))
    assert commands and documented == commands


SPLIT_MODULES = (
    "plant/rig",
    "plant/hifi_sim.py",
    "tuner/sim/closed_loop.py",
    "tuner/sim/native.py",
    "tuner/sim/statespace.py",
    "tuner/hardware/identify.py",
    "tuner/hardware/identify_fits.py",
    "tuner/hardware/identify_signals.py",
    "tuner/hardware/runner.py",
)
"""The modules split in issue 21 (rig, closed loop, identification, long functions)."""


def test_split_modules_keep_files_and_functions_short() -> None:
    """No file of :data:`SPLIT_MODULES` over 1000 lines, no function over 80 (docstring
    included, as measured from ``def`` to its last line)."""
    import ast

    files = []
    for m in SPLIT_MODULES:
        files += [REPO / m] if m.endswith(".py") else sorted((REPO / m).glob("*.py"))
    assert len(files) >= len(SPLIT_MODULES)
    long = []
    for f in files:
        text = f.read_text(encoding="utf-8")
        assert text.count("\n") <= 1000, f"{f.relative_to(REPO)}: over 1000 lines"
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                if node.end_lineno - node.lineno + 1 > 80:
                    long.append(f"{f.relative_to(REPO)}:{node.lineno} {node.name}")
    assert not long, long


# --------------------------------------------------------------------------- CI
def test_ci_runs_the_readmes_test_command_on_both_cores() -> None:
    """``.ci/run`` runs the README's test command exactly, every test with pytest-xdist on
    two workers (issue 23, item 5), and the test extras install pytest-xdist."""
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    (command,) = re.findall(r"^python -m pip install -e '\.\[test\]' && (.+)$", readme, re.M)
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert [line for line in ci if "pytest" in line] == [command]
    assert command.startswith("python -m pytest -q -n 2")
    assert " -m " not in command.removeprefix("python -m pytest")  # the slow tests run too
    extras = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    assert any(
        r.startswith("pytest-xdist") for r in extras["project"]["optional-dependencies"]["test"]
    )


def test_the_shared_fixtures_conftest_groups_exist() -> None:
    """Each fixture ``conftest.SHARED`` keeps on one xdist worker is a module-scoped fixture
    of its test file (a renamed one would silently be made again on every worker)."""
    from conftest import SHARED

    for name, fixtures in SHARED.items():
        text = (REPO / "tests" / name).read_text(encoding="utf-8")
        for fixture in fixtures:
            assert re.search(rf'@pytest\.fixture\(scope="module"\)\ndef {fixture}\(', text), (
                f"{name}: no module-scoped fixture {fixture}"
            )
