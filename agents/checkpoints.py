"""Save and load models together with the settings they were trained with.

A checkpoint is an ordinary SB3 zip with one more entry, ``covrl_settings.json``: the
algorithm, the environment settings (``RemoteCoverageEnv`` / ``RemoteVecEnv`` keyword
arguments), the hyperparameters and the step counts. SB3 ignores that entry when loading, and
:func:`load_policy` reads it, so a checkpoint rebuilds its environment with no extra flags::

    model, settings = load_policy("runs/ppo-0obs-20250101-120000/model.zip")
    env = RemoteCoverageEnv(connect="tcp/127.0.0.1:7447", **settings["env"])

Writes are atomic: the zip is written to a temporary file beside the target, then renamed
over it with ``os.replace``, so a crash never leaves a half-written checkpoint.

Checkpoints written before covrl's modules moved under the ``covrl`` name (a model whose
``policy_kwargs`` name ``trainer.networks.FrontierDistance``) still load: :func:`renamed_objects`
reads such entries with the new module names.
"""

from __future__ import annotations

import base64
import io
import json
import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm

from covrl.rules.files import write_atomic

SETTINGS_ENTRY = "covrl_settings.json"
#: the modules that older checkpoints name without the ``covrl.`` prefix.
MOVED_PACKAGES = ("rules", "protocol", "sim_server", "agents", "evaluation", "trainer", "benchmarks")


def algorithm_class(algo: str) -> type:
    """
    :param algo: ``"ppo"``, ``"a2c"`` or ``"maskable_ppo"``.
    :return: the Stable-Baselines3 (or sb3-contrib) class of that algorithm.
    :raises ValueError: for any other name.
    """
    from sb3_contrib import MaskablePPO
    from stable_baselines3 import A2C, PPO

    classes = {"ppo": PPO, "a2c": A2C, "maskable_ppo": MaskablePPO}
    if algo not in classes:
        raise ValueError(f"unknown algorithm {algo!r}: choose one of {', '.join(classes)}")
    return classes[algo]


def save_checkpoint(model: BaseAlgorithm, path: str | Path, settings: dict[str, Any]) -> Path:
    """
    Save ``model`` and its training ``settings`` into one zip, atomically.

    :param model: the SB3 model.
    :param path: the target ``.zip`` path; parent directories are created.
    :param settings: JSON-serialisable settings; ``num_timesteps`` is added from the model, and
        ``training``: the mean reward and length of its last episodes (SB3's ``ep_info_buffer``,
        the paper's training indicators ``rollout/ep_rew_mean`` and ``rollout/ep_len_mean``).
    :return: the path written.
    """
    buffer = io.BytesIO()
    model.save(buffer)
    stored = dict(settings, num_timesteps=int(model.num_timesteps))
    episodes = list(getattr(model, "ep_info_buffer", None) or [])
    if episodes:
        stored["training"] = {
            "episodes": len(episodes),
            "ep_rew_mean": float(np.mean([e["r"] for e in episodes])),
            "ep_len_mean": float(np.mean([e["l"] for e in episodes])),
        }
    with zipfile.ZipFile(buffer, mode="a") as archive:
        archive.writestr(SETTINGS_ENTRY, json.dumps(stored, indent=2, sort_keys=True))
    return write_atomic(path, buffer.getvalue())


def read_settings(path: str | Path) -> dict[str, Any]:
    """
    Read the settings stored in a checkpoint without loading the model.

    :param path: a zip written by :func:`save_checkpoint`.
    :return: the settings dict (``algo``, ``env``, ``hyperparams``, ``num_timesteps``, ...).
    :raises ValueError: when the file is not a covrl checkpoint.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            return json.loads(archive.read(SETTINGS_ENTRY))
    except (OSError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path} is not a readable checkpoint zip: {exc}") from exc
    except KeyError as exc:
        raise ValueError(f"{path} is an SB3 zip without covrl settings (no {SETTINGS_ENTRY} inside)") from exc


def load_policy(path: str | Path, env: Any = None, device: str = "auto") -> tuple[BaseAlgorithm, dict[str, Any]]:
    """
    Load a checkpoint written by :func:`save_checkpoint`.

    :param path: the checkpoint zip.
    :param env: optional environment to attach (needed only to continue training).
    :param device: torch device for the policy.
    :return: ``(model, settings)``; ``settings["env"]`` are the keyword arguments that rebuild
        the environment the model was trained on, ``settings["algo"]`` the algorithm name.
    """
    settings = read_settings(path)
    model = algorithm_class(settings["algo"]).load(path, env=env, device=device, custom_objects=renamed_objects(path))
    return model, settings


class _RenamingUnpickler(pickle.Unpickler):
    """Reads ``trainer.networks.X`` as ``covrl.trainer.networks.X``; ``renamed`` says whether it had to."""

    renamed = False

    def find_class(self, module: str, name: str) -> Any:
        if module.partition(".")[0] in MOVED_PACKAGES:
            module, self.renamed = f"covrl.{module}", True
        return super().find_class(module, name)


def renamed_objects(path: str | Path) -> dict[str, Any]:
    """
    The entries of an SB3 zip that name covrl's modules by their old top-level names, read anew.

    Pass the result as ``custom_objects`` to SB3's ``load`` (SB3 would otherwise skip them with a
    warning, and a ``policy_kwargs`` without its features extractor no longer fits the weights).

    :param path: an SB3 zip.
    :return: ``{entry: object}``, empty for a checkpoint that names covrl's modules as ``covrl.*``.
    """
    with zipfile.ZipFile(path) as archive:
        data = json.loads(archive.read("data"))
    renamed = {}
    for key, value in data.items():
        if not (isinstance(value, dict) and ":serialized:" in value):
            continue
        unpickler = _RenamingUnpickler(io.BytesIO(base64.b64decode(value[":serialized:"])))
        try:
            loaded = unpickler.load()
        except Exception:  # noqa: BLE001 - SB3's own load reports the entries it cannot read
            continue
        if unpickler.renamed:
            renamed[key] = loaded
    return renamed


def run_dir_of(checkpoint: str | Path) -> Path:
    """
    :param checkpoint: ``<run>/checkpoints/<name>.zip`` or ``<run>/model.zip``.
    :return: the run directory the checkpoint belongs to.
    """
    parent = Path(checkpoint).parent
    return parent.parent if parent.name == "checkpoints" else parent
