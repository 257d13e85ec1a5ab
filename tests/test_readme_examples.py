"""Every ``cltune ...`` example in README.md runs and exits with the code the README gives
it (issue 19, item 10).

The commands are read from README.md's ``bash`` code blocks (a ``&&`` chain runs in order and
stops at the first non-zero exit, as the shell does) and run in-process (``tuner.cli.main``)
with the working directory set to a fresh folder, so ``runs/...`` outputs land there and
each example finds the files an earlier example wrote, in README order
(``runs/t2/gains.json``, ``runs/e20c5/gains.json``, ``runs/pulse/log.csv``, ``runs/p.toml``).
The examples that name a ``runs/`` path run in one folder, the others (which need no earlier
example's file) in a second one, so two pytest-xdist workers can run them side by side. The
test supplies the two files the README leaves to the reader: ``OLD.json`` (the
version-1 gains file in tests/data) and ``my_study.toml`` (the tiny spec study,
``tests/_configs.TINY_SPEC``).

To keep CI short, the examples in :data:`OVERLAID` run **with ``--config`` added** (every
flag the README gives is still passed): the README's ``--out runs/t2`` tune (whose gains the
later examples read), the other flag demonstrations of ``tune`` and ``cltune pareto`` with the
tiny spec study (3 scenarios in a narrow box instead of the default study's 32 in the full
box), and ``cltune tune --model design`` with :data:`QUICK_DEFAULT_BOX` (the default box, a
smaller tune). ``cltune tune`` (exits 0) and ``cltune tune --mode epsilon,c0`` (exits 4,
naming the binding limits) run exactly as written, on the default study. The rest read
``runs/t2/gains.json``, which is the tiny study's result, and run as written.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shlex
import shutil
from pathlib import Path

import pytest
from _configs import TINY_SPEC

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
OLD_V1 = ROOT / "tests" / "data" / "gains_v1_default_tune.json"


def readme_commands(text: str) -> list[list[str]]:
    """The ``cltune`` command chains of the ``bash`` blocks of ``text``, in order and without
    repeats: one list per line (the ``&&`` parts that start with ``cltune``), comments off."""
    chains: list[list[str]] = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.splitlines():
            code = "" if line.lstrip().startswith("#") else line.split(" #", 1)[0]
            parts = [p.strip() for p in code.split("&&")]
            chain = [p for p in parts if p.startswith("cltune")]
            if chain and chain not in chains:
                chains.append(chain)
    return chains


COMMANDS = readme_commands(README.read_text(encoding="utf-8"))
FAST = {
    "cltune --help",
    "cltune simulate",
    "cltune simulate --controller pfl",
    "cltune simulate --controller lqr --lqr-q 200 200 1 1 --lqr-r 1",
    "cltune migrate OLD.json --out NEW.json",
}
"""Examples that need no earlier example's output and take a few seconds: not slow, each in
its own folder."""
QUICK_DEFAULT_BOX = """
[experiment]
duration_s = 2.0
[tune]
scenarios = 4
multistart = 0
holdout_samples = 8
max_iter = 40
"""
"""The default study's box, loop and corners with a short, small tune (4 scenarios, 2 s
records, no multistart): ``--model design`` from the default study takes 5 min here, and
what the README says of it (exit 4, spillover-unstable at box corners) needs only the box."""
OVERLAID = {
    "cltune tune --peak-alpha-max 8 --overshoot-max 2 --steps 50,30,10": "tiny",
    "cltune tune --aggregate cvar --scenarios 64 --seed 2 --out runs/t2": "tiny",
    "cltune tune -q": "tiny",
    "cltune tune --params runs/p.toml": "tiny",
    "cltune pareto": "tiny",
    "cltune tune --model design": "quick",
}
"""Examples run with ``--config`` added: ``tiny`` (tests/_configs.TINY_SPEC) or ``quick``
(:data:`QUICK_DEFAULT_BOX`); the module docstring says why."""
EXIT: dict[str, tuple[set[int], str]] = {
    "cltune tune --mode epsilon,c0": (
        {4},
        "README: exits 4 from the default start, the report naming the binding limit",
    ),
    "cltune tune --model design": (
        {4},
        "README: exits 4, the design-model gains fail the check on the loop that runs",
    ),
    "cltune certify runs/t2/gains.json": (
        {0, 3},
        "README: 0 certified, 3 not certified (the default gains: no common Lyapunov function)",
    ),
    "cltune certify runs/t2/gains.json --model design": (
        {0, 3},
        "README: 0 certified, 3 not certified (runs/t2 holds the tiny study's gains, not the "
        "default ones the README's design-model certificate is about)",
    ),
    "cltune robustness runs/t2/gains.json": (
        {0, 3},
        "docs/design.md section 6: robustness exits 3 when not certified",
    ),
    "cltune validate runs/t2/gains.json": (
        {0, 10},
        "README: validate exits 10 when a plant misses the gains file's spec",
    ),
    "cltune validate runs/t2/gains.json --fidelity high --samples 16": (
        {0, 10},
        "README: --fidelity high exits 10 on a fail",
    ),
}
"""Examples whose README gives an exit code other than 0 (every other one must exit 0)."""


def _run(cmd: str, cwd: Path, config: Path | None) -> tuple[int, str, str]:
    """``cmd`` (one README command) in ``cwd``, in-process; ``config``: added as --config."""
    from tuner.cli import main

    argv = shlex.split(cmd)[1:]
    if config is not None:
        argv += ["--config", str(config)]
    out, err = io.StringIO(), io.StringIO()
    old = Path.cwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:  # argparse's --help
                code = int(exc.code or 0)
    finally:
        os.chdir(old)
    return code, out.getvalue(), err.getvalue()


def _folder(root: Path) -> tuple[Path, dict[str, Path]]:
    """A working folder with the files the README leaves to the reader, and the overlays."""
    root.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(OLD_V1, root / "OLD.json")
    (root / "my_study.toml").write_text(TINY_SPEC, encoding="utf-8")
    overlays = {"tiny": root / "tiny.toml", "quick": root / "quick.toml"}
    overlays["tiny"].write_text(TINY_SPEC, encoding="utf-8")
    overlays["quick"].write_text(QUICK_DEFAULT_BOX, encoding="utf-8")
    return root, overlays


def _check(cmd: str, result: tuple[int, str, str]) -> None:
    code, stdout, stderr = result
    allowed, why = EXIT.get(cmd, ({0}, "README: 0"))
    assert code in allowed, f"{cmd}: exit {code}, expected {sorted(allowed)} ({why})\n{stderr}"
    assert "Traceback" not in stderr, stderr
    if cmd != "cltune --help":
        assert stdout.strip(), f"{cmd}: printed no result"


def test_the_readme_has_the_examples_this_test_names() -> None:
    # a renamed example must be renamed here too, or its expectation would go unchecked
    flat = {c for chain in COMMANDS for c in chain}
    assert len(flat) >= 25
    assert FAST | set(OVERLAID) | set(EXIT) <= flat


@pytest.mark.parametrize("cmd", sorted(FAST))
def test_fast_readme_example_runs(cmd, tmp_path) -> None:
    cwd, _ = _folder(tmp_path)
    _check(cmd, _run(cmd, cwd, None))


def lane(chain: list[str]) -> str:
    """``files`` for a chain that names a ``runs/`` path (it writes a file a later example
    reads, or reads one), else ``alone`` (it needs nothing an earlier example wrote)."""
    return "files" if any("runs/" in cmd for cmd in chain) else "alone"


def _run_lane(name: str, root: Path) -> dict[str, tuple[int, str, str]]:
    """Every README example not in FAST whose chain is in lane ``name``, in README order, in
    one folder: command -> result (a chain's later parts are absent when an earlier part
    failed, as in the shell)."""
    cwd, overlays = _folder(root)
    results: dict[str, tuple[int, str, str]] = {}
    for chain in COMMANDS:
        if lane(chain) != name:
            continue
        for cmd in chain:
            if cmd in FAST and len(chain) == 1:
                continue
            overlay = overlays[OVERLAID[cmd]] if cmd in OVERLAID else None
            results[cmd] = _run(cmd, cwd, overlay)
            if results[cmd][0] != 0:
                break
    results["__cwd__"] = (0, str(cwd), "")
    return results


# The two lanes are independent, so the two pytest-xdist workers (README) run one each:
# the whole README in one folder took a worker about as long as the rest of the suite.
@pytest.fixture(scope="module")
def readme_files(tmp_path_factory) -> dict[str, tuple[int, str, str]]:
    """The examples that share ``runs/`` files (``runs/t2``, ``runs/pulse``, ...)."""
    return _run_lane("files", tmp_path_factory.mktemp("readme-files"))


@pytest.fixture(scope="module")
def readme_alone(tmp_path_factory) -> dict[str, tuple[int, str, str]]:
    """The examples that need no earlier example's files (the default tunes, pareto, ...)."""
    return _run_lane("alone", tmp_path_factory.mktemp("readme-alone"))


SLOW = [
    pytest.param(c, lane(chain), marks=pytest.mark.xdist_group(f"readme-{lane(chain)}"), id=c)
    for chain in COMMANDS
    for c in chain
    if not (c in FAST and len(chain) == 1)
]


@pytest.mark.slow
@pytest.mark.parametrize(("cmd", "lane_name"), SLOW)
def test_readme_example_runs(cmd, lane_name, request) -> None:
    results = request.getfixturevalue(f"readme_{lane_name}")
    assert cmd in results, f"{cmd}: not run (an earlier part of its && chain failed)"
    _check(cmd, results[cmd])


@pytest.mark.slow
@pytest.mark.xdist_group("readme-alone")
def test_failed_readme_tunes_name_the_binding_limit(readme_alone) -> None:
    # the two README tunes that exit 4 say which limit binds on stdout; the spec tune's
    # failed-report.md and failed-metrics.json list every limit with its value and bound
    cwd = Path(readme_alone["__cwd__"][1])
    code, stdout, _ = readme_alone["cltune tune --mode epsilon,c0"]
    assert code == 4 and "binding (compensate): " in stdout
    out = cwd / re.search(r"^wrote (\S+)/ \(gains\.json not written\)$", stdout, re.M)[1]
    report = (out / "failed-report.md").read_text(encoding="utf-8")
    for limit in ("overshoot", "peak deflection (gauge)", "peak deflection (true)"):
        assert f"| {limit} | <= " in report, limit
    assert "| decay, tuning scenarios | >= 0.1 1/s |" in report
    families = json.loads((out / "failed-metrics.json").read_text(encoding="utf-8"))["families"]
    assert all(any(r["binds"] for r in f["limits"]) for f in families.values())
    code, stdout, _ = readme_alone["cltune tune --model design"]
    assert code == 4 and "spectral radius" in stdout
