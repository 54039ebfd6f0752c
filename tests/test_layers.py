"""The package's layers only point down: learning -> cds -> kinematics -> demos -> service -> sim -> experiments.

Every import inside ``cds_service`` (at module level or inside a function) is read from the
source. A module may import its own layer's modules or lower layers', never a higher layer's,
and the packages import each other in no circle.
"""

import ast
from pathlib import Path

import cds_service

ROOT = Path(cds_service.__file__).parent
#: Lower number, lower layer. Top-level modules not listed are experiments (the top).
LAYERS = {
    "errors": 0,
    "_numeric": 0,
    "config": 0,
    "learning": 1,
    "datasets": 1,
    "cds": 2,
    "kinematics": 3,
    "demos": 4,
    "service": 5,
    "sim": 6,
}
TOP = 7


def _layer(module: str) -> int:
    return LAYERS.get(module.split(".")[0], TOP)


def _imports():
    """(importing module, imported module) for every import of cds_service by cds_service."""
    for path in ROOT.rglob("*.py"):
        rel = path.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        here = ".".join(parts) or "__init__"
        package = parts[:-1] if path.name != "__init__.py" else parts
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package[: len(package) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                elif node.module and node.module.startswith("cds_service."):
                    target = node.module[len("cds_service.") :]
                else:
                    continue
                names = [target] if node.module else [f"{target}.{a.name}".strip(".") for a in node.names]
                for name in names:
                    yield here, name
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("cds_service."):
                        yield here, a.name[len("cds_service.") :]


def test_no_import_points_up():
    up = sorted(f"{a} imports {b}" for a, b in _imports() if a != "__init__" and b and _layer(b) > _layer(a))
    assert not up, "imports that point up a layer:\n" + "\n".join(up)


def _in_circles(edges: dict) -> list:
    """The nodes of a directed graph that can reach themselves."""

    def reach(start):
        seen, todo = set(), [start]
        while todo:
            for n in edges.get(todo.pop(), ()):
                if n not in seen:
                    seen.add(n)
                    todo.append(n)
        return seen

    return sorted(n for n in edges if n in reach(n))


def test_packages_import_each_other_in_no_circle():
    edges = {}
    for a, b in _imports():
        pa, pb = a.split(".")[0], b.split(".")[0] if b else ""
        if pb and pa != pb and a != "__init__":
            edges.setdefault(pa, set()).add(pb)
    circles = _in_circles(edges)
    assert not circles, f"packages in an import circle: {circles}"


def test_modules_import_each_other_in_no_circle():
    edges = {}
    for a, b in _imports():
        if a != "__init__":
            edges.setdefault(a, set()).add(b)
    circles = _in_circles(edges)
    assert not circles, f"modules in an import circle: {circles}"


def test_the_service_rooms_point_one_way():
    """Inside ``service``: the control core knows no transport and no bridge, the bridges no node."""
    rooms = {"protocol": 0, "session": 0, "control": 1, "bridges": 1, "transport": 2, "tools": 3}

    def room(module: str) -> str | None:
        parts = module.split(".")
        return parts[1] if parts[0] == "service" and len(parts) > 1 else None

    edges, wrong = {}, []
    for a, b in _imports():
        ra, rb = room(a), room(b)
        if ra is None or rb is None or ra == rb or rb not in rooms:
            continue
        edges.setdefault(ra, set()).add(rb)
        if rooms[rb] >= rooms[ra]:
            wrong.append(f"{a} imports {b}")
    assert set(rooms) >= {room(m) for m, _ in _imports() if room(m)}, "a module of service/ in no room"
    assert not wrong, "imports between the service's rooms that do not point down:\n" + "\n".join(sorted(wrong))
    assert not _in_circles(edges)


def test_the_runner_is_given_what_it_needs_and_knows_no_node():
    """In ``service.transport``: clock <- ports <- runners <- node; nothing points back up."""
    order = {"clock": 0, "ports": 1, "runners": 2, "node": 3}
    wrong = []
    for a, b in _imports():
        pa, pb = a.split("."), b.split(".")
        if pa[:2] == pb[:2] == ["service", "transport"] and len(pa) > 2 and len(pb) > 2:
            if pa[2] in order and pb[2] in order and order[pb[2]] >= order[pa[2]] and pa[2] != pb[2]:
                wrong.append(f"{a} imports {b}")
    assert not wrong, "transport modules that point up:\n" + "\n".join(wrong)
    import inspect

    from cds_service.service.transport.runners import LockstepRunner, RealtimeRunner

    for runner in (LockstepRunner, RealtimeRunner):
        assert list(inspect.signature(runner).parameters) == ["ports", "config", "stats", "clock"]


def test_no_function_of_the_package_is_over_60_lines():
    long = []
    for path in ROOT.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > 60:
                    long.append(f"{path.relative_to(ROOT)}: {node.name} ({n} lines)")
    assert not long, "functions over 60 lines:\n" + "\n".join(long)


def test_the_benchmarks_sit_apart_from_the_library():
    """``cds_service.bench`` is run by the CLI (``cds bench``) and the showcase only: no library code imports it."""
    users = {a for a, b in _imports() if b.split(".")[0] == "bench" and a.split(".")[0] != "bench"}
    assert users <= {"cli", "experiments.showcase"}, users
    assert not [b for a, b in _imports() if a.startswith("bench") and b.startswith("experiments")]


def test_the_control_loop_is_a_small_driver_around_the_pure_step():
    """``ControlLoop`` holds the state and the inputs; intake, tick and status are functions of their own."""
    path = ROOT / "service" / "control" / "loop.py"
    (cls,) = [
        n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.ClassDef) and n.name == "ControlLoop"
    ]
    assert cls.end_lineno - cls.lineno + 1 <= 150
    control = {b for a, b in _imports() if a == "service.control.tick"}
    assert not any(b.startswith("service.control.loop") for b in control)  # the step knows no driver
