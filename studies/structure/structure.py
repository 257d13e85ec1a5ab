"""The structure drawing of cltune: which layer imports which, from the code itself.

Reads every import of ``plant`` and ``tuner`` (top-level and inside functions alike, with
grimp, the graph library behind import-linter), groups the modules into the layers of the
import-linter ``layers`` contract in ``pyproject.toml`` (docs/design.md section 7), and writes

- ``docs/structure.md``: the layers top to bottom, the imports between them with their
  counts, every import that runs back up a layer and every import cycle (modules that
  import each other, directly or around a circle): both lists must be empty;
- ``docs/structure.png``: the same as a design structure matrix (importer rows, imported
  columns, layers top to bottom in the same order): every import right of the diagonal runs
  down, one left of it would run up (drawn red).

Run ``python studies/structure/structure.py`` after moving code; ``tests/test_layout.py``
checks that ``docs/structure.md`` is what this script writes for the tree, so the drawing
cannot go stale.
"""

from __future__ import annotations

import sys
import tomllib
from collections import Counter
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

OUTSIDE = {
    "tuner": "the package's lazy API (`import tuner`), above every layer",
    "tuner.controller": "the runtime controller: may import only tuner.control and plant",
    "tuner.progress": "progress lines and bars: imports nothing from tuner",
}
"""Units that are not layers of the contract, and the rule each follows."""


def layers() -> list[str]:
    """The layers of the import-linter ``layers`` contract, top first, then ``plant``."""
    doc = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    for contract in doc["tool"]["importlinter"]["contracts"]:
        if contract["type"] == "layers":
            names: list[str] = []
            for entry in contract["layers"]:
                names.extend(part.strip() for part in entry.replace("|", ":").split(":"))
            return [*names, "plant"]
    raise SystemExit("pyproject.toml: no import-linter layers contract")


def unit_of(module: str, units: list[str]) -> str:
    """The longest unit name that is ``module`` or a package above it."""
    best = ""
    for unit in units:
        if (module == unit or module.startswith(unit + ".")) and len(unit) > len(best):
            best = unit
    return best


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(found)


def analyse() -> dict:
    """The unit graph: layers, edge counts, upward imports and cycles."""
    import grimp

    order = layers()
    units = [*order, *OUTSIDE]
    rank = {name: i for i, name in enumerate(order)}  # 0 = top
    graph = grimp.build_graph("tuner", "plant", include_external_packages=False)
    edges: Counter[tuple[str, str]] = Counter()
    module_edges: dict[str, set[str]] = {}
    upward: list[str] = []
    for importer in sorted(graph.modules):
        for imported in sorted(graph.find_modules_directly_imported_by(importer)):
            module_edges.setdefault(importer, set()).add(imported)
            a, b = unit_of(importer, units), unit_of(imported, units)
            if a == b:
                continue
            edges[(a, b)] += 1
            if _runs_up(a, b, rank):
                upward.append(f"{importer} -> {imported} ({a} is below {b})")
    return {
        "order": order,
        "edges": edges,
        "upward": upward,
        "cycles": _cycles(module_edges),
        "n_modules": len(graph.modules),
    }


def _runs_up(a: str, b: str, rank: dict[str, int]) -> bool:
    """Whether an import from unit ``a`` of unit ``b`` breaks the layering."""
    if a == "tuner":
        return False
    if a == "tuner.progress":
        return True  # imports nothing from tuner or plant
    if b == "tuner.progress":
        return False  # every layer may report progress
    if a == "tuner.controller":
        return b not in ("tuner.control", "plant")
    if b in ("tuner", "tuner.controller"):
        return True
    return rank[a] > rank[b]


def markdown(result: dict) -> str:
    """``docs/structure.md`` for ``result``."""
    order, edges = result["order"], result["edges"]
    lines = [
        "# The structure of cltune: who imports whom",
        "",
        "Written by `python studies/structure/structure.py` from the code (every import,",
        "also those inside functions); `tests/test_layout.py` checks that it is current.",
        "The layers are those of the import-linter contract in `pyproject.toml`",
        "(docs/design.md section 7); a layer imports only from the layers below it.",
        f"{result['n_modules']} modules.",
        "",
        "## Layers, top to bottom, and what each imports",
        "",
        "```",
    ]
    width = max(len(u) for u in [*order, *OUTSIDE])
    for unit in ["tuner", *order]:
        targets = [f"{b} {n}" for (a, b), n in sorted(edges.items()) if a == unit]
        lines.append(f"{unit:<{width}}  -> " + (", ".join(targets) if targets else "(nothing)"))
        if unit != order[-1]:
            lines.append(f"{'':<{width // 2}}|")
    lines.append("```")
    lines += ["", "Outside the layers:", ""]
    for unit, rule in OUTSIDE.items():
        if unit == "tuner" or unit in order:
            continue
        targets = [f"{b} {n}" for (a, b), n in sorted(edges.items()) if a == unit]
        lines.append(f"- `{unit}` ({rule}) -> " + (", ".join(targets) or "nothing"))
    lines += ["", "## Imports that run back up a layer", ""]
    lines += [f"- {u}" for u in result["upward"]] or ["None."]
    lines += ["", "## Import cycles (modules that import each other)", ""]
    lines += [f"- {' <-> '.join(c)}" for c in result["cycles"]] or ["None."]
    return "\n".join(lines) + "\n"


def draw(result: dict, path: Path) -> None:
    """The design structure matrix of the unit graph as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = ["tuner", "tuner.controller", *result["order"]]
    if "tuner.progress" not in names:
        names.insert(-1, "tuner.progress")
    short = [n.removeprefix("tuner.") if n != "tuner" else "tuner (API)" for n in names]
    n = len(names)
    counts = np.zeros((n, n))
    for (a, b), k in result["edges"].items():
        if a in names and b in names:
            counts[names.index(a), names.index(b)] = k
    fig, ax = plt.subplots(figsize=(7.5, 6.5))
    ax.imshow(np.where(counts > 0, 1.0, 0.0), cmap="Greys", vmin=0, vmax=4)
    rank = {u: i for i, u in enumerate(result["order"])}
    for i, a in enumerate(names):
        for j, b in enumerate(names):
            if counts[i, j]:
                up = _runs_up(a, b, rank)
                ax.text(
                    j,
                    i,
                    f"{int(counts[i, j])}",
                    ha="center",
                    va="center",
                    color="red" if up else "black",
                    fontweight="bold" if up else None,
                )
    ax.plot([-0.5, n - 0.5], [-0.5, n - 0.5], color="0.6", lw=0.8, ls="--")
    ax.set_xticks(range(n), short, rotation=45, ha="right")
    ax.set_yticks(range(n), short)
    ax.set_xlabel("imported layer")
    ax.set_ylabel("importing layer")
    n_up = len(result["upward"])
    ax.set_title(
        "cltune imports between layers (number of module imports)\n"
        f"right of the diagonal: downward; red: upward ({n_up}); cycles: {len(result['cycles'])}"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> int:
    result = analyse()
    (REPO / "docs" / "structure.md").write_text(markdown(result), encoding="utf-8")
    draw(result, REPO / "docs" / "structure.png")
    print(
        f"wrote docs/structure.md and docs/structure.png: {len(result['upward'])} upward "
        f"imports, {len(result['cycles'])} cycles"
    )
    return 1 if result["upward"] or result["cycles"] else 0


if __name__ == "__main__":
    sys.exit(main())
