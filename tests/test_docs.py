"""The Python examples in the documentation parse, and use no name they never define or import.

Examples that need a running simulator, another library or minutes of training are not run
here; this catches what renames leave behind (an example that imports ``covrl.trainer`` and then
calls ``trainer.RemoteVecEnv``), and the imports of covrl's own modules are checked to exist.
"""

from __future__ import annotations

import ast
import builtins
import importlib.util
import re
from pathlib import Path

import pytest

from conftest import REPO_ROOT

DOCUMENTS = sorted([REPO_ROOT / "README.md", *(REPO_ROOT / "docs").glob("*.md"), *(REPO_ROOT / "examples").glob("*/README.md")])
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def snippets() -> list[tuple[str, str]]:
    """``(document:line, code)`` of every fenced ``python`` block."""
    found = []
    for path in DOCUMENTS:
        text = path.read_text(encoding="utf-8")
        for match in FENCE.finditer(text):
            line = text.count("\n", 0, match.start()) + 2
            found.append((f"{path.relative_to(REPO_ROOT)}:{line}", match.group(1)))
    return found


def undefined_names(code: str) -> list[str]:
    """Names the code reads but never binds (anywhere in it) nor imports, and that are no builtin."""
    tree = ast.parse(code)
    bound = set(dir(builtins))
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            bound.update((alias.asname or alias.name).partition(".")[0] for alias in node.names)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, (ast.Store, ast.Del)):
            bound.add(node.id)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            bound.add(node.name)
        elif isinstance(node, ast.arg):
            bound.add(node.arg)
        elif isinstance(node, ast.ExceptHandler) and node.name:
            bound.add(node.name)
    read = [node for node in ast.walk(tree) if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load)]
    return sorted({node.id for node in read if node.id not in bound})


def covrl_imports(code: str) -> list[str]:
    """The covrl modules the code imports (``from covrl.trainer import X`` -> ``covrl.trainer``)."""
    modules = []
    for node in ast.walk(ast.parse(code)):
        if isinstance(node, ast.Import):
            modules += [alias.name for alias in node.names if alias.name.split(".")[0] == "covrl"]
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "covrl":
            modules.append(node.module)
    return modules


SNIPPETS = snippets()


def test_the_documents_have_examples():
    assert len(SNIPPETS) >= 4, [where for where, _ in SNIPPETS]


@pytest.mark.parametrize("where, code", SNIPPETS, ids=[where for where, _ in SNIPPETS])
def test_an_example_uses_only_names_it_defines(where, code):
    missing = undefined_names(code)
    assert not missing, f"{where}: the example uses {', '.join(missing)} without defining or importing it"
    for module in covrl_imports(code):
        assert importlib.util.find_spec(module) is not None, f"{where}: no module {module}"


def test_the_check_names_an_undefined_name():
    assert undefined_names("import covrl.trainer\nvenv = trainer.RemoteVecEnv(16)\n") == ["trainer"]
    assert undefined_names("from covrl import trainer\nvenv = trainer.RemoteVecEnv(16)\n") == []
    assert undefined_names("for i in range(3):\n    print([j for j in range(i)])\n") == []
