"""The speed issue's benchmarks (issue 23): every row against a14dc33's code, in one run.

Each row is measured for the baseline (the code of ``--base-commit``, default a14dc33, from a
git worktree this script adds in a temp folder and removes at the end, or ``--base-dir``) and
for this tree, alternately (base, new, base, new, ...), and the median of ``--repeats`` runs
is printed with the ratio base/new, the issue's target and [PASS]/[FAIL]. A command runs in a
fresh interpreter as a user would run it (``python -c "...main(sys.argv[1:])" ARGS`` with
PYTHONPATH on that code), in a temp folder; a library row (the sampled-loop Monte Carlo) is
timed inside a fresh interpreter around the library call. Nothing is asserted.

Run from the repository root::

    python studies/benchmarks/bench_speed.py            # every row but --ci, ~10-15 min
    python studies/benchmarks/bench_speed.py --quick    # smoke test: tiny N, 1 repeat
    python studies/benchmarks/bench_speed.py --rows help,export,simulate --repeats 5
    python studies/benchmarks/bench_speed.py --ci       # adds the .ci/run test step (slow)

G, the gains file of the validate/export rows, is each code's own ``cltune tune`` output
(the tune row; both shipped K are printed, "same gains" when they agree to 1e-9), or
``--gains FILE`` for both codes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
BASE_COMMIT = "a14dc33"
ENTRY = "import sys; from tuner.cli import main; sys.exit(main(sys.argv[1:]))"
GIB = 2**30


@dataclass(frozen=True)
class Row:
    """One benchmark row: its key (for ``--rows``), label, unit, the issue's target as text
    and as a test of (base, new) figures, and whether the baseline is measured too."""

    key: str
    label: str
    unit: str
    target: str
    passes: Callable[[float | None, float], bool]
    baseline: bool = True


def _at_most(limit: float) -> Callable[[float | None, float], bool]:
    return lambda base, new: new <= limit


def _hifi_pass(base: float | None, new: float) -> bool:
    return new <= 10e-3 and (base is None or base / new >= 20.0)


# The "Benchmarks" list, one row each (tests/test_light_commands.py checks it is whole)
ROWS: tuple[Row, ...] = (
    Row("hifi", "validate --fidelity high, per plant", "s", "<= 10 ms and >= 20x", _hifi_pass),
    Row("hifi-10k", "validate --fidelity high --samples 10000", "s", "< 120 s", _at_most(120.0)),
    Row("hifi-10k-mem", "  its peak memory [GiB], largest process", "GiB", "< 2 GiB", _at_most(2)),
    Row("sampled", "sampled loop, 10 000 plants x 4 s (compute)", "s", "<= 3 s", _at_most(3.0)),
    Row("pareto", "cltune pareto", "s", "<= 45 s", _at_most(45.0)),
    Row("tune", "cltune tune (default)", "s", "<= 15 s, same gains", _at_most(15.0)),  # + K
    Row("help", "cltune --help", "s", "<= 0.6 s", _at_most(0.6)),
    Row("export", "cltune export G --to c", "s", "<= 0.6 s", _at_most(0.6)),
    Row("simulate", "cltune simulate", "s", "<= 1.5 s", _at_most(1.5)),
    Row("ci", ".ci/run test step, fresh clone", "s", "<= 300 s", _at_most(300.0)),
)
ROW_KEYS = tuple(r.key for r in ROWS)
# the rows --rows selects by group (hifi-10k-mem comes with hifi-10k)
GROUPS = ("tune", "hifi", "hifi-10k", "sampled", "pareto", "help", "export", "simulate", "ci")


@dataclass
class Codes:
    """The two code trees, their gains files and the figures measured."""

    base: Path
    new: Path
    tmp: Path
    gains: dict[str, Path] = field(default_factory=dict)
    figures: dict[str, dict[str, float | None]] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)

    def code(self, which: str) -> Path:
        return self.base if which == "base" else self.new


def _env(code: Path) -> dict[str, str]:
    env = dict(os.environ, PYTHONPATH=str(code), MPLBACKEND="Agg")
    env.pop("PYTHONSTARTUP", None)
    return env


@dataclass(frozen=True)
class Run:
    seconds: float
    rc: int
    stdout: str
    stderr: str
    maxrss_gib: float = 0.0
    cpu: float = 0.0  # user + system seconds of the process and its children


def run_command(code: Path, args: Sequence[str], cwd: Path, *, memory: bool = False) -> Run:
    """``cltune ARGS`` of ``code`` in a fresh interpreter in ``cwd``: wall time, exit code,
    output; with ``memory`` the peak RSS of the largest process (getrusage of the children
    of a wrapper process)."""
    cmd = [sys.executable, "-c", ENTRY, *args]
    if memory:
        wrap = (
            "import resource, subprocess, sys, time; t = time.perf_counter(); "
            "rc = subprocess.run(sys.argv[1:]).returncode; dt = time.perf_counter() - t; "
            "r = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss; "
            "print(f'@@bench {dt} {r}', file=sys.stderr); sys.exit(rc)"
        )
        cmd = [sys.executable, "-c", wrap, *cmd]
    cwd.mkdir(parents=True, exist_ok=True)
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, env=_env(code), capture_output=True, text=True)
    dt = time.perf_counter() - t
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime
    rss = 0.0
    if memory:
        tail = [ln for ln in p.stderr.splitlines() if ln.startswith("@@bench ")]
        if tail:
            _, wall, kib = tail[-1].split()
            dt, rss = float(wall), float(kib) * 1024 / GIB
    return Run(dt, p.returncode, p.stdout, p.stderr, rss, cpu)


def _fail_line(run: Run) -> str:
    lines = (run.stderr or run.stdout).strip().splitlines()
    return f"exit {run.rc}: {lines[-1] if lines else '(no output)'}"


def alternate(
    codes: Codes,
    key: str,
    args_of: Callable[[str, int], list[str]],
    repeats: int,
    ok: tuple[int, ...] = (0,),
    warmup: bool = False,
) -> dict[str, float | None]:
    """Median wall time of ``repeats`` runs of each code, alternating base and new (the
    median CPU time goes to the notes: less disturbed by a busy machine); a code whose run
    fails (exit not in ``ok``) gets None and its message in the notes. With
    ``warmup`` a first run of each is not counted (what a run stores in the cache folder is
    there for the next, as for a user's second run)."""
    times: dict[str, list[float]] = {"base": [], "new": []}
    cpu: dict[str, list[float]] = {"base": [], "new": []}
    failed: dict[str, str] = {}
    for i in range(-1 if warmup else 0, repeats):
        for which in ("base", "new"):
            if which in failed:
                continue
            cwd = codes.tmp / f"{key}-{which}-{i}"
            run = run_command(codes.code(which), args_of(which, i), cwd)
            if run.rc in ok and i >= 0:
                times[which].append(run.seconds)
                cpu[which].append(run.cpu)
            elif run.rc not in ok:
                failed[which] = _fail_line(run)
    for which, why in failed.items():
        codes.notes[f"{key}/{which}"] = why
    if cpu["base"] or cpu["new"]:
        med = {w: f"{statistics.median(c):.2f} s" if c else "-" for w, c in cpu.items()}
        codes.notes[f"{key}/cpu"] = f"CPU time base {med['base']}, new {med['new']}"
    return {w: statistics.median(ts) if ts and w not in failed else None for w, ts in times.items()}


# --- rows ---------------------------------------------------------------------------------


def _shipped_k(path: Path | None) -> list[float] | None:
    """The K row of a gains file (version 2: state_feedback.K), None without one."""
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError, AttributeError):
        doc = json.loads(path.read_text(encoding="utf-8"))  # type: ignore[union-attr]
        return [float(k) for k in doc["state_feedback"]["K"]]
    return None


def _same_k(a: list[float] | None, b: list[float] | None) -> bool:
    return a is not None and b is not None and np.allclose(a, b, rtol=1e-9, atol=0.0)


def bench_tune(codes: Codes, repeats: int, ref_gains: str | None) -> None:
    """Default ``cltune tune``; each code's gains.json becomes its G (unless --gains). The
    new K is compared with the base's, or with ``ref_gains`` (a gains file of the tree
    before the speed work: a14dc33 predates the margins work, whose gains differ)."""
    out = {w: codes.tmp / f"tune-out-{w}" for w in ("base", "new")}

    def args(which: str, i: int) -> list[str]:
        return ["tune", "--out", str(out[which] / str(i))]

    codes.figures["tune"] = alternate(codes, "tune", args, repeats)
    ks = {}
    for which in ("base", "new"):
        g = out[which] / "0" / "gains.json"
        if which not in codes.gains and g.is_file():
            codes.gains[which] = g
        ks[which] = _shipped_k(g)
        print(f"  shipped K ({which}): {ks[which]}")
    ref, what = ks["base"], "the base's"
    if ref_gains:
        ref, what = _shipped_k(Path(ref_gains)), ref_gains
        print(f"  K of {ref_gains}: {ref}")
    same = _same_k(ks["new"], ref)
    codes.notes["tune/gains"] = f"{'same gains' if same else 'DIFFERENT gains'} as {what}"
    print(f"  new K vs {what} (1e-9): {codes.notes['tune/gains']}")


def _gains_args(codes: Codes, which: str) -> str:
    g = codes.gains.get(which) or codes.gains.get("new")
    if g is None:
        raise RuntimeError("no gains file: the tune row shipped none; pass --gains FILE")
    return str(g)


def bench_hifi(codes: Codes, repeats: int, small: int, large: int) -> None:
    """validate G --fidelity high at two sample counts; per plant = the slope between them
    (noise when the counts are small, as in --quick)."""
    walls = {}
    for n in (small, large):

        def args(which: str, i: int, n: int = n) -> list[str]:
            g = _gains_args(codes, which)
            return ["validate", g, "--fidelity", "high", "--samples", str(n)]

        walls[n] = alternate(codes, f"hifi-{n}", args, repeats, ok=(0, 3))
        print(f"  --samples {n}: base {_fmt(walls[n]['base'])} s, new {_fmt(walls[n]['new'])} s")
    codes.figures["hifi"] = {
        w: (
            None
            if walls[small][w] is None or walls[large][w] is None
            else (walls[large][w] - walls[small][w]) / (large - small)
        )
        for w in ("base", "new")
    }


def bench_hifi_large(codes: Codes, samples: int) -> None:
    """The new code only: validate --fidelity high --samples N, wall and peak memory."""
    args = ["validate", _gains_args(codes, "new"), "--fidelity", "high", "--samples", str(samples)]
    run = run_command(codes.new, args, codes.tmp / "hifi-large", memory=True)
    if run.rc not in (0, 3):
        codes.notes["hifi-10k/new"] = _fail_line(run)
        return
    codes.figures["hifi-10k"] = {"base": None, "new": run.seconds}
    codes.figures["hifi-10k-mem"] = {"base": None, "new": run.maxrss_gib}
    if samples != 10000:
        codes.notes["hifi-10k/new"] = f"measured with --samples {samples}, not 10000"


SAMPLED_SNIPPET = """
import json, sys, time
import numpy as np
from plant.uncertainty import UncertaintyBox
from tuner.control.gains_file import load_gains_file
from tuner.sim import sampled_loop as sl
from tuner.tuning.config import load_tune_config
n, chunk, gains = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
K = np.asarray(load_gains_file(gains).K, dtype=float)
cfg = load_tune_config()
box = UncertaintyBox.default()
u = np.random.default_rng(20231).random((n, box.dimension))
t_disc = t_sim = 0.0
checksum = 0.0
for start in range(0, n, chunk):
    scen = box.scenarios_at_unit(u[start:start + chunk])
    t = time.perf_counter()
    plants = sl.discretise(scen, cfg.loop)
    t_disc += time.perf_counter() - t
    t = time.perf_counter()
    rec = sl.simulate_sampled(K, plants, theta_d=np.radians(50.0), duration=4.0, v_max=4.2)
    t_sim += time.perf_counter() - t
    checksum += float(np.nansum(np.abs(rec.tip[:, -1])))
print(json.dumps({"discretise": t_disc, "simulate": t_sim, "checksum": checksum}))
"""


def _library_env(code: Path) -> dict[str, str]:
    """As the command line runs it: one BLAS thread unless the user chose a count (the new
    code's tuner/cli/_blas.py; both codes get the same setting)."""
    env = _env(code)
    threads = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    if not any(env.get(name) for name in threads):
        env["OPENBLAS_NUM_THREADS"] = "1"
    return env


def bench_sampled(codes: Codes, repeats: int, plants: int) -> None:
    """The sampled loop's library calls on ``plants`` iid box plants x 4 s (1000 a chunk:
    the same work for both codes, memory bounded): discretise + simulate_sampled."""
    res: dict[str, list[dict[str, float]]] = {"base": [], "new": []}
    for _ in range(repeats):
        for which in ("base", "new"):
            g = _gains_args(codes, which)
            p = subprocess.run(
                [sys.executable, "-c", SAMPLED_SNIPPET, str(plants), "1000", g],
                env=_library_env(codes.code(which)),
                cwd=codes.tmp,
                capture_output=True,
                text=True,
            )
            if p.returncode != 0:
                codes.notes[f"sampled/{which}"] = _fail_line(Run(0, p.returncode, "", p.stderr))
                continue
            res[which].append(json.loads(p.stdout.strip().splitlines()[-1]))
    fig: dict[str, float | None] = {}
    for which, runs in res.items():
        if not runs:
            fig[which] = None
            continue
        d = statistics.median(r["discretise"] for r in runs)
        s = statistics.median(r["simulate"] for r in runs)
        fig[which] = d + s
        check = runs[0]["checksum"]
        print(f"  {which}: discretise {d:.2f} s + simulate {s:.2f} s; checksum {check:.9g}")
    codes.figures["sampled"] = fig
    if plants != 10000:
        codes.notes["sampled"] = f"measured on {plants} plants, not 10000"


def bench_light(codes: Codes, repeats: int, which_rows: set[str]) -> None:
    """``--help``, ``export G --to c`` and ``simulate`` (a fresh --out each run)."""
    if "help" in which_rows:
        codes.figures["help"] = alternate(
            codes, "help", lambda w, i: ["--help"], repeats, warmup=True
        )
    if "export" in which_rows:
        codes.figures["export"] = alternate(
            codes,
            "export",
            lambda w, i: ["export", _gains_args(codes, w), "--to", "c", "--out", f"x{i}"],
            repeats,
            warmup=True,
        )
    if "simulate" in which_rows:
        codes.figures["simulate"] = alternate(
            codes, "simulate", lambda w, i: ["simulate", "--out", f"s{i}"], repeats, warmup=True
        )


def bench_pareto(codes: Codes, repeats: int) -> None:
    codes.figures["pareto"] = alternate(
        codes, "pareto", lambda w, i: ["pareto", "--out", f"p{i}"], repeats
    )


def _test_command(tree: Path) -> list[str]:
    """The test step of the tree's own .ci/run (its last ``python -m pytest`` line)."""
    lines = (tree / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    cmd = [ln.strip() for ln in lines if ln.strip().startswith("python -m pytest")]
    return cmd[-1].split() if cmd else ["python", "-m", "pytest", "-q"]


def bench_ci(codes: Codes, base_commit: str) -> None:
    """The .ci/run test step in fresh clones of both commits (no pip install: PYTHONPATH)."""
    head = _git(codes.new, "rev-parse", "HEAD")
    fig: dict[str, float | None] = {}
    for which, commit in (("base", base_commit), ("new", head)):
        clone = codes.tmp / f"ci-{which}"
        subprocess.run(["git", "clone", "-q", "--no-checkout", str(REPO), str(clone)], check=True)
        subprocess.run(["git", "-C", str(clone), "checkout", "-q", "--detach", commit], check=True)
        cmd = _test_command(clone)
        cmd = [sys.executable if c == "python" else c for c in cmd] + ["-p", "no:cacheprovider"]
        t = time.perf_counter()
        p = subprocess.run(cmd, cwd=clone, env=_env(clone), capture_output=True, text=True)
        fig[which] = time.perf_counter() - t
        tail = (p.stdout.strip().splitlines() or ["(no output)"])[-1]
        print(f"  {which} ({commit[:9]}): {fig[which]:.0f} s, exit {p.returncode}: {tail}")
        if p.returncode != 0:
            codes.notes[f"ci/{which}"] = f"exit {p.returncode}: {tail}"
    codes.figures["ci"] = fig


# --- set-up and report ----------------------------------------------------------------------


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(repo), *args], check=True, capture_output=True, text=True
    ).stdout.strip()


@contextlib.contextmanager
def base_tree(base_dir: str | None, commit: str, tmp: Path) -> Iterator[Path]:
    """``--base-dir`` as given, else a detached worktree of ``commit`` removed at the end."""
    if base_dir:
        yield Path(base_dir).resolve()
        return
    tree = tmp / "base"
    _git(REPO, "worktree", "add", "--detach", str(tree), commit)
    try:
        yield tree
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(tree)])


def _fmt(x: float | None, unit: str = "s") -> str:
    if x is None:
        return "-"
    if unit == "GiB":
        return f"{x:.2f}"
    return f"{x * 1e3:.1f} ms" if x < 1.0 else f"{x:.2f}"


def report(codes: Codes, wanted: set[str]) -> None:
    """The table: every row of the issue, measured or not."""
    print()
    print(f"{'row':48s} {'base':>10s} {'new':>10s} {'ratio':>7s}  {'target':22s} verdict")
    for row in ROWS:
        fig = codes.figures.get(row.key)
        base, new = (fig or {}).get("base"), (fig or {}).get("new")
        ratio = f"{base / new:.1f}x" if base and new else "-"
        if new is None:
            verdict = "[not run]" if row.key.split("-mem")[0] not in wanted else "[ERROR]"
        else:
            verdict = "[PASS]" if row.passes(base, new) else "[FAIL]"
        if row.key == "tune" and "same gains" not in codes.notes.get("tune/gains", ""):
            verdict = "[FAIL]" if new is not None else verdict
        line = f"{row.label:48s} {_fmt(base, row.unit):>10s} {_fmt(new, row.unit):>10s}"
        print(f"{line} {ratio:>7s}  {row.target:22s} {verdict}")
    for key, note in codes.notes.items():
        print(f"  note {key}: {note}")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--base-commit", default=BASE_COMMIT, help="baseline commit (a14dc33)")
    p.add_argument("--base-dir", help="an existing checkout of the baseline (no worktree made)")
    p.add_argument("--gains", help="gains file G for both codes (default: each code's tune)")
    p.add_argument("--ref-gains", help="gains file whose K the new tune should ship (or base)")
    p.add_argument("--repeats", type=int, default=3, help="runs per code for light rows")
    p.add_argument("--heavy-repeats", type=int, default=1, help="runs for tune/pareto/hifi")
    p.add_argument("--samples", type=int, nargs=2, default=(16, 64), metavar=("N1", "N2"))
    p.add_argument("--large", type=int, default=10000, help="the new code's large hifi run")
    p.add_argument("--plants", type=int, default=10000, help="sampled-loop Monte Carlo plants")
    p.add_argument("--rows", help=f"comma-separated subset of {','.join(GROUPS)}")
    p.add_argument("--ci", action="store_true", help="add the .ci/run test step (slow)")
    p.add_argument("--quick", action="store_true", help="smoke test: tiny N, 1 repeat")
    args = p.parse_args(argv)
    wanted = set(args.rows.split(",")) if args.rows else set(GROUPS) - {"ci"}
    if args.ci:
        wanted.add("ci")
    unknown = wanted - set(GROUPS)
    if unknown:
        p.error(f"--rows: unknown {', '.join(sorted(unknown))}; choose from {', '.join(GROUPS)}")
    if args.quick:
        args.repeats = args.heavy_repeats = 1
        args.samples, args.large, args.plants = (4, 16), 0, 1000
        wanted -= {"pareto", "ci", "hifi-10k"}
    if not args.gains and wanted & {"hifi", "hifi-10k", "sampled", "export"}:
        wanted.add("tune")  # G is the tune's gains.json
    args.wanted = wanted
    return args


def _header(args: argparse.Namespace, base: Path) -> None:
    load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"cltune speed benchmarks (issue 23): {platform.platform()}, {os.cpu_count()} cores")
    print(f"load average {load} (about 0 when idle: other processes distort the timings)")
    print(f"new: {REPO} at {_git(REPO, 'rev-parse', '--short', 'HEAD')}", end="")
    dirty = _git(REPO, "status", "--porcelain", "--untracked-files=no")
    print(" (with uncommitted changes)" if dirty else "")
    print(f"base: {base} at {_git(base, 'rev-parse', '--short', 'HEAD')}")
    print(f"repeats {args.repeats} (light rows), {args.heavy_repeats} (heavy rows); median")


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    w = args.wanted
    with tempfile.TemporaryDirectory(prefix="bench-speed-") as tmp_name:
        tmp = Path(tmp_name)
        with base_tree(args.base_dir, args.base_commit, tmp) as base:
            _header(args, base)
            codes = Codes(base=base, new=REPO, tmp=tmp)
            if args.gains:
                g = Path(args.gains).resolve()
                codes.gains = {"base": g, "new": g}
            steps: list[tuple[str, Callable[[], None]]] = [
                ("tune", lambda: bench_tune(codes, args.heavy_repeats, args.ref_gains)),
                ("hifi", lambda: bench_hifi(codes, args.heavy_repeats, *args.samples)),
                ("hifi-10k", lambda: bench_hifi_large(codes, args.large)),
                ("sampled", lambda: bench_sampled(codes, args.heavy_repeats, args.plants)),
                ("light", lambda: bench_light(codes, args.repeats, w)),
                ("pareto", lambda: bench_pareto(codes, args.heavy_repeats)),
                ("ci", lambda: bench_ci(codes, args.base_commit)),
            ]
            for name, step in steps:
                if name in w or (name == "light" and w & {"help", "export", "simulate"}):
                    print(f"-- {name} (load {os.getloadavg()[0]:.2f})", flush=True)
                    try:
                        step()
                    except (RuntimeError, subprocess.CalledProcessError) as exc:
                        codes.notes[name] = str(exc)
            report(codes, w)
    return 0


if __name__ == "__main__":
    sys.exit(main())
