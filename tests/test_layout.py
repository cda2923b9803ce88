"""The packages' layering: no import circle between modules, no private name imported
from another module (a shared helper gets a public name in the module that owns it), and
no module over 800 lines, and identification's layers (fit, studies, report, commands) importing
only downwards.  Subpackages (``mecanum_jax/logs/``, ``identification/commands/``)
are scanned like the rest."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mecanum_jax", "identification")


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, modules) -> list[tuple[str, list[str]]]:
    """``(module imported, names taken from it)`` for every import of a project module in
    ``path`` (function-level imports included: they make circles too)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if sub in modules:  # from . import x: module x itself
                    found.append((sub, []))
                elif base in modules:
                    found.append((base, [alias.name]))
        elif isinstance(node, ast.Import):
            found += [(a.name, []) for a in node.names if a.name in modules]
    return found


def test_no_module_imports_another_modules_private_name():
    modules = _modules()
    private = [
        f"{name} imports {taken} from {other}"
        for name, path in modules.items()
        for other, names in _imports(name, path, modules)
        for taken in names
        if taken.startswith("_") and other != name
    ]
    assert not private, private


def test_no_import_circle_between_modules():
    """Package __init__ files re-export and are left out: a circle through them is the
    lazy re-export, not layering."""
    modules = _modules()
    graph = {
        name: {other for other, _ in _imports(name, path, modules) if other != name and other not in PACKAGES}
        for name, path in modules.items()
        if name not in PACKAGES
    }
    circles = []

    def visit(node, stack):
        for nxt in graph.get(node, ()):
            if nxt in stack:
                circles.append(" -> ".join(stack[stack.index(nxt) :] + [nxt]))
            elif len(stack) < 12:
                visit(nxt, stack + [nxt])

    for start in graph:
        visit(start, [start])
    assert not circles, sorted(set(circles))[:10]


def test_subpackages_are_scanned():
    modules = _modules()
    assert "mecanum_jax.logs" in modules and "mecanum_jax.logs.load" in modules
    assert "identification.commands._common" in modules
    assert "identification.fit.solver" in modules and "identification.report.html" in modules


#: identification's layers, lowest first: a module imports only from its own layer and
#: those before it (docs/source-tree.md).  ``mecanum_jax`` sits below them all.
LAYERS = ("identification.fit", "identification.studies", "identification.report", "identification.commands")


def _layer(module: str) -> int | None:
    for rank, layer in enumerate(LAYERS):
        if module == layer or module.startswith(layer + "."):
            return rank
    return None


def test_layers_import_only_downwards():
    modules = _modules()
    upward = []
    for name, path in modules.items():
        imported = [other for other, _ in _imports(name, path, modules)]
        if name.startswith("mecanum_jax"):
            upward += [f"{name} imports {o}" for o in imported if o.startswith("identification")]
            continue
        rank = _layer(name)
        if rank is None:
            continue
        upward += [f"{name} imports {o}" for o in imported if (_layer(o) or 0) > rank]
    assert not upward, upward
    # the check sees the imports it is about: the studies do import the fit layer
    assert any(
        o.startswith("identification.fit")
        for o, _ in _imports("identification.studies.coverage", modules["identification.studies.coverage"], modules)
    )


#: Most lines a module may have: past it, a file holds more than one job.
MAX_LINES = 800


def test_no_module_is_over_800_lines():
    too_long = {}
    for package in (*PACKAGES, "benchmarks"):
        for path in sorted((ROOT / package).rglob("*.py")):
            name = path.relative_to(ROOT).as_posix()
            lines = len(path.read_text().splitlines())
            if lines > MAX_LINES:
                too_long[name] = lines
    assert not too_long, f"modules over {MAX_LINES} lines: {too_long}"
