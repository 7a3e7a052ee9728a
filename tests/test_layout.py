"""The house's rules, read from the source: imports run one way (analysis/ -> the five scripts -> sim/ -> xsvla/;
model.py and data.py import only xsvla/), no import cycle, and no project import inside a function."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {"model", "data", "csd", "lfm", "sim_eval"}
ROOMS = {"xsvla", "sim", "analysis"}
# what each part may import from the project: a part is a room or one of the five scripts
ALLOWED = {"xsvla": {"xsvla"}, "sim": {"sim", "xsvla"}, "model": {"xsvla"}, "data": {"xsvla"},
           "csd": {"model", "data", "sim", "xsvla"}, "lfm": {"model", "data", "sim", "xsvla"},
           "sim_eval": {"model", "data", "sim", "xsvla"}, "analysis": {*SCRIPTS, "sim", "xsvla", "analysis"}}


def modules() -> dict[str, Path]:
    files = [ROOT / f"{s}.py" for s in SCRIPTS] + [p for r in ROOMS for p in sorted((ROOT / r).glob("*.py"))]
    return {".".join(p.relative_to(ROOT).with_suffix("").parts): p for p in files if p.name != "__init__.py"}


def project_imports(tree: ast.AST, known: set[str]):
    """(node, imported module) for every import of a project module in tree."""
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        for n in names:
            if n in known or n.split(".")[0] in SCRIPTS:
                yield node, n


def test_imports_point_one_way_without_cycles_or_function_level_imports():
    mods = modules()
    known = set(mods) | ROOMS
    part = lambda m: m.split(".")[0]
    graph, wrong, inside = {}, [], []
    for name, path in mods.items():
        tree = ast.parse(path.read_text())
        in_function = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                       for n in ast.walk(f)}
        graph[name] = set()
        for node, target in project_imports(tree, known):
            if target not in mods:
                continue  # "from sim import record" yields both "sim" and "sim.record"; the module is the edge
            graph[name].add(target)
            if part(target) not in ALLOWED[part(name)]:
                wrong.append(f"{name} imports {target}")
            if id(node) in in_function:
                inside.append(f"{name}:{node.lineno} imports {target} inside a function")
    assert not wrong and not inside, wrong + inside

    state = {}

    def visit(m, stack):
        state[m] = "open"
        for t in sorted(graph[m]):
            assert state.get(t) != "open", f"import cycle: {' -> '.join([*stack, m, t])}"
            if t not in state:
                visit(t, [*stack, m])
        state[m] = "done"

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    assert {"model", "lfm", "sim.tabletop", "xsvla.runtime", "analysis.results"} <= set(graph)  # it read the tree
