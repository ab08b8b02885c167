"""Agents that drive a batch of environments: trained policies, the random baseline, planners.

Every agent sees only what a policy sees — the observations and the ``info`` position of each
step reply — and answers with one action per environment, so every row of an evaluation is
measured through the same protocol. Every agent asks the simulator only for the ``paper``
observation (or a preset of the simulator's own that a policy was trained on): a policy on the
``egocentric`` observation has it built from the paper's by its robots' memories
(:class:`covrl.agents.memory.RobotMemory`), and so have the action masks, so any simulator that
implements PROTOCOL.md runs every agent. The evaluation loop (:mod:`covrl.evaluation.runner`) calls

0. :meth:`Agent.check_session` once the session is created (``covrl eval`` does), to refuse a
   session whose spaces do not fit the agent in one clear line;
1. :meth:`Agent.start` once, with the settings the simulator echoed for the session;
2. :meth:`Agent.begin` whenever episodes that count start (the first reset, and autoresets);
3. :meth:`Agent.act` once per step, with the whole batch;
4. :meth:`Agent.retire` for environments whose later episodes do not count (every scenario
   has been dealt), so that an agent can stop spending time on them.
"""

from __future__ import annotations

import inspect
from typing import Any, Callable

import numpy as np

from covrl.rules.bitgrid import bit_grid
from covrl.agents.planners import PLANNERS
from covrl.agents.robot_map import RobotMap
from covrl.agents.symmetries import symmetric_log_probs
from covrl.rules.observation import PAPER_RAYS, PAPER_SIZE


class Agent:
    """Base class: an agent acting in ``num_envs`` environments at once.

    :param name: the row label in the results table.
    """

    #: observation preset the agent needs (``None``: whatever the session uses).
    observation: str | None = None
    #: reward preset to ask for (``None``: the simulator's default).
    reward: str | None = None
    #: coverage rule at reset to ask for, ``"start"`` or ``"window"`` (``None``: the simulator's default).
    initial_coverage: str | None = None

    def __init__(self, name: str) -> None:
        self.name = name

    def session_settings(self) -> dict[str, Any]:
        """Settings this agent needs in the session (merged into ``create``'s settings)."""
        wanted = {"observation": self.observation, "reward": self.reward, "initial_coverage": self.initial_coverage}
        return {key: value for key, value in wanted.items() if value is not None}

    def check_session(self, session: Any) -> None:
        """Called with the session created for this agent; raises ``ValueError`` when the agent cannot play in it."""

    def start(self, settings: dict[str, Any], num_envs: int) -> None:
        """Called once per session with the settings in force (``create``'s reply)."""

    def begin(self, index: np.ndarray, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Episodes start in environments ``index``; ``obs`` and ``info`` rows are theirs, in that order."""

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """Actions for every environment, ``(num_envs,)`` integers, from the current batch state."""
        raise NotImplementedError

    def retire(self, index: np.ndarray) -> None:
        """Environments ``index`` play nothing that counts any more: any action will do there."""


class RandomAgent(Agent):
    """The paper's baseline: uniform random actions.

    :param seed: seed of the action generator (same seed, same actions).
    """

    def __init__(self, name: str = "random", seed: int | None = 0) -> None:
        super().__init__(name)
        self.rng = np.random.default_rng(seed)
        self.num_envs = 0

    def start(self, settings: dict[str, Any], num_envs: int) -> None:
        """Remember the batch size."""
        self.num_envs = num_envs

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """Uniform actions in 0..3."""
        return self.rng.integers(0, 4, size=self.num_envs, dtype=np.int64)


class PlannerAgent(Agent):
    """A classical online planner per environment, each with its own map (no prior map).

    Each robot builds its map from its positions (``info["position"]``) and its ray readings
    (the ``paper`` observation), then a planner of :data:`covrl.agents.planners.PLANNERS` picks
    its move.

    :param planner: ``"frontier"`` or ``"rollout"``.
    :param name: the row label (default: the planner's name).
    """

    observation = "paper"

    def __init__(self, planner: str = "rollout", name: str | None = None) -> None:
        super().__init__(name or planner)
        if planner not in PLANNERS:
            raise ValueError(f"unknown planner {planner!r}; choose one of {', '.join(PLANNERS)}")
        self._planner_class = PLANNERS[planner]
        self.robots: list[RobotMap | None] = []  # None: retired environment
        self._fresh = np.zeros(0, dtype=bool)

    def start(self, settings: dict[str, Any], num_envs: int) -> None:
        """Build the grid geometry and the planner for the session's grid size."""
        if settings.get("observation", "paper") != "paper":
            raise ValueError(f"{self.name} reads the 'paper' observation, the session uses {settings['observation']!r}")
        self.grid = bit_grid(int(settings["width"]), int(settings["height"]))
        self.coverage_rule = settings.get("initial_coverage", "start")
        self.planner = self._planner_class(self.grid)
        self.robots = [None] * num_envs
        self._fresh = np.zeros(num_envs, dtype=bool)

    def begin(self, index: np.ndarray, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Give each new episode a blank map holding only what the robot senses at its start."""
        for row, i in enumerate(index):
            self.robots[i] = RobotMap(self.grid, info["position"][row], obs[row, PAPER_RAYS], self.coverage_rule)
            self._fresh[i] = True

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """Record the last step on each map (episodes that just began already are), then plan."""
        actions = np.zeros(len(self.robots), dtype=np.int64)
        for i, robot in enumerate(self.robots):
            if robot is None:  # retired: action 0 is as good as any
                continue
            if not self._fresh[i]:
                robot.moved(info["position"][i], obs[i, PAPER_RAYS])
            actions[i] = self.planner.act(robot)
        self._fresh[:] = False
        return actions

    def retire(self, index: np.ndarray) -> None:
        """Stop planning for environments ``index`` (their episodes are not counted)."""
        for i in index:
            self.robots[i] = None


class PolicyAgent(Agent):
    """A trained SB3 policy, queried on the whole batch at once (``model.predict``).

    The session gives the ``paper`` observation whenever the policy's own is computed
    agent-side (``egocentric``): the agent keeps a :class:`~covrl.agents.memory.RobotMemory` of each
    robot and feeds the policy what it builds, and a masked policy (sb3-contrib's
    ``MaskablePPO``) the memory's action masks (the same as the simulator's ``action_mask``,
    which a simulator need not send).

    :param model: an SB3 model (anything with ``predict(obs, deterministic=...)``).
    :param env_settings: the environment settings it was trained with (``settings["env"]`` of
        :func:`covrl.agents.checkpoints.load_policy`); its observation and reward presets and its
        initial coverage rule are used.
    :param name: the row label.
    :param deterministic: take the most likely action instead of sampling.
    :param seed: seed of torch's generator at the start of each session, so that sampled actions
        repeat from run to run (``None``: not seeded).
    :param avoid_revisits: choose moves with :class:`~covrl.agents.revisits.RevisitAvoidance` (the
        most likely move among those that lead where the robot has been least often; deterministic)
        instead of ``model.predict``. Needs a feed-forward policy over 4 moves whose observation is
        the paper's or one computed agent-side.
    :param average_symmetries: score the moves by the policy's log-probabilities averaged over the
        grid's eight rotations and reflections of each observation
        (:func:`~covrl.agents.symmetries.symmetric_log_probs`), eight network passes in one batch;
        the move is then the revisit rule's choice on these scores, or the most likely or a sampled
        one of the moves the robot's memory allows. Needs a feed-forward policy of the ``local``
        observation.
    :raises ValueError: when ``avoid_revisits`` or ``average_symmetries`` is asked of a policy it
        does not fit.
    """

    def __init__(
        self,
        model: Any,
        env_settings: dict[str, Any],
        name: str,
        deterministic: bool = False,
        seed: int | None = 0,
        avoid_revisits: bool = False,
        average_symmetries: bool = False,
    ) -> None:
        from covrl.agents.memory import AGENT_SIDE_OBSERVATIONS

        super().__init__(name)
        self.model = model
        #: the observation the policy was trained on; the session is asked for ``observation``.
        self.policy_observation = str(env_settings.get("observation", "paper"))
        self._agent_side = self.policy_observation in ("paper", *AGENT_SIDE_OBSERVATIONS)
        self.observation = "paper" if self._agent_side else self.policy_observation
        self.trained_grid = (int(env_settings.get("width", 9)), int(env_settings.get("height", 9)))
        self.reward = env_settings.get("reward", "paper")
        self.initial_coverage = env_settings.get("initial_coverage", "start")
        self.deterministic = deterministic
        self.seed = seed
        self._recurrent = "episode_start" in _parameters(model.predict)
        self._masked = "action_masks" in _parameters(model.predict)  # sb3-contrib's MaskablePPO
        self.avoid_revisits = avoid_revisits
        if avoid_revisits:
            _check_revisit_policy(model, self.policy_observation, self._agent_side)
        self.average_symmetries = average_symmetries
        if average_symmetries:
            _check_symmetric_policy(model, self.policy_observation)
        self._revisits: Any = None  # a agents.revisits.RevisitAvoidance of the session's robots, when avoiding revisits
        self._state: Any = None
        self._starts = np.zeros(0, dtype=bool)
        self.memory: Any = None  # a agents.memory.RobotMemory of the session's robots, when agent-side
        self._fresh = self._retired = np.zeros(0, dtype=bool)
        self._last = np.zeros(0, dtype=np.int64)

    def check_session(self, session: Any) -> None:
        """Refuse, in one line, a session whose observation or action space does not fit the policy.

        :raises ValueError: naming both shapes and the grid the policy was trained on.
        """
        from covrl.agents.memory import RobotMemory
        from covrl.agents.spaces import to_gym_space

        settings = session.settings
        width, height = int(settings.get("width", 9)), int(settings.get("height", 9))
        given = to_gym_space(session.observation_space)
        if self._agent_side:
            if getattr(given, "shape", None) != (PAPER_SIZE,):
                raise ValueError(
                    f"the simulator's 'paper' observation has shape {getattr(given, 'shape', given)}, "
                    f"not ({PAPER_SIZE},) as PROTOCOL.md section 7 defines it"
                )
            given = RobotMemory(1, width, height).observation_space(self.policy_observation)
        wanted = self.model.observation_space
        if getattr(given, "shape", None) != getattr(wanted, "shape", None):
            trained = "x".join(map(str, self.trained_grid))
            raise ValueError(
                f"the policy takes {self.policy_observation} observations of shape {wanted.shape} "
                f"(a {trained} grid), this {width}x{height} session gives {given.shape}; evaluate it on "
                f"{trained} scenarios"
            )
        actions = to_gym_space(session.action_space)
        if actions != self.model.action_space:
            raise ValueError(f"the policy acts in {self.model.action_space}, the simulator's actions are {actions}")

    def start(self, settings: dict[str, Any], num_envs: int) -> None:
        """Reset the recurrent state (if the policy has one), seed the sampling, and give the robots blank memories."""
        if self.seed is not None:
            import torch

            torch.manual_seed(self.seed)
        self._state = None
        self._starts = np.ones(num_envs, dtype=bool)
        self.memory = None
        if self._agent_side:
            from covrl.agents.memory import RobotMemory

            width, height = int(settings.get("width", 9)), int(settings.get("height", 9))
            self.memory = RobotMemory(num_envs, width, height, str(settings.get("initial_coverage", "start")))
        if self.avoid_revisits:
            from covrl.agents.revisits import RevisitAvoidance

            self._revisits = RevisitAvoidance(num_envs)
        self._fresh = np.zeros(num_envs, dtype=bool)
        self._retired = np.zeros(num_envs, dtype=bool)
        self._last = np.zeros(num_envs, dtype=np.int64)

    def begin(self, index: np.ndarray, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Mark episode starts (recurrent policies clear their memory there); the robots' memories start afresh."""
        self._starts[index] = True
        if self.memory is not None:
            self.memory.reset(obs, index)
            self._fresh[index] = True
            self._retired[index] = False
        if self._revisits is not None:
            self._revisits.reset(index)

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """Record the last step in the robots' memories (episodes that just began already are), then
        choose: on the symmetry-averaged scores, by the revisit rule on the policy's logits, or by
        ``model.predict`` on the batch."""
        if self.memory is not None:
            # Retired robots keep the memory of their last counted episode: their moves do not count.
            going = np.flatnonzero(~self._fresh & ~self._retired)
            self.memory.step(self._last[going], obs[going], going)
            self._fresh[:] = False
            if self.policy_observation != "paper":
                obs = self.memory.observe(self.policy_observation)
        if self.average_symmetries:
            scores = symmetric_log_probs(lambda views: _action_logits(self.model, views), obs)
            if self._revisits is not None:
                actions = self._revisits.choose(self.memory, scores)
            else:
                actions = _choose_move(scores, self.memory.action_mask(), self.deterministic)
        elif self._revisits is not None:
            actions = self._revisits.choose(self.memory, _action_logits(self.model, obs))
        else:
            actions = self._predict(obs, info)
        self._starts[:] = False
        self._last = np.asarray(actions, dtype=np.int64).reshape(-1)
        return self._last

    def _predict(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        """``model.predict`` on the batch, with the recurrent state of a recurrent policy and the
        action masks of a masked one (the robots' memories', else the simulator's ``action_mask``)."""
        kwargs: dict[str, Any] = {"deterministic": self.deterministic}
        if self._masked and self.memory is not None:
            kwargs["action_masks"] = self.memory.action_mask()
        elif self._masked and "action_mask" in info:
            kwargs["action_masks"] = np.array(info["action_mask"], dtype=bool)  # decoded arrays are read-only
        if self._recurrent:
            actions, self._state = self.model.predict(obs, state=self._state, episode_start=self._starts, **kwargs)
        else:
            actions, _ = self.model.predict(obs, **kwargs)
        return actions

    def retire(self, index: np.ndarray) -> None:
        """Environments ``index`` play nothing that counts: their memories are no longer updated."""
        if self.memory is not None:
            self._retired[index] = True


def _check_revisit_policy(
    model: Any, observation: str, agent_side: bool, what: str = "avoiding revisits", option: str = "--avoid-revisits"
) -> None:
    """Refuse, naming why, a policy whose move scores :class:`~covrl.agents.revisits.RevisitAvoidance`
    (or, as ``what`` / ``option`` say, another choice made on its logits) cannot use."""
    import gymnasium as gym

    if not agent_side:
        raise ValueError(
            f"{what} needs the robot's memory, kept agent-side for the paper, egocentric and local "
            f"observations; this policy observes {observation!r}: evaluate it without {option}"
        )
    distribution = getattr(getattr(model, "policy", None), "get_distribution", None)
    if getattr(model, "action_space", None) != gym.spaces.Discrete(4) or distribution is None:
        raise ValueError(
            f"{what} needs an SB3 policy over the 4 moves, got {type(model).__name__} acting in "
            f"{getattr(model, 'action_space', None)}: evaluate it without {option}"
        )
    if "lstm_states" in _parameters(distribution):  # sb3-contrib's RecurrentPPO
        raise ValueError(f"{what} needs a feed-forward policy; this one is recurrent: evaluate it without {option}")


def _check_symmetric_policy(model: Any, observation: str) -> None:
    """Refuse, naming why, a policy whose moves cannot be averaged over the grid's symmetries."""
    what, option = "averaging over the grid's symmetries", "--average-symmetries"
    if observation != "local":
        raise ValueError(
            f"{what} needs a policy of the 'local' observation (square crops centred on the robot); "
            f"this one observes {observation!r}: evaluate it without {option}"
        )
    _check_revisit_policy(model, observation, True, what, option)


def _choose_move(scores: np.ndarray, allowed: np.ndarray, deterministic: bool) -> np.ndarray:
    """The most likely or a sampled move (torch's generator) of ``scores`` among the ``allowed`` ones."""
    import torch

    logits = torch.as_tensor(np.where(allowed | ~allowed.any(axis=1, keepdims=True), scores, -np.inf))
    if deterministic:
        return logits.argmax(dim=1).numpy()
    return torch.distributions.Categorical(logits=logits).sample().numpy()


def _action_logits(model: Any, obs: np.ndarray) -> np.ndarray:
    """The policy's logits of the 4 moves for each observation, ``(k, 4)``."""
    import torch

    tensor, _ = model.policy.obs_to_tensor(obs)
    with torch.no_grad():
        return model.policy.get_distribution(tensor).distribution.logits.cpu().numpy()


def _parameters(function: Callable) -> tuple[str, ...]:
    try:
        return tuple(inspect.signature(function).parameters)
    except (TypeError, ValueError):
        return ()


# Built-in agents (``covrl eval --agent NAME``): name -> factory(seed) -> Agent.
AGENTS: dict[str, Callable[[int | None], Agent]] = {
    "random": lambda seed: RandomAgent("random", seed),
    "frontier": lambda seed: PlannerAgent("frontier"),
    "rollout": lambda seed: PlannerAgent("rollout"),
}


def make_agent(name: str, seed: int | None = 0) -> Agent:
    """Build the built-in agent ``name``.

    :param seed: seed of agents that draw random numbers.
    :raises ValueError: naming the built-in agents when ``name`` is not one.
    """
    if name not in AGENTS:
        raise ValueError(f"unknown agent {name!r}; built-in agents: {', '.join(AGENTS)} (or pass --model PATH)")
    return AGENTS[name](seed)
