"""The packages' layers: each imports only the layers below it, and no import cycle anywhere.

Every ``.py`` file of the project's packages is parsed (nothing is imported), and every import
in it counts: at module level, under ``if TYPE_CHECKING:`` and inside functions. The layers, from
the ground floor up:

- ``rules`` (the coverage world's shared rules) and ``protocol`` (the wire), independent of each other;
- ``sim_server`` (the simulator) and ``agents`` (planners, the robot's memory, policies), which
  never import each other: an agent reaches a simulator only through the protocol;
- ``evaluation``, then ``trainer`` (which may use the evaluation: periodic evaluation, the
  imitation's teacher);
- the tools on top: ``benchmarks``, ``covrl`` (the command line) and ``experiments``.

The folders are installed as ``covrl``'s subpackages (``./trainer`` is ``covrl.trainer``), so the
code imports ``covrl.trainer.train``; this test reads that as the folder ``trainer``, and an
import of a bare folder name (``import trainer``) is an error of its own: it works only from the
repository's root, never in an install.
"""

from __future__ import annotations

import ast
import tomllib
from collections import defaultdict
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parent.parent

_GROUND = {"rules", "protocol"}
#: package -> the project packages it may import.
ALLOWED: dict[str, set[str]] = {
    "rules": set(),
    "protocol": set(),
    "sim_server": _GROUND,
    "agents": _GROUND,
    "evaluation": _GROUND | {"agents"},
    "trainer": _GROUND | {"agents", "evaluation"},
    "benchmarks": _GROUND | {"sim_server", "agents", "evaluation", "trainer"},
    "covrl": _GROUND | {"sim_server", "agents", "evaluation", "trainer", "benchmarks"},
    "experiments": _GROUND | {"sim_server", "agents", "evaluation", "trainer"},
}
#: packages that reach a simulator only through the protocol (a local simulator is a process).
NEVER_SIMULATOR = ("agents", "evaluation", "trainer")
#: the folders installed as ``covrl.<folder>``, read from pyproject.toml's package-dir.
INSTALLED_FOLDERS = tuple(
    name.removeprefix("covrl.")
    for name in tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    if name != "covrl"
)


class Import(NamedTuple):
    """One import statement's target, as a module path, and where it is."""

    source: str  # importing module, by folder, e.g. "trainer.train"
    target: str  # imported module, by folder, e.g. "agents.checkpoints" for covrl.agents.checkpoints
    file: str  # path relative to the root
    line: int


def module_name(path: Path, root: Path) -> str:
    """``trainer/train.py`` -> ``trainer.train``; ``agents/__init__.py`` -> ``agents``."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, root: Path) -> list[Import]:
    """Every import in the file at ``path`` (relative ones resolved), at any depth of the code."""
    source = module_name(path, root)
    package = source if path.name == "__init__.py" else source.rpartition(".")[0]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [folder_of(alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = folder_of(node.module or "")
            # ``from a import b`` imports the module a.b when there is one, else a name of a.
            targets = [_submodule(root, module, alias.name) for alias in node.names]
        else:
            continue
        relative = str(path.relative_to(root))
        found.extend(Import(source, target, relative, node.lineno) for target in targets)
    return found


def folder_of(module: str) -> str:
    """``covrl.trainer.train`` -> ``trainer.train`` (the installed name -> the repository's folder).

    ``covrl`` and ``covrl.cli`` stay as they are: ``covrl`` is a folder of its own.
    """
    head, _, rest = module.partition(".")
    if head == "covrl" and rest.partition(".")[0] in INSTALLED_FOLDERS:
        return rest
    return module


def _submodule(root: Path, module: str, name: str) -> str:
    candidate = root.joinpath(*module.split("."), name)
    if candidate.with_suffix(".py").is_file() or (candidate / "__init__.py").is_file():
        return f"{module}.{name}"
    return module


def project_imports(root: Path, packages: list[str]) -> list[Import]:
    """The imports of every file of ``packages`` that name one of ``packages``."""
    found = []
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            found.extend(i for i in imports_of(path, root) if i.target.partition(".")[0] in packages)
    return found


def forbidden(found: list[Import], allowed: dict[str, set[str]]) -> list[str]:
    """One line per import from one package into another that ``allowed`` does not list."""
    lines = []
    for i in found:
        mine, theirs = i.source.partition(".")[0], i.target.partition(".")[0]
        if mine != theirs and theirs not in allowed[mine]:
            may = ", ".join(sorted(allowed[mine])) or "no other package"
            lines.append(f"{i.file}:{i.line}: {mine} imports {i.target} ({mine} may import {may})")
    return lines


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (or a node importing itself), each sorted, in order."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:  # Tarjan's algorithm
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for other in sorted(edges.get(node, ())):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in on_stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1 or node in edges.get(node, ()):
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return sorted(found)


def _where(found: list[Import], members: list[str], key) -> list[str]:
    """The imports between ``members`` (compared through ``key``), for a failure message."""
    lines = (
        f"{i.file}:{i.line}: {i.source} imports {i.target}"
        for i in found
        if key(i.source) in members and key(i.target) in members and key(i.source) != key(i.target)
    )
    return list(dict.fromkeys(lines))


@pytest.fixture(scope="module")
def found() -> list[Import]:
    return project_imports(ROOT, list(ALLOWED))


def test_every_package_has_a_layer():
    packages = sorted(p.parent.name for p in ROOT.glob("*/__init__.py"))
    missing = [p for p in packages if p not in ALLOWED and p != "tests"]
    assert not missing, f"packages without a layer in tests/test_layering.py's ALLOWED: {missing}; add them there"


def test_packages_import_only_the_layers_below_them(found):
    assert len(found) > 100  # the parse saw the project's imports
    bad = forbidden(found, ALLOWED)
    assert not bad, "imports across layers that the layer table forbids:\n" + "\n".join(bad)


def test_no_cycle_between_packages(found):
    top = lambda module: module.partition(".")[0]  # noqa: E731
    edges: dict[str, set[str]] = defaultdict(set)
    for i in found:
        if top(i.source) != top(i.target):
            edges[top(i.source)].add(top(i.target))
    assert edges["trainer"] and edges["sim_server"]  # the graph is the project's
    loops = cycles(edges)
    details = [line for loop in loops for line in _where(found, loop, top)]
    assert not loops, f"import cycles between packages: {loops}\n" + "\n".join(details)
    assert not cycles(ALLOWED), "the layer table itself has a cycle"


@pytest.mark.parametrize("package", NEVER_SIMULATOR)
def test_clients_of_the_simulator_never_import_it(found, package):
    bad = [
        f"{i.file}:{i.line}: imports {i.target}"
        for i in found
        if i.source.partition(".")[0] == package and i.target.partition(".")[0] == "sim_server"
    ]
    assert not bad, (
        f"{package} must reach a simulator through the protocol (protocol.local starts one as a process):\n" + "\n".join(bad)
    )


def test_no_cycle_between_the_simulators_modules(found):
    edges: dict[str, set[str]] = defaultdict(set)
    inside = [i for i in found if i.source.startswith("sim_server") and i.target.startswith("sim_server")]
    for i in inside:
        if i.source != i.target:
            edges[i.source].add(i.target)
    assert "sim_server.world" in edges  # the simulator's own imports were seen
    loops = cycles(edges)
    details = [line for loop in loops for line in _where(inside, loop, lambda m: m)]
    assert not loops, f"import cycles inside sim_server: {loops}\n" + "\n".join(details)


def test_the_checks_name_a_forbidden_import_and_a_cycle(tmp_path):
    """A made-up project with an agent that imports the simulator, inside a function, and a cycle."""
    for package in ("agents", "sim_server", "rules"):
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    (tmp_path / "agents" / "cheat.py").write_text("import numpy\n\n\ndef peek():\n    from sim_server.world import World\n")
    (tmp_path / "sim_server" / "world.py").write_text("from . import physics\n")
    (tmp_path / "sim_server" / "physics.py").write_text("from sim_server.world import World\n")
    (tmp_path / "rules" / "grid.py").write_text("from rules import grid\n")
    found = project_imports(tmp_path, ["agents", "sim_server", "rules"])
    bad = forbidden(found, {"agents": {"rules"}, "sim_server": {"rules"}, "rules": set()})
    assert bad == ["agents/cheat.py:5: agents imports sim_server.world (agents may import rules)"]
    edges: dict[str, set[str]] = defaultdict(set)
    for i in found:
        edges[i.source].add(i.target)
    assert cycles(edges) == [["rules.grid"], ["sim_server.physics", "sim_server.world"]]


def bare_imports(path: Path, root: Path) -> list[str]:
    """The imports in ``path`` of a folder by its bare name (``from trainer import x``), one line each."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and not node.level:
            names = [node.module or ""]
        else:
            continue
        for name in names:
            if name.partition(".")[0] in INSTALLED_FOLDERS:
                lines.append(f"{path.relative_to(root)}:{node.lineno}: imports {name}; write covrl.{name}")
    return lines


def test_the_code_imports_the_folders_through_covrl():
    """Everything, the tests and experiments included, imports ``covrl.trainer``, never ``trainer``."""
    sources = [p for folder in [*ALLOWED, "tests", "examples"] for p in sorted((ROOT / folder).rglob("*.py"))]
    assert len(sources) > 100
    bad = [line for path in sources for line in bare_imports(path, ROOT)]
    assert not bad, "imports that work only from the repository's root, never in an install:\n" + "\n".join(bad)


def test_a_bare_import_is_named(tmp_path):
    (tmp_path / "tool.py").write_text("import numpy\nfrom covrl.trainer import train\n\n\ndef f():\n    import trainer.train\n")
    assert bare_imports(tmp_path / "tool.py", tmp_path) == ["tool.py:6: imports trainer.train; write covrl.trainer.train"]
