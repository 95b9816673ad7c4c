"""The packages import along the layers, with no cycle; the servo loop probes none of its seams.

Layers, lowest first: ``spm_model`` <- ``protocol`` <- ``servo_loop`` and ``dynamics_server``
(neither imports the other) <- ``hil`` <- ``experiments`` <- ``spm_cli``. Every import
statement of every module counts, those inside functions too (a lazy import is still a
dependency), found by parsing the sources rather than importing them.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RANK = {"spm_model": 0, "protocol": 1, "servo_loop": 2, "dynamics_server": 2, "hil": 3, "experiments": 4,
        "spm_cli": 5}
PACKAGES = tuple(RANK)


def _modules():
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            rel = f.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            yield ".".join(parts), f


def _imports(name: str, path: Path) -> set[str]:
    """Fully qualified modules ``path`` imports (relative imports resolved against ``name``)."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = base[: len(base) - (node.level - 1)]
                mod = ".".join(anchor + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # ``from pkg import module``
    return {m for m in out if m.split(".")[0] in RANK}


GRAPH = {name: _imports(name, path) for name, path in _modules()}
MODULES = set(GRAPH)


def _resolve(m: str) -> str | None:
    """The project module an import names (``from pkg import name`` names a module or an attribute)."""
    while m and m not in MODULES:
        m = m.rpartition(".")[0]
    return m or None


@pytest.mark.parametrize("module", sorted(GRAPH))
def test_no_module_imports_a_package_above_its_own_or_beside_it(module):
    own = module.split(".")[0]
    bad = sorted(m for m in GRAPH[module]
                 if m.split(".")[0] != own and RANK[m.split(".")[0]] >= RANK[own])
    assert not bad, f"{module} ({own}, layer {RANK[own]}) imports {bad}"


def test_the_servo_and_the_server_import_nothing_of_each_other():
    for module, deps in GRAPH.items():
        pkg = module.split(".")[0]
        if pkg in ("servo_loop", "dynamics_server"):
            other = "dynamics_server" if pkg == "servo_loop" else "servo_loop"
            assert not [d for d in deps if d.split(".")[0] == other], module


def test_there_is_no_import_cycle_between_modules():
    edges = {m: {r for d in deps if (r := _resolve(d)) is not None and r != m} for m, deps in GRAPH.items()}
    # a package's __init__ importing its own submodules is not a cycle of the code
    for m in edges:
        edges[m] = {d for d in edges[m] if not (d.startswith(m + ".") and (ROOT / m.replace(".", "/")).is_dir())}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for d in sorted(edges[m]):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            visit(m)


def test_the_layer_check_notices_an_upward_import(tmp_path):
    # the parser really sees imports inside functions and relative imports
    f = tmp_path / "mod.py"
    f.write_text("def f():\n    from hil.plant import Plant\n    from . import loop\n")
    assert _imports("servo_loop.mod", f) == {"hil.plant", "hil.plant.Plant", "servo_loop", "servo_loop.loop"}


def test_servo_loop_probes_no_seam_with_getattr_or_hasattr():
    # a seam is declared (an ABC with its methods and properties); asking an object whether it
    # happens to have an attribute is what the declarations replace. Allowed: getattr on self
    # (dataclass field validation) and on the imported module objects in the factory resolver.
    allowed_first = {"self", "obj"}
    found = []
    for name, path in _modules():
        if not name.startswith("servo_loop"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in ("getattr",
                                                                                                 "hasattr"):
                first = node.args[0]
                if node.func.id == "hasattr" or not (isinstance(first, ast.Name) and first.id in allowed_first):
                    found.append(f"{name}:{node.lineno} {node.func.id}({ast.unparse(first)}, ...)")
    assert not found, found
