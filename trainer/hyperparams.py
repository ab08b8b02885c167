"""The paper's hyperparameters (Tables 1 and 2) and how a user overrides them.

Precedence: the paper's defaults, then a YAML file (``--config FILE``, a flat mapping of
SB3 constructor arguments), then ``--set key=value`` flags. Every key is checked against the
algorithm's constructor, so a typo is an error naming the key, not a silent default.

``learning_rate`` and ``clip_range`` also take ``lin_<value>`` (RL Zoo's notation): a linear
decay from ``<value>`` at the run's first step to 0 at its last (``--steps``), a
:class:`LinearSchedule`. The paper's tables use constants.
"""

from __future__ import annotations

import copy
import difflib
import inspect
import math
from pathlib import Path
from typing import Any

import yaml

from covrl.agents.checkpoints import algorithm_class

# MLP with two hidden layers of 64 for both the actor and the critic (separate networks).
PAPER_POLICY_KWARGS: dict[str, Any] = {"net_arch": {"pi": [64, 64], "vf": [64, 64]}}

PAPER_HYPERPARAMS: dict[str, dict[str, Any]] = {
    # Table 2 of the paper.
    "ppo": {
        "learning_rate": 3e-4,
        "n_steps": 2048,
        "batch_size": 64,
        "n_epochs": 10,
        "gamma": 0.99,
        "gae_lambda": 0.95,
        "clip_range": 0.2,
        "normalize_advantage": False,
        "ent_coef": 0.001,
        "vf_coef": 0.05,  # as printed in the paper (SB3's default is 0.5)
        "max_grad_norm": 0.5,
        "policy_kwargs": PAPER_POLICY_KWARGS,
    },
    # Table 1 of the paper.
    "a2c": {
        "learning_rate": 7e-4,
        "n_steps": 5,
        "gamma": 0.99,
        "gae_lambda": 1.0,
        "ent_coef": 0.001,
        "vf_coef": 0.5,
        "max_grad_norm": 0.5,
        "policy_kwargs": PAPER_POLICY_KWARGS,
    },
}
# Beyond the paper: PPO that never picks a move its rays show to be blocked (sb3-contrib's
# MaskablePPO, masks from the simulator's ``action_mask``), with Table 2 as its defaults.
PAPER_HYPERPARAMS["maskable_ppo"] = copy.deepcopy(PAPER_HYPERPARAMS["ppo"])

# Constructor arguments the trainer sets itself; they are not hyperparameters.
_RESERVED = {"self", "policy", "env", "tensorboard_log", "verbose", "seed", "device", "_init_setup_model"}


class HyperparamError(ValueError):
    """A hyperparameter override names an unknown key or has a value of the wrong type."""


# Hyperparameters that SB3 takes as a schedule (a function of the progress remaining) too.
_SCHEDULES = ("learning_rate", "clip_range")
_LINEAR_PREFIX = "lin_"


class LinearSchedule:
    """A value falling linearly from ``initial`` to 0 over a run, as SB3 calls schedules.

    SB3 calls it with the progress remaining, ``1 - steps done / total steps``: 1 at the run's
    first step, 0 at ``--steps``; a resumed run continues the decay where its checkpoint stopped.

    :param initial: the value at the start.
    :raises ValueError: when ``initial`` is not a positive finite number.
    """

    def __init__(self, initial: float) -> None:
        if not 0 < float(initial) < math.inf:
            raise ValueError(f"a linear schedule starts at a positive value, got {initial!r}")
        self.initial = float(initial)

    def __call__(self, progress_remaining: float) -> float:
        """:return: ``initial * progress_remaining``."""
        return self.initial * progress_remaining

    def __repr__(self) -> str:
        return f"LinearSchedule({self.initial!r})"


def linear_schedule_value(key: str, value: str) -> float:
    """The initial value of a ``lin_<value>`` setting.

    :raises HyperparamError: when ``<value>`` is not a positive finite number.
    """
    text = value[len(_LINEAR_PREFIX):]
    try:
        initial = float(text)
    except ValueError:
        initial = float("nan")
    if not 0 < initial < math.inf:
        raise HyperparamError(
            f"hyperparameter {key!r}: {value!r} is not a linear schedule; write lin_<positive number>, e.g. lin_3e-4"
        )
    return initial


def default_hyperparams(algo: str) -> dict[str, Any]:
    """
    :param algo: ``"ppo"`` or ``"a2c"``.
    :return: a fresh copy of the paper's hyperparameters for ``algo``.
    """
    algorithm_class(algo)  # validates the name
    return copy.deepcopy(PAPER_HYPERPARAMS[algo])


def allowed_keys(algo: str) -> list[str]:
    """
    :param algo: ``"ppo"`` or ``"a2c"``.
    :return: the constructor arguments of the SB3 class that a user may override.
    """
    parameters = inspect.signature(algorithm_class(algo).__init__).parameters
    return sorted(name for name in parameters if name not in _RESERVED)


def parse_value(text: str) -> Any:
    """
    Parse the value of a ``--set key=value`` flag.

    Numbers are tried first (so ``3e-4`` is a float, which plain YAML 1.1 would keep as a
    string), then YAML (``true``, ``null``, ``[64, 64]``, ``{net_arch: [32, 32]}``).

    :param text: the text after ``=``.
    :return: the parsed value.
    """
    for number in (int, float):
        try:
            return number(text)
        except ValueError:
            pass
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def parse_overrides(pairs: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """
    :param pairs: ``key=value`` strings, as given to ``--set``.
    :return: the overrides as a dict.
    :raises HyperparamError: when an item has no ``=`` or an empty key.
    """
    overrides: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.strip():
            raise HyperparamError(f"--set expects key=value, got {pair!r}")
        overrides[key.strip()] = parse_value(value.strip())
    return overrides


def load_config(path: str | Path) -> dict[str, Any]:
    """
    Read a YAML file of hyperparameters, a flat mapping such as ``{n_steps: 256, ent_coef: 0.01}``.

    :param path: the YAML file.
    :return: its mapping (empty for an empty file).
    :raises HyperparamError: when the file is missing, is not YAML, or is not a mapping.
    """
    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise HyperparamError(f"cannot read config file {path}: {exc.strerror}") from exc
    except yaml.YAMLError as exc:
        raise HyperparamError(f"config file {path} is not valid YAML: {exc}") from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise HyperparamError(f"config file {path} must hold a mapping of hyperparameters, not {type(data).__name__}")
    return data


def validate_hyperparams(algo: str, params: dict[str, Any]) -> dict[str, Any]:
    """
    Check every key against the algorithm's constructor and coerce numbers to the type of the
    paper's default (``n_steps=64.0`` becomes ``64``; ``learning_rate=1`` becomes ``1.0``).

    :param algo: ``"ppo"`` or ``"a2c"``.
    :param params: the hyperparameters to check.
    :return: the checked hyperparameters.
    :raises HyperparamError: naming the first unknown key or badly typed value.
    """
    known = allowed_keys(algo)
    defaults = PAPER_HYPERPARAMS[algo]
    checked: dict[str, Any] = {}
    for key, value in params.items():
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f"; known keys: {', '.join(known)}"
            raise HyperparamError(f"unknown hyperparameter {key!r} for {algo}{hint}")
        checked[key] = _coerce(algo, key, value, defaults.get(key))
    return checked


def resolve_hyperparams(
    algo: str,
    config_file: str | Path | None = None,
    overrides: list[str] | tuple[str, ...] = (),
) -> dict[str, Any]:
    """
    Build the hyperparameters of a run: paper defaults, then ``config_file``, then ``overrides``.

    :param algo: ``"ppo"`` or ``"a2c"``.
    :param config_file: optional YAML file (``--config``).
    :param overrides: ``key=value`` strings (``--set``).
    :return: keyword arguments for the SB3 constructor.
    :raises HyperparamError: for unknown keys, bad values or an unreadable file.
    """
    params = default_hyperparams(algo)
    if config_file is not None:
        params.update(validate_hyperparams(algo, load_config(config_file)))
    for key, value in parse_overrides(overrides).items():
        head, dot, path = key.partition(".")
        if dot:  # policy_kwargs.net_arch=[512,512]: one entry of a mapping, the others kept
            value = _with_entry(params.get(head), path, value, key)
        params.update(validate_hyperparams(algo, {head: value}))
    return params


def _with_entry(mapping: Any, path: str, value: Any, key: str) -> dict[str, Any]:
    """A copy of ``mapping`` with ``value`` at the dotted ``path`` (``a.b`` sets ``mapping["a"]["b"]``)."""
    if mapping is None:
        mapping = {}
    if not isinstance(mapping, dict):
        raise HyperparamError(f"--set {key}=...: {key.partition('.')[0]!r} is not a mapping, so it has no entry {path!r}")
    first, dot, rest = path.partition(".")
    if not first:
        raise HyperparamError(f"--set {key}=...: empty name in the dotted key")
    return {**mapping, first: _with_entry(mapping.get(first), rest, value, key) if dot else value}


def model_kwargs(hyperparams: dict[str, Any]) -> dict[str, Any]:
    """
    The SB3 constructor's keyword arguments for ``hyperparams``: a copy, with a feature
    extractor given by name (``policy_kwargs: {features_extractor_class: frontier_distance}``,
    see :data:`covrl.trainer.networks.FEATURES_EXTRACTORS`) replaced by its class, a ``lin_<value>``
    learning rate or clip range replaced by its :class:`LinearSchedule`, and SB3's default
    Adam optimizer asked for its fused kernel (``optimizer_kwargs: {fused: false}`` turns it off;
    the updates are the same within float rounding).

    :raises HyperparamError: for a name that is not one of them.
    """
    from covrl.trainer.networks import FEATURES_EXTRACTORS

    kwargs = copy.deepcopy(hyperparams)  # SB3 writes into policy_kwargs; the settings stay JSON
    policy_kwargs = kwargs.setdefault("policy_kwargs", {}) or {}
    if "optimizer_class" not in policy_kwargs:
        # SB3's default optimizer is Adam (A2C replaces it by RMSprop with kwargs of its own):
        # the fused kernel does the same update in one pass instead of ~10 small ops per tensor,
        # 1.7x faster PPO training with the paper's tiny networks (tests/test_fused_adam.py).
        policy_kwargs["optimizer_kwargs"] = {"fused": True, **(policy_kwargs.get("optimizer_kwargs") or {})}
    kwargs["policy_kwargs"] = policy_kwargs
    for key in _SCHEDULES:
        if isinstance(kwargs.get(key), str):  # lin_<value>, checked by validate_hyperparams
            kwargs[key] = LinearSchedule(linear_schedule_value(key, kwargs[key]))
    name = policy_kwargs.get("features_extractor_class")
    if isinstance(name, str):
        if name not in FEATURES_EXTRACTORS:
            raise HyperparamError(
                f"unknown features_extractor_class {name!r}: choose one of {', '.join(FEATURES_EXTRACTORS)}"
            )
        policy_kwargs["features_extractor_class"] = FEATURES_EXTRACTORS[name]
    return kwargs


def _coerce(algo: str, key: str, value: Any, default: Any) -> Any:
    if key in _SCHEDULES and isinstance(value, str) and value.startswith(_LINEAR_PREFIX):
        linear_schedule_value(key, value)
        return value  # kept as text: the settings stay JSON; model_kwargs builds the schedule
    if default is None:
        return value  # not one of the paper's keys: SB3 checks it
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
    elif isinstance(default, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
    elif isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif isinstance(default, dict):
        if isinstance(value, dict):
            return value
    else:
        return value
    raise HyperparamError(f"hyperparameter {key!r} for {algo} must be {_KIND_NAMES.get(type(default), type(default).__name__)}, got {value!r}")


# How the expected type of a hyperparameter is named in an error.
_KIND_NAMES = {bool: "true or false", int: "an integer", float: "a number", dict: "a mapping", list: "a list", str: "a string"}
