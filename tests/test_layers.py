"""The layer rules of docs/CONTRACTS.md, checked on the import graph of the source (every import statement,
also the ones inside functions): a module imports only its own layer's package and the layers below it.

    common (+ errors)  →  geometry | metrics | store  →  datasets  →  pipelines | model  →  scoring | reports  →  cli

Packages on one line are independent of each other (``model`` never imports ``pipelines``); nothing inside
the package imports the package root (``gem3d_bench/__init__.py``), which re-exports for users.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "gem3d_bench"
LAYER = {"common": 0, "errors": 0, "geometry": 1, "metrics": 1, "store": 1, "datasets": 2, "pipelines": 3,
         "model": 3, "scoring": 4, "reports": 4, "cli": 5, "__main__": 6}
GROUP = {"errors": "common"}  # gem3d_bench/errors.py re-exports common.errors: one layer, one package


def _module(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, root: Path = PKG) -> list[tuple[str, int]]:
    """(imported module, line) of every import of the package inside ``path``; ``from X import a`` of the
    package root counts as importing ``X.a``."""
    mod = _module(path, root)
    pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target == root.name:
                out += [(f"{target}.{a.name}", node.lineno) for a in node.names]
            elif target.startswith(root.name + "."):
                out.append((target, node.lineno))
        elif isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names if a.name.split(".")[0] == root.name]
    return out


def violations(root: Path = PKG) -> list[str]:
    bad = []
    for path in sorted(root.rglob("*.py")):
        mod = _module(path, root)
        src = mod.split(".")[1] if "." in mod else None
        src = GROUP.get(src, src)
        if src is None:  # the package root re-exports for users: it may import anything
            continue
        for target, line in imports_of(path, root):
            parts = target.split(".")
            dst = GROUP.get(parts[1], parts[1]) if len(parts) > 1 else None
            where = f"{path.relative_to(root.parent)}:{line} imports {target}"
            if dst is None or dst not in LAYER:
                bad.append(f"{where} (the package root or a module outside the layers)")
            elif dst != src and (src not in LAYER or LAYER[dst] >= LAYER[src]):
                bad.append(f"{where} ({src} is layer {LAYER.get(src)}, {dst} layer {LAYER[dst]})")
    return bad


def test_every_subpackage_has_a_layer():
    subs = {p.name for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    subs |= {p.stem for p in PKG.glob("*.py") if p.stem != "__init__"}
    assert subs <= set(LAYER), sorted(subs - set(LAYER))


def test_layers_import_downward_only():
    assert violations() == []


def test_common_imports_nothing_of_the_package():
    for path in (PKG / "common").rglob("*.py"):
        targets = [t for t, _ in imports_of(path)]
        assert all(t.startswith("gem3d_bench.common") for t in targets), (path, targets)


@pytest.mark.parametrize("src, line, kind", [
    ("store/x.py", "from ..pipelines.failures import is_retryable\n", "upward"),
    ("model/x.py", "def f():\n    from ..pipelines.config import coerce\n", "sideways"),
    ("common/x.py", "from ..store import reader\n", "upward"),
    ("scoring/x.py", "from .. import open_dataset\n", "root"),
    ("geometry/x.py", "import gem3d_bench.metrics.chamfer\n", "sideways"),
])
def test_the_check_fails_on_a_planted_upward_import(tmp_path, src, line, kind):
    # a copy of the layer folders with one bad module added: the check must name it
    root = tmp_path / "gem3d_bench"
    for sub in LAYER:
        (root / sub).mkdir(parents=True, exist_ok=True)
        (root / sub / "__init__.py").write_text("")
    (root / "__init__.py").write_text("")
    (root / src).write_text(line)
    (root / "store" / "ok.py").write_text("from ..common import atomic\nfrom . import writer\n")
    found = violations(root)
    assert len(found) == 1 and found[0].startswith(f"gem3d_bench/{src}:"), (kind, found)
