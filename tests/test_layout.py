"""The layout's rules, checked on the source: imports point down, no module cycles, docs exist.

Layers, lowest first: ``swarm_common`` (what every process shares) < ``agent`` < ``simulator``
(its in-process flight drives agent controllers); ``mocap_bridge`` and ``radio_bridge`` stand on
``swarm_common`` alone; ``orchestrator`` (the ``swarm`` CLI, runs, views, batch jobs) on all.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
ALLOWED = {
    "swarm_common": set(),
    "agent": {"swarm_common"},
    "simulator": {"swarm_common", "agent"},
    "mocap_bridge": {"swarm_common"},
    "radio_bridge": {"swarm_common"},
    "orchestrator": {"swarm_common", "agent", "simulator", "mocap_bridge", "radio_bridge"},
}


def modules() -> dict[str, Path]:
    out = {}
    for package in ALLOWED:
        for path in (REPO / package).rglob("*.py"):
            name = ".".join(path.relative_to(REPO).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = path
    return out


def _type_checking_only(node: ast.AST, parents: dict[ast.AST, ast.AST]) -> bool:
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            return True
    return False


def _absolute(name: str, path: Path, node: ast.ImportFrom) -> str:
    """The module a ``from ... import`` names, relative imports resolved."""
    if node.level == 0:
        return node.module or ""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    parts = package.split(".")[: len(package.split(".")) - (node.level - 1)]
    return ".".join(parts + ([node.module] if node.module else []))


def imports() -> dict[str, set[str]]:
    """Module -> the project modules it imports (anywhere in it, except under ``if TYPE_CHECKING``)."""
    mods = modules()
    graph: dict[str, set[str]] = {name: set() for name in mods}
    for name, path in mods.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                base = _absolute(name, path, node)
                targets = [base, *(f"{base}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            if _type_checking_only(node, parents):
                continue
            graph[name] |= {t for t in targets if t in mods and t != name}
    return graph


def test_imports_point_down_the_layers():
    wrong = sorted(f"{a} imports {b}" for a, targets in imports().items() for b in targets
                   if b.split(".")[0] != a.split(".")[0] and b.split(".")[0] not in ALLOWED[a.split(".")[0]])
    assert wrong == []


def test_no_import_cycles_between_modules():
    graph = imports()
    cycles = []
    state: dict[str, int] = {}  # 1 on the stack, 2 done

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(" -> ".join(stack[stack.index(nxt):] + [nxt]))
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert cycles == []


def test_modules_are_imported_by_name_not_looked_up_at_run_time():
    """importlib hides dependencies from readers (and from the checks above): plug-ins only."""
    users = sorted(name for name, path in modules().items()
                   if re.search(r"import_module|spec_from_file_location|__import__\(", path.read_text(encoding="utf-8")))
    assert users == ["agent.factory"]


def test_every_doc_a_source_file_points_to_exists():
    mentioned = set()
    for path in [*modules().values(), *REPO.glob("tests/*.py"), REPO / "README.md", *REPO.glob("docs/*.md")]:
        mentioned |= {(path, m) for m in re.findall(r"docs/[\w\-/]+\.md", path.read_text(encoding="utf-8"))}
    missing = sorted(f"{p.relative_to(REPO)} -> {m}" for p, m in mentioned if not (REPO / m).is_file())
    assert missing == []


def test_no_two_public_classes_share_a_name():
    seen: dict[str, list[str]] = {}
    for name, path in modules().items():
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                seen.setdefault(node.name, []).append(name)
    assert {k: v for k, v in seen.items() if len(v) > 1} == {}
