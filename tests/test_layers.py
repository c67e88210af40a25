"""The package layout is the architecture: which package may import which, and no import circle between them."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import networkx as nx

PACKAGE = Path(__file__).resolve().parents[1] / "exelmap"
# Who may not import whom: the model and the pictures use the element types in `exelmap.data`, never the metric.
FORBIDDEN = {
    "data": {"synth", "model", "eval", "update", "viz", "world"},
    "synth": {"model", "eval", "update", "viz", "world"},
    "model": {"eval", "update", "viz", "world"},
    "eval": {"model", "viz", "world"},  # strategy (j) scores the fused changes of `exelmap.update`
    "viz": {"eval", "model", "world"},
}


def imports() -> dict[str, set[str]]:
    """Module name → the exelmap modules it imports (at any depth of the file, lazy imports included)."""
    out = {}
    for path in PACKAGE.rglob("*.py"):
        name = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        found = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("exelmap"):
                found.add(node.module)
            elif isinstance(node, ast.Import):
                found |= {a.name for a in node.names if a.name.startswith("exelmap")}
        out[name] = found
    return out


def package(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 2 or (len(parts) == 2 and (PACKAGE / parts[1]).is_dir()) else ""


def test_no_package_imports_one_it_must_not() -> None:
    bad = [
        f"{module} imports {target}"
        for module, targets in imports().items()
        for target in targets
        if package(target) in FORBIDDEN.get(package(module), set())
    ]
    assert not bad, bad


def test_no_import_circle_between_modules() -> None:
    graph = nx.DiGraph()
    for module, targets in imports().items():
        graph.add_edges_from((module, t) for t in targets if t != module and t.split(".")[-1] != "__init__")
    cycles = list(nx.simple_cycles(graph))
    assert not cycles, cycles[:5]


def test_prepare_does_not_import_pyplot_and_pictures_still_can(tmp_path: Path) -> None:
    """av2 imports matplotlib.pyplot at module level; exelmap defers it to its first use (`exelmap._Deferred`)."""
    code = (
        "import sys, exelmap.data.prepare, exelmap.synth.pairs\n"
        "assert 'matplotlib.figure' not in sys.modules, 'pyplot was imported'\n"
        "import matplotlib; matplotlib.use('Agg')\n"
        "import matplotlib.pyplot as plt\n"
        "fig, ax = plt.subplots(); ax.plot([0, 1]); fig.savefig(sys.argv[1])\n"
        "assert type(sys.modules['matplotlib.pyplot']).__name__ == 'module'\n"
    )
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path / "a.png")], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (tmp_path / "a.png").stat().st_size > 1000
