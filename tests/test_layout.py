"""The package layout of docs/conventions.md ("Module layout"), held against the code.

Every import statement of every module (function-local ones included) is read with `ast`.
The modules must form no import circle, and an import may only point down the documented
order of rooms: a room imports its own modules and the rooms of lower layers, never a room of
its own layer or above. A function-local import must name on its line one reason of
LOCAL_REASONS, and a library it names must be one the import loads.
"""

from __future__ import annotations

import ast
import io
import re
import subprocess
import sys
import tokenize
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import pytest

from protocol import REPO

PACKAGES = ("protocol", "robot_model", "realtime", "flight_server", "plant_emulator", "hil",
            "rtmpc")

LAYERS: tuple[tuple[str, ...], ...] = (
    ("protocol", "realtime"),
    ("robot_model",),
    ("flight_server.sync", "flight_server.estimator", "flight_server.control",
     "plant_emulator.body", "plant_emulator.actuation", "plant_emulator.environment",
     "plant_emulator.sensors"),
    ("flight_server.core", "plant_emulator.config", "plant_emulator.faults", "plant_emulator.rig",
     "plant_emulator.truth"),
    ("flight_server.shell", "plant_emulator.scenario"),
    ("flight_server.client", "plant_emulator.core", "plant_emulator.balance"),
    ("plant_emulator.shell", "flight_server.console"),
    ("flight_server", "plant_emulator.cli", "plant_emulator"),
    ("hil",),
    ("rtmpc.problem", "rtmpc.workspace", "rtmpc.identify"),
    ("rtmpc.reference",),
    ("rtmpc.expert",),
    ("rtmpc.imitation",),
    ("rtmpc.artifact", "rtmpc.embedded"),
    ("rtmpc.budgets", "rtmpc.evaluation"),
    ("rtmpc.chain",),
    ("rtmpc.ilstudy",),
    ("rtmpc.commands",),
    ("rtmpc.cli", "rtmpc"),
)
"""Rooms from the bottom up. A module's room is the longest room name that is its name or a
prefix of it at a dot (plant_emulator.core is a room of its own; plant_emulator, its
package `__init__`, sits above the modules it re-exports). A package split into rooms keeps
its `__init__` alone in its own room: each new module of it is given a room here."""

APART = (("flight_server", "plant_emulator"),)
"""Packages that never import each other (they meet only over UDP)."""

REAL_TIME = ("protocol", "robot_model", "realtime", "flight_server", "plant_emulator", "hil")
"""Packages of the real-time path and of the harness: torch and casadi never load with them."""

LOCAL_REASONS = ("torch", "casadi", "matplotlib", "scipy", "foxglove", "start-up", "optional")
"""A function-local import names on its line why it is local: the heavy library it keeps off
the real-time path (the import must load it), start-up time of a command line, or an optional
dependency that not every install has (not a plain dependency in pyproject.toml)."""


@dataclass(frozen=True)
class Edge:
    """An import of module `dst` by module `src` at `line`; `local` inside a function."""

    src: str
    dst: str
    line: int
    local: bool
    text: str


@dataclass(frozen=True)
class LocalImport:
    """A function-local import statement of module `src` at `line`.

    targets: the modules it imports, by full name. comment: the `#` comments on its lines.
    """

    src: str
    line: int
    targets: tuple[str, ...]
    text: str
    comment: str


def module_of(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def project_modules(root: Path) -> dict[str, Path]:
    mods: dict[str, Path] = {}
    for pkg in PACKAGES:
        for p in sorted((root / pkg).rglob("*.py")):
            if "__pycache__" not in p.parts:
                mods[module_of(p, root)] = p
    return mods


def _inside(tree: ast.AST) -> tuple[set[int], set[int]]:
    """ids of the import nodes inside a function body, and of those under `if TYPE_CHECKING:`."""
    local: set[int] = set()
    typing_only: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            into = local
        elif isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            into = typing_only
        else:
            continue
        for sub in ast.walk(node):
            if isinstance(sub, ast.Import | ast.ImportFrom):
                into.add(id(sub))
    return local, typing_only


def _targets(node: ast.Import | ast.ImportFrom, mods: dict[str, Path]) -> list[str]:
    """The modules an import statement imports, by full name (a name imported from a package
    is its submodule when there is one)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    if node.level or not node.module:
        return []
    subs = [f"{node.module}.{a.name}" for a in node.names]
    return [sub if sub in mods else node.module for sub in subs]


def _comments(text: str) -> dict[int, str]:
    """The `#` comment of each line that has one, by line number."""
    return {tok.start[0]: tok.string
            for tok in tokenize.generate_tokens(io.StringIO(text).readline)
            if tok.type == tokenize.COMMENT}


@dataclass(frozen=True, repr=False)
class Parsed:
    """Every import statement of the project's modules under one root."""

    mods: dict[str, Path]
    edges: list[Edge]
    """Imports of a project module by a project module."""
    loaded_with: dict[str, set[str]]
    """Modules each project module imports when it loads (function bodies and
    `if TYPE_CHECKING:` blocks left out), by full name."""
    local: list[LocalImport]


def parse(root: Path) -> Parsed:
    mods = project_modules(root)
    edges: list[Edge] = []
    loaded_with: dict[str, set[str]] = {m: set() for m in mods}
    local_imports: list[LocalImport] = []
    for src, path in mods.items():
        text = path.read_text()
        lines = text.splitlines()
        comments = _comments(text)
        tree = ast.parse(text)
        local, typing_only = _inside(tree)
        for node in ast.walk(tree):
            if not isinstance(node, ast.Import | ast.ImportFrom):
                continue
            end = node.end_lineno or node.lineno
            line = "\n".join(lines[node.lineno - 1:end])
            targets = _targets(node, mods)
            if id(node) in local:
                comment = " ".join(comments.get(i, "") for i in range(node.lineno, end + 1))
                local_imports.append(LocalImport(src, node.lineno, tuple(targets),
                                                 line.strip(), comment))
            elif id(node) not in typing_only:
                loaded_with[src].update(targets)
            edges += [Edge(src, dst, node.lineno, id(node) in local, line)
                      for dst in targets if dst in mods]
    return Parsed(mods, edges, loaded_with, local_imports)


def import_edges(root: Path) -> tuple[dict[str, Path], list[Edge]]:
    """Every import of a project module by a project module."""
    parsed = parse(root)
    return parsed.mods, parsed.edges


def room_of(module: str) -> str:
    rooms = [r for layer in LAYERS for r in layer]
    best = ""
    for r in rooms:
        if (module == r or module.startswith(r + ".")) and len(r) > len(best):
            best = r
    return best


def layer_of(room: str) -> int:
    for i, layer in enumerate(LAYERS):
        if room in layer:
            return i
    raise KeyError(room)


def unroomed(modules: Iterable[str]) -> list[str]:
    """Modules outside every room, or left in the room of a package that is split into rooms
    (that room holds the package's `__init__` alone)."""
    rooms = [r for layer in LAYERS for r in layer]
    out = []
    for m in modules:
        r = room_of(m)
        if not r or (r != m and any(x.startswith(r + ".") for x in rooms)):
            out.append(m)
    return out


def cycles(mods: dict[str, Path], edges: list[Edge]) -> list[list[str]]:
    """The strongly connected components of more than one module, or of one importing itself."""
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for e in edges:
        graph[e.src].add(e.dst)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        # iterative Tarjan: (node, iterator over its successors)
        work = [(v, iter(sorted(graph[v])))]
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        while work:
            node, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[node] = min(low[node], index[w])
            else:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1 or node in graph[node]:
                        out.append(sorted(comp))

    for m in sorted(graph):
        if m not in index:
            visit(m)
    return out


def violations(mods: dict[str, Path], edges: list[Edge], root: Path) -> list[str]:
    """Imports that run up or across the documented order."""
    bad = []
    for e in edges:
        a, b = room_of(e.src), room_of(e.dst)
        where = f"{mods[e.src].relative_to(root)}:{e.line}: {e.src} imports {e.dst}"
        if not a or not b:
            bad.append(f"{where} (a module outside every documented room)")
            continue
        for x, y in APART:
            ta, tb = e.src.split(".")[0], e.dst.split(".")[0]
            if {ta, tb} == {x, y}:
                bad.append(f"{where} ({x} and {y} never import each other)")
        if a == b:
            if e.dst == a and e.src.startswith(a + "."):
                bad.append(f"{where} (a module imports its own package's __init__)")
            continue
        if layer_of(b) >= layer_of(a):
            bad.append(f"{where} (room {a} of layer {layer_of(a)} imports room {b} of layer "
                       f"{layer_of(b)})")
    return bad


def loads(module: str, parsed: Parsed) -> set[str]:
    """Top-level package names of everything that importing `module` loads (as far as the
    project's own modules say: their parent packages and their module-level imports)."""
    seen: set[str] = set()
    todo = [module]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        parts = m.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]
        todo += sorted(parsed.loaded_with.get(m, ()))
    return {m.split(".")[0] for m in seen}


def plain_dependencies(root: Path) -> set[str]:
    """Import names of the dependencies every install has (pyproject.toml, no marker)."""
    path = root / "pyproject.toml"
    if not path.exists():
        return set()
    deps = tomllib.loads(path.read_text())["project"]["dependencies"]
    return {re.split(r"[^\w.-]", d, maxsplit=1)[0].replace("-", "_") for d in deps
            if ";" not in d}


def unexplained(parsed: Parsed, root: Path) -> list[str]:
    """Function-local imports whose comment names no reason of LOCAL_REASONS, or names only
    libraries the import does not load."""
    plain = plain_dependencies(root)
    out = []
    for imp in parsed.local:
        where = f"{parsed.mods[imp.src].relative_to(root)}:{imp.line}: {imp.text}"
        named = [r for r in LOCAL_REASONS
                 if re.search(rf"(?<![\w-]){re.escape(r)}(?![\w-])", imp.comment)]
        if not named:
            out.append(f"{where} (its comment names none of LOCAL_REASONS)")
            continue
        loaded = set().union(*(loads(t, parsed) for t in imp.targets))
        optional = not ({t.split(".")[0] for t in imp.targets} & (plain | set(PACKAGES)))
        if not any(r == "start-up" or r in loaded or (r == "optional" and optional)
                   for r in named):
            out.append(f"{where} (it loads none of {', '.join(named)})")
    return out


@pytest.fixture(scope="module")
def tree() -> Parsed:
    return parse(REPO)


def test_every_module_has_a_room(tree: Parsed) -> None:
    assert unroomed(tree.mods) == []


def test_no_import_circle(tree: Parsed) -> None:
    assert cycles(tree.mods, tree.edges) == []


def test_imports_point_down_the_documented_order(tree: Parsed) -> None:
    assert violations(tree.mods, tree.edges, REPO) == []


def test_function_local_imports_say_why(tree: Parsed) -> None:
    assert unexplained(tree, REPO) == []


def test_the_checks_fail_on_a_planted_tree(tmp_path: Path) -> None:
    """The same functions on a small tree with a circle, an upward import and local imports
    without a reason or with a wrong one."""
    for mod, body in {
        "protocol/__init__.py": "",
        "protocol/a.py": "from protocol.b import y\nx = 1\n",
        "protocol/b.py": "from protocol.a import x\ny = 2\n",
        "robot_model/__init__.py": "",
        "robot_model/m.py": ("from protocol.a import x\n\n\n"
                             "def f() -> None:\n"
                             "    import json\n"
                             "    import scipy.linalg  # scipy: the solver\n"
                             "    from protocol.b import y  # torch: not loaded by protocol.b\n"
                             "    import numpy  # start-up: a test\n"
                             "    import uvloop  # optional: not on every platform\n"
                             "    import msgpack  # optional: but a plain dependency\n"),
        "pyproject.toml": ('[project]\ndependencies = ["numpy>=1.26", "msgpack>=1.0",\n'
                           '                "uvloop>=0.19; sys_platform != \'win32\'"]\n'),
        "realtime/__init__.py": "",
        "realtime/t.py": "from robot_model.m import x\n",
    }.items():
        (tmp_path / mod).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / mod).write_text(body)
    parsed = parse(tmp_path)
    assert cycles(parsed.mods, parsed.edges) == [["protocol.a", "protocol.b"]]
    bad = [v for v in violations(parsed.mods, parsed.edges, tmp_path)
           if "realtime.t imports robot_model.m" in v]
    assert len(bad) == 1 and "layer 0 imports room robot_model of layer 1" in bad[0]
    silent = unexplained(parsed, tmp_path)
    assert len(silent) == 3
    assert silent[0].startswith("robot_model/m.py:5: import json (its comment names none")
    assert silent[1].startswith("robot_model/m.py:7: from protocol.b import y")
    assert silent[1].endswith("(it loads none of torch)")
    assert silent[2].startswith("robot_model/m.py:10: import msgpack")
    assert unroomed(["plant_emulator", "plant_emulator.core", "plant_emulator.new", "hil.new",
                     "elsewhere"]) == ["plant_emulator.new", "elsewhere"]


def test_real_time_path_never_loads_torch_or_casadi() -> None:
    mods = [m for m in project_modules(REPO) if m.split(".")[0] in REAL_TIME]
    code = ("import importlib, sys\n"
            f"for m in {mods!r}:\n"
            "    importlib.import_module(m)\n"
            "bad = sorted(m for m in ('torch', 'casadi') if m in sys.modules)\n"
            "assert not bad, bad\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=120)
