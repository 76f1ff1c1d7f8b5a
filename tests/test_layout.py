"""The house: warp_sp's rooms, their floors, and no circle.

Read from the source with ``ast`` (imports inside functions count), so the rules hold for every
import the code can make, not only for the ones a test happens to run."""
import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: which rooms a room may import (its floor and those below); app is the top floor
FLOORS = {"core": {"core"}, "scenes": {"core", "scenes"}, "planners": {"core", "scenes", "planners"},
          "sim": {"core", "scenes", "planners", "sim"}, "app": {"core", "scenes", "planners", "sim", "app"}}
PROGRAMS = ("eval", "training", "tools", "tests", "figures")


def _modules() -> dict:
    out = {}
    for p in sorted((REPO / "warp_sp").rglob("*.py")) + sorted((REPO / "kernels").glob("*.py")):
        parts = list(p.relative_to(REPO).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _imports(name: str, path: Path) -> list:
    """Every module name an import statement of the file names (absolute; ``from x import y`` gives x and x.y)."""
    pkg = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    got = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            got += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(pkg[:len(pkg) - node.level + 1] + ([node.module] if node.module else []))
            got += [base] + [f"{base}.{a.name}" for a in node.names]
    return got


def _graph():
    mods = _modules()
    return mods, {m: {t for t in _imports(m, p) if t in mods and t != m} for m, p in mods.items()}


def test_no_import_circle():
    mods, g = _graph()
    state: dict = {}
    path: list = []

    def visit(m):
        state[m] = 1
        path.append(m)
        for t in sorted(g[m]):
            if state.get(t) == 1:
                raise AssertionError("import circle: " + " -> ".join(path[path.index(t):] + [t]))
            if t not in state:
                visit(t)
        path.pop()
        state[m] = 2

    for m in sorted(mods):
        if m not in state:
            visit(m)


def test_rooms_import_only_their_floor_and_below():
    _, g = _graph()
    bad = []
    for m, targets in g.items():
        parts = m.split(".")
        if parts[0] == "kernels":
            bad += [(m, t) for t in targets if t.startswith("warp_sp")]
            continue
        if len(parts) < 2 or parts[1] not in FLOORS:
            continue
        for t in targets:
            tp = t.split(".")
            if tp[0] == "warp_sp" and len(tp) > 1 and tp[1] in FLOORS and tp[1] not in FLOORS[parts[1]]:
                bad.append((m, t))
    assert not bad, bad


def test_the_library_never_imports_a_program():
    mods = _modules()
    bad = [(m, t) for m, p in mods.items() for t in _imports(m, p) if t.split(".")[0] in PROGRAMS]
    assert not bad, bad
    # the console scripts' trampoline names the programs in data, and is the only place that does
    names = [m for m, p in mods.items() if '"eval.sweep"' in p.read_text(encoding="utf-8")]
    assert names == ["warp_sp.app.programs"], names
