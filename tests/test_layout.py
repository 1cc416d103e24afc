"""The folder layout is the architecture of DESIGN §1: sim ← collect ← learn ← serve, no import circles,
and learn (the numpy library other tools import) imports nothing from sim. Every import counts, those
inside functions too: a lazy import is still a dependency."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sim", "collect", "learn", "serve")
# what each package may import from the others (bench and tests sit above all of them)
ALLOWED = {"sim": set(), "collect": {"sim"}, "learn": {"collect"}, "serve": {"sim", "collect", "learn"}}


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            mods[name.removesuffix(".__init__")] = path
    return mods


def _imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> the project modules it imports (``from a import b`` counts ``a.b`` when that is a module)."""
    edges: dict[str, set[str]] = {}
    for name, path in mods.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            found |= {n for n in names if n in mods and n != name}
        edges[name] = found
    return edges


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_no_import_circles():
    assert _cycles(_imports(_modules())) == []


def test_packages_import_only_downwards_and_learn_nothing_from_sim():
    wrong = sorted((a, b) for a, targets in _imports(_modules()).items() for b in targets
                   if a.split(".")[0] != b.split(".")[0] and b.split(".")[0] not in ALLOWED[a.split(".")[0]])
    assert wrong == []


def test_the_checks_can_fail():
    """The two checks above see a circle and a forbidden import when there is one."""
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c"]]
    edges = _imports(_modules())
    assert "sim.bus.messages" in edges["sim.node"]          # imports are found at all
    assert any(b.startswith("collect.") for b in edges["learn.data"])     # lazy ones too


def test_sim_has_its_three_rooms():
    for room in ("world", "bus", "faces"):
        assert (ROOT / "sim" / room / "__init__.py").is_file()
    loose = sorted(p.name for p in (ROOT / "sim").glob("*.py"))
    assert "messages.py" not in loose and "world.py" not in loose and "foxglove.py" not in loose
