"""Several VecEnvs seen as one, each of which can also be stepped on its own, asynchronously.

:class:`GroupedVecEnv` is an SB3 ``VecEnv`` whose environments are the concatenation of its
groups' (group 0's first). Stepped as a whole it steps every group at once, like a
:class:`~covrl.trainer.vec_env.RemoteVecEnv` over several sessions. It also lets a caller step one
group while it works on another: :meth:`GroupedVecEnv.step_group_async` sends a group's
actions and returns at once (a group that sends its requests in ``step_async``, an
:class:`~covrl.trainer.eager_vec_env.EagerRemoteVecEnv`, is simply told its actions; any other runs
its ``step_wait`` on a thread of its own, where a remote group blocks on its Zenoh reply with
the GIL released), and
:meth:`GroupedVecEnv.step_group_wait` collects the result. That is what the overlapped rollout
collector of :mod:`covrl.trainer.overlap` needs: the simulator steps one group while the policy
computes the actions of the other.

:func:`split_groups` builds the groups from a factory, e.g. one ``RemoteVecEnv`` (one session
each) per group on the same simulator.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from covrl.trainer.eager_vec_env import sends_on_step_async
from covrl.trainer.vec_env import split_envs


def split_groups(n_envs: int, n_groups: int, make_group: Callable[[int, int], VecEnv]) -> GroupedVecEnv:
    """
    Build a :class:`GroupedVecEnv` of ``n_envs`` environments in ``n_groups`` groups.

    :param n_envs: environments in total.
    :param n_groups: groups to split them into (as evenly as possible, larger groups first).
    :param make_group: ``make_group(share, offset)`` returns the VecEnv of ``share`` environments
        whose first one is environment ``offset`` of the whole (e.g. seeded with ``seed + offset``).
    :return: the grouped environment (closing it closes the groups).
    :raises ValueError: when there are fewer environments than groups.
    """
    if n_groups < 1 or n_envs < n_groups:
        raise ValueError(f"cannot split {n_envs} environment(s) into {n_groups} group(s): use 1 to {n_envs} groups")
    groups: list[VecEnv] = []
    try:
        offset = 0
        for share in split_envs(n_envs, n_groups):
            groups.append(make_group(share, offset))
            offset += share
        return GroupedVecEnv(groups)
    except BaseException:
        for group in groups:
            group.close()
        raise


class GroupedVecEnv(VecEnv):
    """
    The environments of several VecEnvs (the groups), in order, as one VecEnv.

    :param groups: the VecEnvs, with the same observation and action spaces; closing this one
        closes them.
    :raises ValueError: when there is no group or the groups' spaces differ.
    :ivar slices: ``slices[g]`` selects group ``g``'s environments in the whole vector.
    :ivar max_in_flight: the most groups that have been stepping at the same moment (a gauge of
        overlap: 1 when the groups were only ever stepped one at a time).
    """

    def __init__(self, groups: Sequence[VecEnv]) -> None:
        self.groups = list(groups)
        if not self.groups:
            raise ValueError("a GroupedVecEnv needs at least one group of environments")
        first = self.groups[0]
        for g, group in enumerate(self.groups[1:], start=1):
            if group.observation_space != first.observation_space or group.action_space != first.action_space:
                raise ValueError(
                    f"group {g} has other spaces than group 0 ({group.observation_space}, {group.action_space} "
                    f"against {first.observation_space}, {first.action_space}): build every group with the same settings"
                )
        self.slices: list[slice] = []
        start = 0
        for group in self.groups:
            self.slices.append(slice(start, start + group.num_envs))
            start += group.num_envs
        self.render_mode = None  # read by VecEnv.__init__ through get_attr
        super().__init__(start, first.observation_space, first.action_space)
        self._pool: ThreadPoolExecutor | None = ThreadPoolExecutor(
            max_workers=len(self.groups), thread_name_prefix="covrl-group"
        )
        self._eager = [sends_on_step_async(group) for group in self.groups]
        self._pending: list[Callable[[], VecEnvStepReturn] | None] = [None] * len(self.groups)
        self._actions: np.ndarray | None = None
        self.max_in_flight = 0

    # --- one group at a time ----------------------------------------------------------

    def step_group_async(self, group: int, actions: np.ndarray) -> None:
        """
        Start stepping group ``group`` with ``actions`` and return at once.

        :param group: the group's number, ``0 <= group < len(groups)``.
        :param actions: one action per environment of the group.
        :raises RuntimeError: when that group is already stepping (collect it with :meth:`step_group_wait` first).
        """
        if self._pool is None:
            raise RuntimeError("this GroupedVecEnv is closed")
        if self._pending[group] is not None:
            raise RuntimeError(f"group {group} is already stepping: call step_group_wait({group}) before stepping it again")
        env = self.groups[group]
        env.step_async(actions)
        if self._eager[group]:  # the requests are sent: step_wait only reads the replies
            self._pending[group] = env.step_wait
        else:
            self._pending[group] = self._pool.submit(env.step_wait).result
        self.max_in_flight = max(self.max_in_flight, sum(p is not None for p in self._pending))

    def step_group_wait(self, group: int) -> VecEnvStepReturn:
        """
        Wait for the step started by :meth:`step_group_async` on ``group``.

        :return: the group's observations, rewards, dones and infos (as its own ``step_wait``).
        :raises RuntimeError: when that group is not stepping.
        """
        pending = self._pending[group]
        if pending is None:
            raise RuntimeError(f"group {group} is not stepping: call step_group_async({group}, actions) first")
        self._pending[group] = None
        return pending()

    def wait_all(self) -> None:
        """Collect and drop the results of every group still stepping (after an early stop)."""
        for group, pending in enumerate(self._pending):
            if pending is not None:
                self.step_group_wait(group)

    # --- VecEnv API -------------------------------------------------------------------

    def reset(self) -> VecEnvObs:
        """Reset every group; seeds set with :meth:`seed` go to the groups' own resets."""
        obs = [group.reset() for group in self.groups]
        self._gather_reset_infos()
        return np.concatenate([np.asarray(o) for o in obs])

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        """Seed group ``g`` with ``seed + `` its first environment's index (``None``: fresh entropy)."""
        seeds: list[None | int] = []
        for group, part in zip(self.groups, self.slices):
            seeds.extend(group.seed(None if seed is None else seed + part.start))
        return seeds

    def step_async(self, actions: np.ndarray) -> None:
        """Remember the actions of every environment for :meth:`step_wait`."""
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        """Step every group at once and concatenate their results."""
        assert self._actions is not None, "step_async must be called before step_wait"
        for g, part in enumerate(self.slices):
            self.step_group_async(g, self._actions[part])
        self._actions = None
        results = [self.step_group_wait(g) for g in range(len(self.groups))]
        obs = np.concatenate([np.asarray(r[0]) for r in results])
        rewards = np.concatenate([r[1] for r in results])
        dones = np.concatenate([r[2] for r in results])
        infos = [info for r in results for info in r[3]]
        self._gather_reset_infos()
        return obs, rewards, dones, infos

    def close(self) -> None:
        """Close every group and the stepping threads."""
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        for group in self.groups:
            group.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """``attr_name`` of each environment in ``indices``, asked of its group."""
        return self._per_group(indices, lambda group, local: group.get_attr(attr_name, local))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set ``attr_name`` of each environment in ``indices`` through its group."""
        self._per_group(indices, lambda group, local: group.set_attr(attr_name, value, local) or [])

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        """Call ``method_name`` on each environment in ``indices`` through its group (e.g. ``action_masks``)."""
        return self._per_group(
            indices, lambda group, local: group.env_method(method_name, *method_args, indices=local, **method_kwargs)
        )

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """Whether each environment in ``indices`` is wrapped in ``wrapper_class``, asked of its group."""
        return self._per_group(indices, lambda group, local: group.env_is_wrapped(wrapper_class, local))

    # --- helpers ----------------------------------------------------------------------

    def _per_group(self, indices: VecEnvIndices, call: Callable[[VecEnv, list[int]], list[Any]]) -> list[Any]:
        """``call(group, local_indices)`` for each group holding some of ``indices``; results in index order."""
        wanted = list(self._get_indices(indices))
        results: dict[int, Any] = {}
        for group, part in zip(self.groups, self.slices):
            mine = [i for i in wanted if part.start <= i < part.stop]
            if mine:
                results.update(zip(mine, call(group, [i - part.start for i in mine])))
        return [results.get(i) for i in wanted]

    def _gather_reset_infos(self) -> None:
        self.reset_infos = [info for group in self.groups for info in group.reset_infos]
