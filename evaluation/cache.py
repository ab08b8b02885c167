"""A cache of finished evaluations, so that ``covrl results`` evaluates only what changed.

An evaluation is deterministic: the same agent on the same scenario file, with the same code and
the same number of environments stepped together, plays the same episodes (sampled moves come
from a fixed seed, drawn per batch of environments). Each cached evaluation is one gzipped JSON
file named by a key that hashes everything the episodes depend on:

- the agent: a classical agent's name and seed, or a model's file bytes and whether it takes its
  most likely action, and the row label;
- the scenario file's bytes, the episode cap and the number of environments asked for;
- the code that plays the episodes (:func:`code_modules`: the rules, the simulator and the
  protocol whole, the evaluation loop, the agents it builds and the networks of the checkpoints,
  with every covrl module these import, directly or not; every byte of their Python files) and the
  versions of the libraries that compute them (:data:`LIBRARIES`).

So a change to any of these files makes every key new, and the next run evaluates everything again:
the rule is conservative, never stale. Code that only training imports (the teacher's worker pool,
the trainer's loops) is not in the key, so changing it costs no re-evaluation. Reports (tables,
figures) are built from the episodes; their modules are in the key only where the evaluation loop
imports them. A file that cannot be read back is reported and evaluated again, never trusted.
"""

from __future__ import annotations

import ast
import gzip
import hashlib
import importlib.metadata
import importlib.util
import json
import sys
import zlib
from pathlib import Path
from typing import Any

from covrl.evaluation.episodes import Episode
from covrl.evaluation.runner import Evaluation
from covrl.rules.files import write_atomic

#: Where the covrl code that decides an evaluation's episodes starts: packages (every module in them)
#: or single modules. :func:`code_modules` adds every covrl module they import, directly or not: the
#: simulator runs in its own process, so its package is listed whole; checkpoints name their
#: network classes, so :mod:`covrl.trainer.networks` is listed too.
CODE = (
    "covrl.rules",
    "covrl.sim_server",
    "covrl.protocol",
    "covrl.agents.batch",
    "covrl.agents.checkpoints",
    "covrl.trainer.networks",
    "covrl.evaluation.runner",
    "covrl.evaluation.episodes",
    "covrl.evaluation.evaluate_cmd",
)

#: The libraries whose versions are in the key (physics, arrays, networks, the wire format).
LIBRARIES = ("numpy", "pymunk", "msgpack", "torch", "stable-baselines3", "sb3-contrib", "gymnasium")

#: Bump when the layout of a cache file changes.
FORMAT = 1


def file_digest(path: str | Path) -> str:
    """The SHA-256 of a file's bytes, in hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _module_file(name: str) -> tuple[Path, bool]:
    """The Python file of covrl module ``name`` (a package's ``__init__.py``) and whether it is a package."""
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        raise ValueError(f"cannot find covrl module {name!r} to fingerprint the evaluation code")
    return Path(spec.origin), bool(spec.submodule_search_locations)


def _imported_modules(name: str, path: Path, is_package: bool) -> set[str]:
    """The covrl modules that module ``name`` (file ``path``) imports anywhere in its code."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_bytes(), filename=str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                package = name.split(".") if is_package else name.split(".")[:-1]
                base = ".".join(package[: len(package) - node.level + 1])
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module or ""
            found.add(module)
            # ``from covrl.agents import memory`` imports a module too
            found.update(f"{module}.{alias.name}" for alias in node.names if _is_submodule(module, alias.name))
    return {module for module in found if module == "covrl" or module.startswith("covrl.")}


def _is_submodule(package: str, name: str) -> bool:
    """Whether ``package.name`` is a covrl module (not a name defined in ``package``)."""
    if not package.startswith("covrl"):
        return False
    path, is_package = _module_file(package)
    return is_package and (
        (path.parent / f"{name}.py").is_file() or (path.parent / name / "__init__.py").is_file()
    )


def code_modules() -> dict[str, Path]:
    """The covrl modules that decide an evaluation's episodes, by name, with their files.

    Every module of :data:`CODE`'s packages, :data:`CODE`'s single modules, and every covrl module
    any of them imports, directly or not (found by reading their ``import`` statements, those inside
    functions too; importing ``a.b.c`` runs ``a`` and ``a.b`` too, so they are in).
    """
    todo: list[str] = []
    for name in CODE:
        path, is_package = _module_file(name)
        todo.append(name)
        if is_package:
            todo += [".".join((name, *f.relative_to(path.parent).with_suffix("").parts))
                     for f in sorted(path.parent.rglob("*.py")) if f.name != "__init__.py"]  # fmt: skip
            todo += [".".join((name, *f.parent.relative_to(path.parent).parts))
                     for f in sorted(path.parent.rglob("*/__init__.py"))]  # fmt: skip
    modules: dict[str, Path] = {}
    while todo:
        name = todo.pop()
        if name in modules:
            continue
        path, is_package = _module_file(name)
        modules[name] = path
        parts = name.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]
        todo += sorted(_imported_modules(name, path, is_package))
    return dict(sorted(modules.items()))


def code_fingerprint() -> str:
    """A hash of the files of :func:`code_modules` and the versions of :data:`LIBRARIES` (missing ones as ``-``)."""
    digest = hashlib.sha256(f"format {FORMAT}\n".encode())
    for name, path in code_modules().items():
        digest.update(f"{name}\n".encode())
        digest.update(path.read_bytes())
    for library in LIBRARIES:
        try:
            version = importlib.metadata.version(library)
        except importlib.metadata.PackageNotFoundError:
            version = "-"
        digest.update(f"{library}=={version}\n".encode())
    return digest.hexdigest()


class EvaluationCache:
    """Finished evaluations on disk, one gzipped JSON file per key (``<key>.json.gz``).

    :param folder: where the files live (created on the first :meth:`put`).
    :param fingerprint: the code fingerprint in every key (default: :func:`code_fingerprint` now).
    """

    def __init__(self, folder: str | Path, fingerprint: str | None = None) -> None:
        self.folder = Path(folder)
        self.fingerprint = code_fingerprint() if fingerprint is None else fingerprint
        self.hits = 0
        self.misses = 0

    def key(self, agent: dict[str, Any], scenarios_file: str | Path, num_envs: int, max_steps: int | None = None) -> str:
        """The key of one agent's evaluation on one scenario file.

        :param agent: what identifies the agent, e.g. ``{"label": ..., "model": file_digest(zip),
            "deterministic": False, "seed": 0}`` or ``{"label": "rollout", "agent": "rollout", "seed": 0}``
        :param scenarios_file: the scenario file (its bytes are hashed)
        :param num_envs: the environments asked for (sampled moves depend on the batch)
        :param max_steps: the episode cap (None: the grid's default)
        """
        parts = {"code": self.fingerprint, "agent": agent, "scenarios": file_digest(scenarios_file),
                 "num_envs": num_envs, "max_steps": max_steps}  # fmt: skip
        return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:32]

    def get(self, key: str) -> Evaluation | None:
        """The evaluation stored under ``key``, or None (not there, or unreadable: reported on stderr)."""
        path = self.folder / f"{key}.json.gz"
        if not path.is_file():
            self.misses += 1
            return None
        try:
            data = json.loads(gzip.decompress(path.read_bytes()))
            if data.get("format") != FORMAT or data.get("key") != key:
                raise ValueError("written for another key or format")
            evaluation = Evaluation(str(data["agent"]), dict(data["settings"]), [Episode.from_json(e) for e in data["episodes"]])
        except (OSError, EOFError, zlib.error, ValueError, KeyError, TypeError) as exc:
            print(f"covrl results: ignoring the unreadable cache file {path} ({exc}); evaluating again", file=sys.stderr)
            self.misses += 1
            return None
        self.hits += 1
        return evaluation

    def put(self, key: str, evaluation: Evaluation) -> Path:
        """Store ``evaluation`` under ``key`` (atomically: a file is whole or absent)."""
        data = {
            "format": FORMAT,
            "key": key,
            "agent": evaluation.agent,
            "settings": evaluation.settings,
            "episodes": [episode.to_json() for episode in evaluation.episodes],
        }
        payload = gzip.compress(json.dumps(data, separators=(",", ":")).encode(), mtime=0)
        return write_atomic(self.folder / f"{key}.json.gz", payload)
