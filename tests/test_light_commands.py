"""The light commands import only what they use (issue 23, item 3): no heavy module for any
``--help``, no cvxpy for migrate/export, and simulate without pyplot or scipy.stats (the
Sobol hold-out points from the cache, :func:`plant.uncertainty.sobol_points`, equal to
scipy's); the speed benchmark script runs and lists every row of the issue (no timing)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from plant._io import CACHE_VARIABLE
from plant.uncertainty import UncertaintyBox, sobol_points
from tests._shared import DATA

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "studies" / "benchmarks" / "bench_speed.py"
HEAVY = ("casadi", "cvxpy", "matplotlib", "scipy.signal")
ENTRY = "import sys; from tuner.cli import main; sys.exit(main(sys.argv[1:]))"


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(REPO), MPLBACKEND="Agg")  # CLTUNE_CACHE_DIR kept


def _loaded_after(argv: list[str], cwd: Path) -> list[str]:
    """The modules of ``HEAVY`` (and pyplot, scipy.stats/optimize) loaded once ``cltune ARGV`` ran
    in a fresh interpreter."""
    code = (
        "import contextlib, io, json, sys\n"
        "from tuner.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        f"    rc = main({argv!r})\n"
        f"names = {[*HEAVY, 'matplotlib.pyplot', 'scipy.stats', 'scipy.optimize']!r}\n"
        "print(json.dumps([rc, [m for m in names if m in sys.modules]]))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=cwd, env=_env(), capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    rc, loaded = json.loads(out.stdout.strip().splitlines()[-1])
    assert rc == 0, (argv, out.stderr)
    return loaded


def test_every_command_help_loads_no_heavy_module(tmp_path: Path) -> None:
    from tuner.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    commands = sorted(sub.choices)
    assert {"tune", "simulate", "export", "migrate", "validate", "rig"} <= set(commands)
    code = (
        "import contextlib, io, json, sys\n"
        "from tuner.cli import main\n"
        "seen = {}\n"
        f"for argv in [['--help']] + [[c, '--help'] for c in {commands!r}]:\n"
        "    with contextlib.redirect_stdout(io.StringIO()):\n"
        "        rc = main(argv)\n"
        f"    seen[' '.join(argv)] = [rc, [m for m in {HEAVY!r} if m in sys.modules]]\n"
        "print(json.dumps(seen))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=_env(), capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(seen) == len(commands) + 1
    assert {argv: v for argv, v in seen.items() if v != [0, []]} == {}


def test_migrate_and_export_load_no_cvxpy(tmp_path: Path) -> None:
    v2 = tmp_path / "gains.json"
    loaded = _loaded_after(
        ["migrate", str(DATA / "gains_v1_default_tune.json"), "--out", str(v2)], tmp_path
    )
    assert "cvxpy" not in loaded and "scipy.signal" not in loaded
    for to in ("c", "python"):
        loaded = _loaded_after(
            ["export", str(v2), "--to", to, "--out", str(tmp_path / to)], tmp_path
        )
        assert [m for m in loaded if m in ("cvxpy", "matplotlib", "scipy.signal")] == []


def test_simulate_loads_only_casadi_and_matplotlib_of_the_heavy_modules(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from tuner.tuning.config import load_tune_config

    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path / "cache"))
    cfg = load_tune_config()  # a run before this one stored the default hold-out points
    sobol_points(cfg.box.dimension, cfg.holdout_samples, cfg.holdout_seed)
    loaded = _loaded_after(["simulate", "--out", str(tmp_path / "s"), "-q"], tmp_path)
    assert [m for m in loaded if m not in ("casadi", "matplotlib")] == []
    assert (tmp_path / "s" / "response.png").stat().st_size > 0
    checked = json.loads((tmp_path / "s" / "gains.json").read_text())["validation"]["scenarios"]
    assert checked == {"holdout": cfg.holdout_samples, "corners": 2**cfg.box.dimension}


def _scipy_sobol(d: int, n: int, seed: int) -> np.ndarray:
    """The reference: scipy's scrambled Sobol points, drawn directly."""
    from scipy.stats import qmc

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return qmc.Sobol(d, scramble=True, seed=seed).random(n)


def test_sobol_points_are_scipys_drawn_or_cached(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import plant.uncertainty as unc

    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path))
    ref = _scipy_sobol(11, 37, 5)
    assert np.array_equal(sobol_points(11, 37, 5), ref)  # drawn, then stored
    (stored,) = (tmp_path / "samples").iterdir()
    assert "d11-n37-seed5" in stored.name
    monkeypatch.setattr(unc, "_draw_sobol", lambda *a: pytest.fail("not read from the cache"))
    assert np.array_equal(sobol_points(11, 37, 5), ref)
    box = UncertaintyBox.default()
    assert box.sample(37, seed=5) == box.at_unit(ref)


@pytest.mark.parametrize(
    "content",
    [b"not a numpy file", "shape", "range", "dtype"],
    ids=["garbage", "wrong shape", "out of the cube", "float32"],
)
def test_a_bad_sobol_cache_file_is_drawn_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, content: bytes | str
) -> None:
    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path))
    ref = _scipy_sobol(3, 8, 2)
    sobol_points(3, 8, 2)
    (path,) = (tmp_path / "samples").iterdir()
    bad = {"shape": ref[:4], "range": ref + 1.0, "dtype": ref.astype(np.float32)}
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        np.save(path, bad[content])
    assert np.array_equal(sobol_points(3, 8, 2), ref)
    assert np.array_equal(np.load(path), ref)  # and stored again


def test_sobol_points_cache_only_integer_seeds(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path))
    a, b = sobol_points(3, 8, None), sobol_points(3, 8, None)  # type: ignore[arg-type]
    assert not np.array_equal(a, b) and not (tmp_path / "samples").exists()
    assert np.array_equal(sobol_points(3, 8, np.int64(4)), _scipy_sobol(3, 8, 4))


def test_sobol_points_without_a_writable_cache(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a folder")
    monkeypatch.setenv(CACHE_VARIABLE, str(blocker))
    assert np.array_equal(sobol_points(4, 16, 9), _scipy_sobol(4, 16, 9))


def test_sobol_points_ignore_a_cache_folder_others_may_write(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A points file planted in a group-writable cache folder is not read (it would choose
    the tune's scenarios and hold-out set) and nothing is written there; the same file in a
    private folder is read (the cache works)."""
    import scipy

    shared = tmp_path / "shared"
    (shared / "samples").mkdir(parents=True)
    os.chmod(shared, 0o777)
    monkeypatch.setenv(CACHE_VARIABLE, str(shared))
    planted = np.full((8, 2), 0.5)
    path = (
        shared / "samples" / f"sobol-d2-n8-seed3-scipy{scipy.__version__}-numpy{np.__version__}.npy"
    )
    np.save(path, planted)
    assert np.array_equal(sobol_points(2, 8, 3), _scipy_sobol(2, 8, 3))
    assert np.array_equal(np.load(path), planted)  # not replaced either
    os.chmod(shared, 0o700)
    assert np.array_equal(sobol_points(2, 8, 3), planted)  # a private folder is trusted


def _bench_module():
    """studies/benchmarks/bench_speed.py as a module (registered: its dataclasses need it)."""
    if "bench_speed" not in sys.modules:
        spec = importlib.util.spec_from_file_location("bench_speed", BENCH)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules["bench_speed"] = module
        spec.loader.exec_module(module)
    return sys.modules["bench_speed"]


def test_bench_speed_help_runs() -> None:
    out = subprocess.run(
        [sys.executable, str(BENCH), "--help"], env=_env(), capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    for flag in ("--base-dir", "--repeats", "--quick", "--rows", "--gains", "--ci"):
        assert flag in out.stdout


def test_bench_speed_lists_every_row_of_the_issue() -> None:
    bench = _bench_module()
    # issue 23, "Benchmarks": hifi per plant and its 10 000 plant run (time, memory), the
    # sampled loop's 10 000 plants, pareto, tune, --help, export, simulate, .ci/run
    assert bench.ROW_KEYS == (
        "hifi",
        "hifi-10k",
        "hifi-10k-mem",
        "sampled",
        "pareto",
        "tune",
        "help",
        "export",
        "simulate",
        "ci",
    )
    targets = {r.key: r.target for r in bench.ROWS}
    assert targets["hifi"] == "<= 10 ms and >= 20x" and targets["ci"] == "<= 300 s"
    assert targets["help"] == targets["export"] == "<= 0.6 s"
    # the targets as tests of (base, new)
    passes = {r.key: r.passes for r in bench.ROWS}
    assert passes["hifi"](0.21, 0.009) and not passes["hifi"](0.1, 0.009)
    assert passes["simulate"](5.3, 1.5) and not passes["simulate"](5.3, 1.51)
    assert passes["hifi-10k-mem"](None, 1.9) and not passes["hifi-10k-mem"](None, 2.1)
    assert set(bench.GROUPS) == {k for k in bench.ROW_KEYS if not k.endswith("-mem")}


@pytest.mark.parametrize(
    ("argv", "rows"),
    [
        ([], {"tune", "hifi", "hifi-10k", "sampled", "pareto", "help", "export", "simulate"}),
        (["--quick"], {"tune", "hifi", "sampled", "help", "export", "simulate"}),
        (["--rows", "help,simulate"], {"help", "simulate"}),
        (["--rows", "export", "--gains", "g.json"], {"export"}),
        (["--rows", "export"], {"export", "tune"}),
        (["--ci", "--rows", "help"], {"help", "ci"}),
    ],
)
def test_bench_speed_row_selection(argv: list[str], rows: set[str]) -> None:
    assert _bench_module().parse_args(argv).wanted == rows
