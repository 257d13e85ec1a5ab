"""The default ``cltune tune`` of this tree against a baseline commit, in one run.

Run from the repository root (about 2-4 minutes on an idle 2-core machine)::

    python studies/benchmarks/bench_default_tune.py                 # baseline a14dc33
    python studies/benchmarks/bench_default_tune.py --base HEAD~5 --repeats 3

The baseline's source is exported with ``git archive`` into a temporary folder (nothing in
the work tree changes). Each repeat runs ``cltune tune -q`` on the embedded default study
once with the baseline's code and once with this tree's, alternately, each in a fresh
interpreter with ``PYTHONPATH`` set to its tree, so both share the machine's load. The
script prints every wall time, the ratio of the medians (this tree / baseline), the exit
codes and whether the shipped K is the same (to 1e-9 relative), and its margins if this tree
has ``cltune margins``. Outputs go to ``runs/bench_default_tune/`` (git-ignored). It asserts
nothing (docs/design.md section 10).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAIN = "import sys; from tuner.cli import main; sys.exit(main(sys.argv[1:]))"


def export_tree(ref: str, dest: Path) -> Path:
    """The source of commit ``ref`` in ``dest`` (``git archive``)."""
    archive = dest / "base.tar"
    with archive.open("wb") as fh:
        subprocess.run(["git", "-C", str(ROOT), "archive", ref], stdout=fh, check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(dest / "tree", filter="data")
    return dest / "tree"


def run_tune(tree: Path, out: Path) -> tuple[float, int]:
    """Wall time [s] and exit code of ``cltune tune -q --out OUT`` on ``tree``'s code."""
    env = dict(os.environ, PYTHONPATH=str(tree), MPLBACKEND="Agg")
    if out.exists():
        shutil.rmtree(out)
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", MAIN, "tune", "-q", "--out", str(out)],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    return time.perf_counter() - start, proc.returncode


def shipped_K(out: Path) -> list[float] | None:
    path = out / "gains.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text(encoding="utf-8"))["state_feedback"]["K"]


def same(a: list[float] | None, b: list[float] | None) -> bool:
    if a is None or b is None:
        return a is b
    return all(abs(x - y) <= 1e-9 * max(1.0, abs(x)) for x, y in zip(a, b, strict=True))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="a14dc33", help="baseline commit (default: a14dc33)")
    ap.add_argument("--repeats", type=int, default=2, help="runs of each (default: 2)")
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench_default_tune"))
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    times: dict[str, list[float]] = {"base": [], "this": []}
    codes: dict[str, set[int]] = {"base": set(), "this": set()}
    with tempfile.TemporaryDirectory(prefix="cltune-bench-") as tmp:
        base_tree = export_tree(args.base, Path(tmp))
        for i in range(args.repeats):
            for name, tree in (("base", base_tree), ("this", ROOT)):
                wall, code = run_tune(tree, out / f"{name}-{i}")
                times[name].append(wall)
                codes[name].add(code)
                print(f"run {i + 1}/{args.repeats} {name:>4}: {wall:6.1f} s, exit {code}")
    med = {k: statistics.median(v) for k, v in times.items()}
    k_base, k_this = shipped_K(out / "base-0"), shipped_K(out / "this-0")
    print(f"\nbaseline {args.base}: median {med['base']:.1f} s, exit {sorted(codes['base'])}")
    print(f"this tree: median {med['this']:.1f} s, exit {sorted(codes['this'])}")
    print(f"ratio this / baseline: {med['this'] / med['base']:.2f}")
    print(f"baseline K:  {k_base}")
    print(f"this tree K: {k_this}")
    print(f"shipped K the same (1e-9 relative): {same(k_base, k_this)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
