"""The rooms' import order: sim -> data -> demo -> policy -> train -> evaluate, with robot
above policy and the shared modules (files, overrides, control) below everything; no room
imports one above it, and no two packages import each other. Every import counts,
function-level and ``TYPE_CHECKING`` ones included, since each is a dependency.

Data flows sim -> demo -> data, but demo imports data: demonstrations are written in the
episode format the data room owns (``data.episode``), which knows nothing of who made
them."""

import ast
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

import microhook

CHAIN = ["sim", "data", "demo", "policy", "train", "evaluate"]
SHARED = {"files", "overrides", "control", "devices", "workers"}
"""Top-level modules every room may use; they import no room."""
ENTRY = {"cli", "reproduce", "bench", "__init__"}
"""Top-level entry points: they may import anything and nothing imports them."""


def allowed_rooms() -> dict[str, set[str]]:
    allowed = {"shared": set()}
    for i, room in enumerate(CHAIN):
        allowed[room] = {"shared", *CHAIN[:i]}
    allowed["robot"] = {"shared", "sim", "demo", "data", "policy"}
    allowed["entry"] = {"shared", "robot", "entry", *CHAIN}
    return allowed


def room_of(parts: tuple[str, ...]) -> str | None:
    """The room of module ``microhook.<parts>`` (None for the package itself)."""
    if not parts:
        return None
    head = parts[0]
    if head in SHARED:
        return "shared"
    if head in ENTRY:
        return "entry"
    return head


def imported_modules(path: Path, package: tuple[str, ...]) -> list[tuple[int, tuple[str, ...]]]:
    """(line, module parts under ``microhook``) of every import of ``microhook`` in a file
    whose package is ``package`` (for relative imports)."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ("microhook", *package)[: len(package) + 2 - node.level]
                names = [".".join([*base, *([node.module] if node.module else [])])]
            else:
                names = [node.module or ""]
        for name in names:
            parts = tuple(name.split("."))
            if parts[0] == "microhook":
                found.append((node.lineno, parts[1:]))
    return found


def import_graph(root: Path) -> list[tuple[str, int, str, str]]:
    """(file, line, importer's room, imported room) of every import across rooms."""
    edges = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).with_suffix("").parts
        source = room_of(rel)
        for line, parts in imported_modules(path, rel[:-1]):
            target = room_of(parts)
            if target is not None and target != source:
                edges.append((str(path.relative_to(root)), line, source, target))
    return edges


def violations(edges: list[tuple[str, int, str, str]]) -> list[str]:
    allowed = allowed_rooms()
    return [
        f"{file}:{line}: {source} imports {target} (it may import only {sorted(allowed[source])})"
        for file, line, source, target in edges
        if target not in allowed.get(source, set())
    ]


def package_cycle(edges: list[tuple[str, int, str, str]]) -> list[str] | None:
    graph: dict[str, set[str]] = {}
    for _, _, source, target in edges:
        graph.setdefault(source, set()).add(target)
    try:
        tuple(TopologicalSorter(graph).static_order())
    except CycleError as err:
        return list(err.args[1])
    return None


ROOT = Path(microhook.__file__).parent


def test_no_room_imports_one_above_it():
    edges = import_graph(ROOT)
    assert {source for _, _, source, _ in edges} >= {*CHAIN[1:], "robot", "entry"}
    assert violations(edges) == []


def test_no_two_packages_import_each_other():
    assert package_cycle(import_graph(ROOT)) is None


def test_the_checks_see_an_upward_import_and_a_cycle(tmp_path):
    """On a made-up tree: data importing policy inside a function, and policy importing data
    relatively at module level (a cycle)."""
    (tmp_path / "data").mkdir()
    (tmp_path / "policy").mkdir()
    (tmp_path / "data" / "cache.py").write_text(
        "def load():\n    from microhook.policy.backbones import cache_dir\n"
    )
    (tmp_path / "policy" / "inference.py").write_text("from ..data import dataset\n")
    edges = import_graph(tmp_path)
    assert sorted(edges) == [
        ("data/cache.py", 2, "data", "policy"),
        ("policy/inference.py", 1, "policy", "data"),
    ]
    [message] = violations(edges)
    assert message.startswith("data/cache.py:2: data imports policy")
    assert sorted(package_cycle(edges) or []) == ["data", "data", "policy"]
