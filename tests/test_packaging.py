"""The install: one import name, ``covrl``, with the repository's folders as its subpackages.

pyproject.toml maps ``covrl.trainer`` to ``./trainer`` and so on; a wheel built from the
repository holds nothing outside ``covrl/``, and checkpoints written when the modules were
top-level (``trainer.networks``) still load.
"""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

from conftest import REPO_ROOT
from covrl.agents.checkpoints import MOVED_PACKAGES, renamed_objects

PYPROJECT = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())
SETUPTOOLS = PYPROJECT["tool"]["setuptools"]


def test_every_folder_of_the_code_is_a_covrl_subpackage():
    mapped = SETUPTOOLS["package-dir"]
    assert mapped == {"covrl": "covrl", **{f"covrl.{folder}": folder for folder in MOVED_PACKAGES}}
    expected = {"covrl"}
    for folder in MOVED_PACKAGES:
        for init in (REPO_ROOT / folder).rglob("__init__.py"):
            expected.add(".".join(["covrl", *init.parent.relative_to(REPO_ROOT).parts]))
    assert "covrl.protocol.conformance" in expected  # subpackages are found
    missing, extra = expected - set(SETUPTOOLS["packages"]), set(SETUPTOOLS["packages"]) - expected
    assert not missing and not extra, f"pyproject.toml's packages: add {sorted(missing)}, remove {sorted(extra)}"


def test_the_installed_distribution_has_one_top_level_name():
    from importlib.metadata import distribution

    assert distribution("covrl").read_text("top_level.txt").split() == ["covrl"]
    probe = "import importlib.util, sys; print([n for n in sys.argv[1:] if importlib.util.find_spec(n)])"
    # Outside the repository (whose folders are on sys.path only when it is the working directory):
    found = subprocess.run([sys.executable, "-c", probe, *MOVED_PACKAGES], cwd="/", capture_output=True, text=True, timeout=60)
    assert found.returncode == 0, found.stderr
    assert found.stdout.strip() == "[]", f"importable without the covrl prefix: {found.stdout}"


def test_a_wheel_holds_only_covrl(tmp_path: Path):
    source = tmp_path / "source"
    source.mkdir()  # a copy: a build writes build/ into its source
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO_ROOT / name, source / name)
    for folder in ("covrl", *MOVED_PACKAGES):
        shutil.copytree(REPO_ROOT / folder, source / folder, ignore=shutil.ignore_patterns("__pycache__"))
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "-w", str(tmp_path / "dist"), str(source)],
        capture_output=True, text=True, timeout=300,
    )
    assert built.returncode == 0, built.stderr
    (wheel,) = (tmp_path / "dist").glob("covrl-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {name.split("/")[0] for name in names if not name.split("/")[0].endswith(".dist-info")}
    assert tops == {"covrl"}
    assert "covrl/protocol/PROTOCOL.md" in names and "covrl/protocol/conformance/step.py" in names
    assert "covrl/trainer/train.py" in names and "covrl/sim_server/world.py" in names


def pickled(path: Path, entry: str) -> bytes:
    """The pickle of one entry of an SB3 zip's ``data``."""
    return base64.b64decode(json.loads(zipfile.ZipFile(path).read("data"))[entry][":serialized:"])


def test_a_checkpoint_that_names_the_old_top_level_modules_still_loads():
    # models/imitation-planner.zip was saved when FrontierDistance lived in the top-level ``trainer``.
    path = REPO_ROOT / "models" / "imitation-planner.zip"
    old = pickled(path, "policy_kwargs")
    assert b"trainer.networks" in old and b"covrl" not in old
    renamed = renamed_objects(path)
    assert set(renamed) == {"policy_kwargs"}
    assert renamed["policy_kwargs"]["features_extractor_class"].__module__ == "covrl.trainer.networks"
    assert renamed_objects(REPO_ROOT / "models" / "paper-ppo-500k.zip") == {}  # nothing old to rename


def test_a_checkpoint_written_now_names_covrl(tmp_path: Path):
    from covrl.agents.checkpoints import load_policy, save_checkpoint

    model, settings = load_policy(REPO_ROOT / "models" / "imitation-planner.zip", device="cpu")
    path = save_checkpoint(model, tmp_path / "again.zip", settings)
    assert b"covrl.trainer.networks" in pickled(path, "policy_kwargs")
    assert renamed_objects(path) == {}
    again, _ = load_policy(path, device="cpu")
    assert again.policy_kwargs["features_extractor_class"].__module__ == "covrl.trainer.networks"
