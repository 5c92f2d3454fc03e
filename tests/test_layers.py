"""The house without circles: every import in src/tubempc (module level, inside functions and
under TYPE_CHECKING alike) goes to the same package or a lower layer, and the module graph has
no cycle (STYLE.md, "Layers")."""

from __future__ import annotations

import ast
from pathlib import Path

import tubempc

ROOT = Path(tubempc.__file__).parent
LAYERS = {"errors": 0, "_version": 0, "processes": 0, "registry": 0, "vehicle": 1,
          "reference": 1, "learning": 2, "control": 3, "sim": 4, "training": 5, "experiments": 6}


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for path in sorted(ROOT.rglob("*.py")):
        name = _module_name(path)
        targets: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets.add(node.module)
            elif isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
        graph[name] = {t for t in targets if t.startswith("tubempc")}
    return graph


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYERS[parts[1]] if len(parts) > 1 else None  # None: the package's facade


def test_every_package_has_a_layer() -> None:
    packages = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    packages |= {p.stem for p in ROOT.glob("*.py") if p.stem != "__init__"}
    assert packages == set(LAYERS)


def test_imports_go_down_only() -> None:
    """The facade `tubempc/__init__.py` may import anything; nothing imports the facade."""
    upward = []
    for module, targets in _imports().items():
        own = _layer(module)
        for target in targets:
            theirs = _layer(target)
            if theirs is None:
                upward.append(f"{module} -> {target} (the facade)")
            elif own is not None and (theirs > own or (theirs == own and module.split(".")[1]
                                                       != target.split(".")[1] and own > 1)):
                upward.append(f"{module} -> {target}")
    assert upward == []


def test_module_graph_is_acyclic() -> None:
    graph = _imports()
    graph = {m: {t for t in ts if t in graph and t != m} for m, ts in graph.items()}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycles.append([*stack[stack.index(t):], t] if t in stack else [m, t])
            elif t not in state:
                visit(t, [*stack, t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert cycles == []


def test_the_runtime_imports_no_torch():
    """learning/ is the torch-free runtime: the controllers and the loop run without torch."""
    import subprocess
    import sys

    code = ("import sys, tubempc, tubempc.control, tubempc.learning, tubempc.sim.closed_loop; "
            "tubempc.run('tube-dnn', 'dlc-80-0.85'); print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "False"
