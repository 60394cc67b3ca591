"""The direction of imports (docs/ARCHITECTURE.md), read from the source with ``ast``.

Every ``import`` statement counts, at module level or inside a function: a lazy import is still
a dependency. Rules:

1. The core (``physhead_mi/**``) never imports a plugin, except the one registration point
   ``physhead_mi.variant.register_plugins`` (reached through ``set_variant`` by the entry points),
   and that import is inside the function, so importing the core never loads a plugin.
2. ``physhead_mi/hair/`` (file formats and geometry) imports nothing from ``physhead_mi.sim``.
3. No two subpackages of the core import each other (no package cycle), and no two modules do.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CORE = REPO / "physhead_mi"
PLUGIN_REGISTRATION = {"physhead_mi.variant"}  # the only core module allowed to import plugins


def module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(path: Path) -> list[tuple[str, int, bool]]:
    """``(imported module, line, at module level)`` for every import in ``path`` (relative ones
    resolved; ``from a import b`` yields ``a.b`` too, since ``b`` may be a submodule)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    me = module_name(path)
    package = me if path.name == "__init__.py" else me.rpartition(".")[0]
    top_level = {id(n) for n in tree.body}
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, node.lineno, id(node) in top_level) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.append((mod, node.lineno, id(node) in top_level))
            out += [(f"{mod}.{a.name}", node.lineno, id(node) in top_level) for a in node.names]
    return out


def core_files() -> list[Path]:
    return sorted(CORE.rglob("*.py"))


def graph() -> dict[str, set[str]]:
    """Module → the core modules it imports (names that are modules of the tree only)."""
    mods = {module_name(p): p for p in core_files()}
    g = {}
    for name, path in mods.items():
        # a module's own parent packages run before it anyway (``from . import x`` is no cycle)
        g[name] = {m for m, _, _ in imports_of(path)
                   if m in mods and m != name and not name.startswith(m + ".")}
    return g


def _is_plugin(mod: str) -> bool:
    return mod == "plugins" or mod.startswith("plugins.") or mod == "physhead_mi.plugins" \
        or mod.startswith("physhead_mi.plugins.")


def test01_resolver_sees_relative_lazy_and_from_imports(tmp_path, monkeypatch):
    """The rule checker itself: a checker that sees nothing would pass every rule."""
    pkg = tmp_path / "physhead_mi" / "hair"
    pkg.mkdir(parents=True)
    f = pkg / "x.py"
    f.write_text("import os\nfrom ..sim import guides\n\ndef g():\n    from ..plugins import a\n"
                 "    import physhead_mi.sim.colliders as c\n")
    monkeypatch.setattr(sys.modules[__name__], "REPO", tmp_path)
    found = {(m, top) for m, _, top in imports_of(f)}
    assert ("physhead_mi.sim", True) in found and ("physhead_mi.sim.guides", True) in found
    assert ("physhead_mi.plugins", False) in found and ("physhead_mi.sim.colliders", False) in found
    assert ("os", True) in found


def test02_core_never_imports_a_plugin():
    bad, registration = [], []
    for path in core_files():
        for mod, line, top in imports_of(path):
            if not _is_plugin(mod):
                continue
            where = f"{path.relative_to(REPO)}:{line} imports {mod}"
            if module_name(path) in PLUGIN_REGISTRATION and not top:
                registration.append(where)
            else:
                bad.append(where)
    assert not bad, "the core must not import plugins:\n" + "\n".join(bad)
    assert registration, "the registration point no longer imports the plugins: update this test"


def test03_importing_the_core_loads_no_plugin():
    """Every core module imported in a fresh interpreter (no variant set): no plugin is loaded."""
    mods = [module_name(p) for p in core_files()
            if not module_name(p).endswith("__main__") and ".sim.peers" not in module_name(p)]
    code = ("import sys\n" + "".join(f"import {m}\n" for m in mods) +
            "bad = [m for m in sys.modules if m.startswith('physhead_mi.plugins') or m == 'plugins']\n"
            "import mitsuba as mi\nassert mi.variant() is None, mi.variant()\n"
            "print('LOADED', len([m for m in sys.modules if m.startswith('physhead_mi.')]))\n"
            "assert not bad, bad\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         cwd=REPO)
    assert out.returncode == 0, out.stderr[-3000:]
    assert int(out.stdout.split("LOADED")[1]) >= len(mods) // 2  # the imports really happened


def _hair_imports_sim() -> list[str]:
    bad = []
    for path in sorted((CORE / "hair").rglob("*.py")):
        for mod, line, _ in imports_of(path):
            if mod == "physhead_mi.sim" or mod.startswith("physhead_mi.sim."):
                bad.append(f"{path.relative_to(REPO)}:{line} imports {mod}")
    return bad


def test04_hair_imports_nothing_from_sim():
    assert not _hair_imports_sim(), "physhead_mi/hair must not import physhead_mi.sim:\n" + \
        "\n".join(_hair_imports_sim())


def _cycles(g: dict[str, set[str]]) -> list[tuple[str, str]]:
    return sorted({tuple(sorted((a, b))) for a, deps in g.items() for b in deps if a in g.get(b, ())})


def _package_graph() -> dict[str, set[str]]:
    def pkg(m):
        parts = m.split(".")
        return ".".join(parts[:2])
    pg: dict[str, set[str]] = {}
    for a, deps in graph().items():
        pg.setdefault(pkg(a), set()).update(pkg(b) for b in deps if pkg(b) != pkg(a))
    return pg


def test05_no_two_modules_import_each_other():
    cycles = _cycles(graph())
    assert not cycles, f"modules importing each other: {cycles}"


def test06_no_package_cycle():
    cycles = _cycles(_package_graph())
    assert not cycles, f"subpackages importing each other: {cycles}"
