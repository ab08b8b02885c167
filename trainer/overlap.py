"""Overlapped rollouts: the simulator steps one group of environments while the policy acts for another.

SB3's ``collect_rollouts`` is a synchronous loop: the trainer runs the policy on every
environment, sends one step request, waits, and does its bookkeeping (callbacks, the rollout
buffer). Half of the time one process waits for the other. :class:`OverlappedRollouts`
replaces that loop, on a :class:`~covrl.trainer.grouped_vec_env.GroupedVecEnv`, by a pipeline
(Sample Factory's double-buffered sampling): at step ``t``, for each group in turn, wait for the
group's step ``t - 1``, compute its actions and send its step ``t``; then, with every group's
step ``t`` in flight, do the bookkeeping of step ``t - 1``. With one group (one environment)
only the bookkeeping overlaps with the step; with two or more, the policy's work on one group
overlaps with the simulator's work on the others. A rollout still ends on a complete step, and
the next rollout starts from the updated policy.

**The same rollout buffer.** Given the same seeds, the overlapped collector fills the rollout
buffer with the same observations, actions, rewards, episode starts, values, log-probabilities
(and action masks) as SB3's synchronous one, bit for bit, and leaves the random generators in
the same state (``tests/test_overlap.py`` checks it against SB3's own loop). Two things make
that exact rather than approximate:

- *The random draws.* SB3 samples a categorical action with ``torch.multinomial(probs, 1)``,
  which for one sample draws ``q = empty_like(probs).exponential_(1)`` for the whole batch and
  takes ``argmax(probs / q)`` per row. The collector draws that same ``q`` for the whole batch
  once per step, where SB3's sample would draw it (before any group of the step acts, from the
  global torch generator), and each group takes the argmax over its own rows.
- *The arithmetic.* Torch's kernels may round differently for different batch sizes (a 1-row
  matrix product, a reduction over 8 rows or 16), so a group's policy pass runs on a
  full-size batch: its rows hold the group's new observations, the other rows the latest ones
  known (their results are discarded). Each row then goes through the very computation SB3's
  full-batch pass does. This costs one full-batch pass per group per step, which on covrl's
  small networks costs about what a smaller batch does (the time is in per-operation overhead).

Only discrete action spaces are overlapped (SB3's ``MultiInputPolicy`` and gSDE are not);
other set-ups, and environments that are not a ``GroupedVecEnv``, use SB3's loop unchanged.

Differences that are not in the buffer: a callback's ``on_step`` for step ``t`` runs after
step ``t + 1`` was sent, so a callback that stops training mid-rollout leaves the environments
one step further than SB3 would (training stops anyway), and the ``locals`` it sees hold the
step's quantities (``infos``, ``dones``, ``rewards``, ``new_obs``, ``actions``, ``values``,
``log_probs``) but not SB3's loop variables.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from sb3_contrib import MaskablePPO
from sb3_contrib.common.maskable.utils import get_action_masks
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv

from covrl.trainer.grouped_vec_env import GroupedVecEnv


def policy_step(policy: Any, obs: torch.Tensor, noise: torch.Tensor, action_masks: np.ndarray | None = None):
    """
    The policy's ``forward`` (actions, values, log-probabilities), with the sampling noise given.

    The same computation as SB3's ``ActorCriticPolicy.forward`` (and sb3-contrib's masked one),
    except that the categorical sample is ``argmax(probs / noise)``, what ``torch.multinomial``
    computes for one sample with its own ``noise = empty_like(probs).exponential_(1)``.

    :param policy: an SB3 actor-critic policy with a categorical action distribution.
    :param obs: the observations, as a tensor (a batch).
    :param noise: ``Exp(1)`` draws, one per action per row, the shape of the action probabilities.
    :param action_masks: for a masked policy, the allowed actions, ``(batch, n_actions)``.
    :return: ``(actions, values, log_probs)`` as SB3's forward returns them.
    """
    features = policy.extract_features(obs)
    if policy.share_features_extractor:
        latent_pi, latent_vf = policy.mlp_extractor(features)
    else:
        pi_features, vf_features = features
        latent_pi = policy.mlp_extractor.forward_actor(pi_features)
        latent_vf = policy.mlp_extractor.forward_critic(vf_features)
    values = policy.value_net(latent_vf)
    distribution = policy._get_action_dist_from_latent(latent_pi)
    if action_masks is not None:
        distribution.apply_masking(action_masks)
    actions = torch.argmax(distribution.distribution.probs / noise, dim=-1)
    return actions, values, distribution.log_prob(actions)


def can_overlap(model: BaseAlgorithm, env: VecEnv) -> bool:
    """
    Whether :class:`OverlappedRollouts` pipelines ``model``'s rollouts on ``env``.

    :return: True for a :class:`~covrl.trainer.grouped_vec_env.GroupedVecEnv` (not wrapped further),
        a discrete action space, a categorical policy over a single observation array, no gSDE.
    """
    return (
        isinstance(env, GroupedVecEnv)
        and isinstance(model.action_space, spaces.Discrete)
        and not isinstance(model.observation_space, spaces.Dict)
        and not getattr(model, "use_sde", False)
        and (
            isinstance(model.policy.action_dist, CategoricalDistribution)
            or type(model.policy.action_dist).__name__ == "MaskableCategoricalDistribution"
        )
    )


class _Step:
    """One step of every environment, filled in as the groups act and then reply."""

    def __init__(self, obs: np.ndarray, episode_starts: np.ndarray, n_envs: int, masks: np.ndarray | None) -> None:
        self.obs = obs  # the observations the actions were chosen on
        self.episode_starts = episode_starts
        self.action_masks = masks
        self.actions = np.empty(n_envs, dtype=np.int64)
        self.values = torch.empty((n_envs, 1))
        self.log_probs = torch.empty(n_envs)
        self.new_obs = np.empty_like(obs)
        self.rewards: np.ndarray | None = None  # allocated with the first reply's dtypes
        self.dones: np.ndarray | None = None
        self.infos: list[dict[str, Any]] = [{} for _ in range(n_envs)]

    def receive(self, part: slice, result: tuple) -> None:
        """Store a group's step reply (observations, rewards, dones, infos) in its rows."""
        obs, rewards, dones, infos = result
        if self.rewards is None or self.dones is None:
            self.rewards = np.empty(len(self.infos), dtype=np.asarray(rewards).dtype)
            self.dones = np.empty(len(self.infos), dtype=np.asarray(dones).dtype)
        self.new_obs[part] = obs
        self.rewards[part] = rewards
        self.dones[part] = dones
        self.infos[part] = infos


class OverlappedRollouts:
    """
    Mixin for SB3 on-policy algorithms (before the algorithm in the bases): rollouts are
    collected by the overlapped pipeline of this module when :func:`can_overlap` says so and
    ``overlap`` is true, by the algorithm's own loop otherwise.

    :ivar overlap: set to False to use SB3's synchronous loop (default True).
    """

    overlap: bool = True

    def collect_rollouts(self, env: VecEnv, callback: BaseCallback, rollout_buffer: RolloutBuffer,
                         n_rollout_steps: int, *args: Any, **kwargs: Any) -> bool:  # fmt: skip
        """
        Fill ``rollout_buffer`` with ``n_rollout_steps`` steps of every environment (SB3's contract).

        :return: False when a callback stopped training, else True.
        """
        if not (self.overlap and can_overlap(self, env)):
            return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps, *args, **kwargs)
        use_masking = isinstance(self, MaskablePPO) and (args[0] if args else kwargs.get("use_masking", True))
        return collect_overlapped(self, env, callback, rollout_buffer, n_rollout_steps, use_masking)


def collect_overlapped(
    model: Any,
    env: GroupedVecEnv,
    callback: BaseCallback,
    rollout_buffer: RolloutBuffer,
    n_rollout_steps: int,
    use_masking: bool = False,
) -> bool:
    """
    SB3's ``collect_rollouts``, pipelined over ``env``'s groups (see the module docstring).

    :param model: a PPO, A2C or MaskablePPO model whose environment is ``env``.
    :param use_masking: read action masks from the groups (MaskablePPO) and store them.
    :return: False when a callback stopped training, else True.
    """
    assert model._last_obs is not None, "No previous observation was provided"
    model.policy.set_training_mode(False)
    rollout_buffer.reset()
    callback.on_rollout_start()
    n_envs = env.num_envs
    n_actions = int(model.action_space.n)
    latest = np.array(model._last_obs)  # newest observation of every environment
    masks = get_action_masks(env) if use_masking else None
    previous: _Step | None = None
    episode_starts = model._last_episode_starts
    for _ in range(n_rollout_steps):
        current = _Step(latest.copy(), episode_starts, n_envs, None if masks is None else masks.copy())
        with torch.no_grad():
            noise = torch.empty((n_envs, n_actions)).exponential_(1)  # what multinomial would draw now
        for g, part in enumerate(env.slices):
            if previous is not None:
                previous.receive(part, env.step_group_wait(g))
                latest[part] = previous.new_obs[part]
                current.obs[part] = latest[part]
                if masks is not None:
                    masks[part] = get_action_masks(env.groups[g])
                    current.action_masks[part] = masks[part]
            with torch.no_grad():
                batch = obs_as_tensor(latest, model.device)
                actions, values, log_probs = policy_step(model.policy, batch, noise, masks)
            current.actions[part] = actions[part].cpu().numpy()
            current.values[part] = values[part]
            current.log_probs[part] = log_probs[part]
            env.step_group_async(g, current.actions[part])
        if previous is not None:
            current.episode_starts = previous.dones.copy()
            if not _record(model, env, callback, rollout_buffer, previous):
                env.wait_all()
                return False
        previous, episode_starts = current, None
    assert previous is not None, "n_rollout_steps must be positive"
    for g, part in enumerate(env.slices):
        previous.receive(part, env.step_group_wait(g))
    if not _record(model, env, callback, rollout_buffer, previous):
        return False
    with torch.no_grad():
        values = model.policy.predict_values(obs_as_tensor(previous.new_obs, model.device))
    rollout_buffer.compute_returns_and_advantage(last_values=values, dones=previous.dones)
    callback.update_locals({"values": values, "dones": previous.dones, "self": model, "env": env})
    callback.on_rollout_end()
    return True


def _record(model: Any, env: GroupedVecEnv, callback: BaseCallback, rollout_buffer: RolloutBuffer, step: _Step) -> bool:
    """SB3's work after ``env.step``: counters, callbacks, episode infos, timeout bootstrap, buffer."""
    model.num_timesteps += env.num_envs
    callback.update_locals({
        "self": model, "env": env, "callback": callback, "rollout_buffer": rollout_buffer,
        "new_obs": step.new_obs, "rewards": step.rewards, "dones": step.dones, "infos": step.infos,
        "actions": step.actions, "values": step.values, "log_probs": step.log_probs,
    })  # fmt: skip
    if not callback.on_step():
        return False
    model._update_info_buffer(step.infos, step.dones)
    rewards = step.rewards
    for idx, done in enumerate(step.dones):  # bootstrap on timeouts (SB3 issue 633)
        info = step.infos[idx]
        if done and info.get("terminal_observation") is not None and info.get("TimeLimit.truncated", False):
            terminal_obs = model.policy.obs_to_tensor(info["terminal_observation"])[0]
            with torch.no_grad():
                terminal_value = model.policy.predict_values(terminal_obs)[0]
            rewards[idx] += model.gamma * terminal_value
    extra = {} if step.action_masks is None else {"action_masks": step.action_masks}
    rollout_buffer.add(
        step.obs, step.actions.reshape(-1, 1), rewards, step.episode_starts, step.values, step.log_probs, **extra
    )
    model._last_obs = step.new_obs
    model._last_episode_starts = step.dones
    return True


class OverlappedPPO(OverlappedRollouts, PPO):
    """SB3's PPO with overlapped rollouts on a :class:`~covrl.trainer.grouped_vec_env.GroupedVecEnv`."""


class OverlappedA2C(OverlappedRollouts, A2C):
    """SB3's A2C with overlapped rollouts on a :class:`~covrl.trainer.grouped_vec_env.GroupedVecEnv`."""


class OverlappedMaskablePPO(OverlappedRollouts, MaskablePPO):
    """sb3-contrib's MaskablePPO with overlapped rollouts (masks read per group)."""


_OVERLAPPED = {PPO: OverlappedPPO, A2C: OverlappedA2C, MaskablePPO: OverlappedMaskablePPO}


def overlapped_class(cls: type) -> type:
    """
    The overlapped variant of an algorithm class (its models save and load as the plain class's).

    :param cls: ``PPO``, ``A2C`` or ``MaskablePPO``.
    :raises ValueError: for another class, naming the ones that have a variant.
    """
    if cls in _OVERLAPPED.values():
        return cls
    try:
        return _OVERLAPPED[cls]
    except KeyError:
        names = ", ".join(c.__name__ for c in _OVERLAPPED)
        raise ValueError(f"no overlapped rollouts for {cls.__name__}: only {names} have them") from None


def overlap_groups(n_envs: int, n_simulators: int = 1) -> int:
    """
    How many groups ``covrl train`` splits its environments into for overlapped rollouts.

    Two when every group can have an environment on every simulator (the policy then acts for
    one group while the simulators step the other); otherwise one, where only the bookkeeping
    of a step overlaps with the next step.

    :param n_envs: environments of the run.
    :param n_simulators: simulators the environments are spread over (each group spans all of them).
    :raises ValueError: when there are fewer environments than simulators.
    """
    if n_simulators < 1 or n_envs < n_simulators:
        raise ValueError(f"{n_envs} environment(s) cannot be spread over {n_simulators} simulator(s)")
    return 2 if n_envs >= 2 * n_simulators else 1
