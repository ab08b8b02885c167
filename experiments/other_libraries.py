"""covrl's environment under Tianshou, TorchRL, skrl and a CleanRL-style loop, at every start method.

Issue 14 asks for no hang with any start method (fork, forkserver, spawn) in any of these
libraries. Each case opens the environment the library's way (``--num-envs`` environments on one
real simulator process, over Zenoh on loopback), runs a short PPO training of ``--steps``
environment steps and closes it, in a Python process of its own that is killed after
``--timeout`` seconds (a hang is a result). Subprocess vector envs run at each start method,
once as they are and once after a ``RemoteCoverageEnv`` was opened and closed in the parent
before the workers start (what issue 14 found to hang with ``fork``); in-process vector envs
run once. Needs the libraries (not covrl's dependencies)::

    pip install tianshou torchrl tensordict skrl
    python -m experiments.other_libraries                 # every case, a markdown table at the end
    python -m experiments.other_libraries --library torchrl --steps 1024
    python -m experiments.other_libraries --list          # the case names

A hung case's processes are dumped with ``py-spy dump`` when py-spy is on ``PATH`` (and the
case process's threads by ``faulthandler`` in any case) before they are killed; ``--verbose``
prints what each case wrote to stderr.
"""

from __future__ import annotations

import argparse
import faulthandler
import functools
import importlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from typing import Any

from covrl.protocol.local import LocalSimulator

START_METHODS = ("fork", "forkserver", "spawn")
LIBRARIES = ("tianshou", "torchrl", "skrl", "cleanrl")
# Imported before a case's clock starts: the rate counts the vector env's start-up, not imports.
LIBRARY_MODULES = {"tianshou": "tianshou", "torchrl": "torchrl", "skrl": "skrl", "cleanrl": "torch"}
# Printed (and stripped) by a case process: its result as JSON.
RESULT_PREFIX = "CASE-RESULT "


@dataclass(frozen=True)
class Case:
    """One library x vector env x start method, optionally with an env opened in the parent first."""

    library: str
    vector: str
    method: str | None  # None: an in-process vector env
    parent_opened: bool = False

    @property
    def name(self) -> str:
        """The case's name on the command line, e.g. ``tianshou/SubprocVectorEnv/fork+parent``."""
        return f"{self.library}/{self.vector}/{self.method or 'in-process'}" + ("+parent" if self.parent_opened else "")


# (in-process vector env, subprocess vector env) of each library; skrl has no vector env of its
# own and wraps gymnasium's (covrl's batched gym.make_vec env, or AsyncVectorEnv).
VECTOR_ENVS = {
    "tianshou": ("DummyVectorEnv", "SubprocVectorEnv"),
    "torchrl": ("SerialEnv", "ParallelEnv"),
    "skrl": ("make_vec", "AsyncVectorEnv"),
    "cleanrl": ("SyncVectorEnv", "AsyncVectorEnv"),
}


def all_cases() -> list[Case]:
    """Every case, library by library: the in-process vector env, then each start method plain and +parent."""
    cases = []
    for library in LIBRARIES:
        in_process, subprocess_env = VECTOR_ENVS[library]
        cases.append(Case(library, in_process, None))
        for method in START_METHODS:
            cases += [Case(library, subprocess_env, method), Case(library, subprocess_env, method, parent_opened=True)]
    return cases


# ---------------------------------------------------------------------------------------------
# What runs inside a case process (and its workers)


def make_env(endpoint: str, sim_id: str, seed: int | None = None):
    """``gym.make("covrl/Coverage-v0")`` on the case's simulator (module level: picklable for spawn)."""
    import gymnasium as gym

    import covrl.trainer

    return gym.make(covrl.trainer.ENV_ID, connect=endpoint, sim_id=sim_id, seed=seed)


def make_recorded_env(endpoint: str, sim_id: str, seed: int):
    """CleanRL's ``make_env`` thunk body: the env in ``RecordEpisodeStatistics``."""
    import gymnasium as gym

    return gym.wrappers.RecordEpisodeStatistics(make_env(endpoint, sim_id, seed))


def make_torchrl_env(endpoint: str, sim_id: str):
    """The env in TorchRL's ``GymWrapper`` (categorical actions, as covrl's ``Discrete(4)``)."""
    from torchrl.envs import GymWrapper

    return GymWrapper(make_env(endpoint, sim_id), categorical_action_encoding=True)


def mlp(inputs: int, outputs: int):
    """CleanRL's 64-64 tanh network."""
    from torch import nn

    return nn.Sequential(nn.Linear(inputs, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, outputs))


def train_tianshou(endpoint: str, sim_id: str, case: Case, num_envs: int, steps: int) -> int:
    """Tianshou PPO (``run_training``) on ``DummyVectorEnv`` or ``SubprocVectorEnv(context=...)``."""
    from tianshou.algorithm import PPO
    from tianshou.algorithm.modelfree.reinforce import DiscreteActorPolicy
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.data import Collector, VectorReplayBuffer
    from tianshou.env import DummyVectorEnv, SubprocVectorEnv
    from tianshou.trainer import OnPolicyTrainerParams
    from tianshou.utils.net.common import Net
    from tianshou.utils.net.discrete import DiscreteActor, DiscreteCritic

    fns = [functools.partial(make_env, endpoint, sim_id, i) for i in range(num_envs)]
    envs = DummyVectorEnv(fns) if case.method is None else SubprocVectorEnv(fns, context=case.method)
    try:
        observation_space, action_space = envs.observation_space[0], envs.action_space[0]
        shape = observation_space.shape
        actor = DiscreteActor(preprocess_net=Net(state_shape=shape, hidden_sizes=[64, 64]),
                              action_shape=int(action_space.n), softmax_output=False)  # fmt: skip
        critic = DiscreteCritic(preprocess_net=Net(state_shape=shape, hidden_sizes=[64, 64]))
        policy = DiscreteActorPolicy(actor=actor, action_space=action_space, observation_space=observation_space)
        algorithm = PPO(policy=policy, critic=critic, optim=AdamOptimizerFactory(lr=3e-4))
        collector = Collector(algorithm, envs, VectorReplayBuffer(steps, num_envs))
        result = algorithm.run_training(OnPolicyTrainerParams(
            training_collector=collector, max_epochs=1, epoch_num_steps=steps,
            collection_step_num_env_steps=min(512, steps), batch_size=128, update_step_num_repetitions=2,
            test_collector=None, verbose=False, show_progress=False,
        ))  # fmt: skip
        return int(result.train_step)
    finally:
        envs.close()


def train_torchrl(endpoint: str, sim_id: str, case: Case, num_envs: int, steps: int) -> int:
    """TorchRL: ``check_env_specs`` on ``SerialEnv`` / ``ParallelEnv(mp_start_method=...)``, then ClipPPO."""
    import torch
    from tensordict.nn import TensorDictModule
    from torchrl.collectors import Collector
    from torchrl.envs import ParallelEnv, SerialEnv, check_env_specs
    from torchrl.modules import ProbabilisticActor, ValueOperator
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    fn = functools.partial(make_torchrl_env, endpoint, sim_id)
    env = SerialEnv(num_envs, fn) if case.method is None else ParallelEnv(num_envs, fn, mp_start_method=case.method)
    try:
        check_env_specs(env)
        observations = env.observation_spec["observation"].shape[-1]
        logits = TensorDictModule(mlp(observations, int(env.action_spec.space.n)), in_keys=["observation"], out_keys=["logits"])
        policy = ProbabilisticActor(logits, in_keys=["logits"], distribution_class=torch.distributions.Categorical,
                                    spec=env.action_spec, return_log_prob=True)  # fmt: skip
        value = ValueOperator(mlp(observations, 1), in_keys=["observation"])
        loss = ClipPPOLoss(policy, value)
        advantage = GAE(gamma=0.99, lmbda=0.95, value_network=value)
        optimizer = torch.optim.Adam(loss.parameters(), lr=3e-4)
        collector = Collector(env, policy, frames_per_batch=min(512, steps), total_frames=steps)
        frames = 0
        for data in collector:
            frames += data.numel()
            with torch.no_grad():
                advantage(data)
            flat = data.reshape(-1)
            for _ in range(2):
                for batch in flat[torch.randperm(flat.numel())].split(128):
                    parts = loss(batch)
                    (parts["loss_objective"] + parts["loss_critic"] + parts["loss_entropy"]).backward()
                    optimizer.step()
                    optimizer.zero_grad()
            collector.update_policy_weights_()
        collector.shutdown()
        return frames
    finally:
        if not env.is_closed:
            env.close()


def train_skrl(endpoint: str, sim_id: str, case: Case, num_envs: int, steps: int) -> int:
    """skrl PPO with ``SequentialTrainer`` on ``wrap_env`` of covrl's ``gym.make_vec`` or gymnasium's ``AsyncVectorEnv``."""
    import gymnasium as gym
    from skrl.agents.torch import ExperimentCfg
    from skrl.agents.torch.ppo import PPO, PPO_CFG
    from skrl.envs.wrappers.torch import wrap_env
    from skrl.memories.torch import RandomMemory
    from skrl.trainers.torch import SequentialTrainer
    from skrl.utils.model_instantiators.torch import categorical_model, deterministic_model

    import covrl.trainer

    if case.method is None:
        vector = gym.make_vec(covrl.trainer.ENV_ID, num_envs=num_envs, connect=endpoint, sim_id=sim_id)
    else:
        fns = [functools.partial(make_env, endpoint, sim_id, i) for i in range(num_envs)]
        vector = gym.vector.AsyncVectorEnv(fns, context=case.method)
    env = wrap_env(vector)
    layers = [{"name": "net", "input": "OBSERVATIONS", "layers": [64, 64], "activations": "tanh"}]
    spaces = dict(observation_space=env.observation_space, action_space=env.action_space, device=env.device)
    models = {"policy": categorical_model(**spaces, network=layers, output="ACTIONS"),
              "value": deterministic_model(**spaces, network=layers, output="ONE")}  # fmt: skip
    rollouts = max(1, min(512, steps) // num_envs)
    with tempfile.TemporaryDirectory() as logs:  # skrl writes runs/ into the working directory otherwise
        experiment = ExperimentCfg(directory=logs, write_interval=0, checkpoint_interval=0)
        cfg = PPO_CFG(rollouts=rollouts, mini_batches=4, learning_epochs=2, experiment=experiment)
        memory = RandomMemory(memory_size=rollouts, num_envs=env.num_envs, device=env.device)
        agent = PPO(models=models, memory=memory, cfg=cfg, **spaces)
        timesteps = steps // num_envs
        SequentialTrainer(env=env, agents=agent, cfg={"timesteps": timesteps, "headless": True,
                                                      "disable_progressbar": True}).train()  # fmt: skip
    env.close()  # the trainer closes it too (close_environment_at_exit); a second close must be harmless
    return timesteps * num_envs


def train_cleanrl(endpoint: str, sim_id: str, case: Case, num_envs: int, steps: int) -> int:
    """CleanRL's ppo.py loop (rollouts, GAE, clipped updates) on ``SyncVectorEnv`` / ``AsyncVectorEnv(context=...)``."""
    import gymnasium as gym
    import torch

    fns = [functools.partial(make_recorded_env, endpoint, sim_id, i) for i in range(num_envs)]
    envs = gym.vector.SyncVectorEnv(fns) if case.method is None else gym.vector.AsyncVectorEnv(fns, context=case.method)
    try:
        observations = envs.single_observation_space.shape[0]
        actor, critic = mlp(observations, int(envs.single_action_space.n)), mlp(observations, 1)
        optimizer = torch.optim.Adam([*actor.parameters(), *critic.parameters()], lr=2.5e-4, eps=1e-5)
        num_steps = max(1, min(512, steps) // num_envs)
        obs_buf = torch.zeros((num_steps, num_envs, observations))
        actions, logprobs, rewards, dones, values = (torch.zeros((num_steps, num_envs)) for _ in range(5))
        next_obs = torch.as_tensor(envs.reset(seed=0)[0], dtype=torch.float32)
        next_done = torch.zeros(num_envs)
        for _ in range(max(1, steps // (num_steps * num_envs))):
            for t in range(num_steps):
                obs_buf[t], dones[t] = next_obs, next_done
                with torch.no_grad():
                    dist = torch.distributions.Categorical(logits=actor(next_obs))
                    action = dist.sample()
                    values[t], actions[t], logprobs[t] = critic(next_obs).flatten(), action, dist.log_prob(action)
                obs, reward, terminated, truncated, _ = envs.step(action.numpy())
                rewards[t] = torch.as_tensor(reward, dtype=torch.float32)
                next_obs = torch.as_tensor(obs, dtype=torch.float32)
                next_done = torch.as_tensor(terminated | truncated, dtype=torch.float32)
            with torch.no_grad():
                advantages, last = torch.zeros_like(rewards), 0.0
                next_value = critic(next_obs).flatten()
                for t in reversed(range(num_steps)):
                    not_done = 1.0 - (next_done if t == num_steps - 1 else dones[t + 1])
                    following = next_value if t == num_steps - 1 else values[t + 1]
                    delta = rewards[t] + 0.99 * following * not_done - values[t]
                    advantages[t] = last = delta + 0.99 * 0.95 * not_done * last
                returns = advantages + values
            b_obs, b_actions, b_logprobs = obs_buf.reshape(-1, observations), actions.reshape(-1), logprobs.reshape(-1)
            b_advantages, b_returns = advantages.reshape(-1), returns.reshape(-1)
            for _ in range(2):
                for batch in torch.randperm(b_obs.shape[0]).split(max(1, b_obs.shape[0] // 4)):
                    dist = torch.distributions.Categorical(logits=actor(b_obs[batch]))
                    ratio = (dist.log_prob(b_actions[batch]) - b_logprobs[batch]).exp()
                    adv = (b_advantages[batch] - b_advantages[batch].mean()) / (b_advantages[batch].std() + 1e-8)
                    policy_loss = torch.max(-adv * ratio, -adv * ratio.clamp(0.8, 1.2)).mean()
                    value_loss = 0.5 * ((critic(b_obs[batch]).flatten() - b_returns[batch]) ** 2).mean()
                    optimizer.zero_grad()
                    (policy_loss + 0.5 * value_loss - 0.01 * dist.entropy().mean()).backward()
                    optimizer.step()
        return max(1, steps // (num_steps * num_envs)) * num_steps * num_envs
    finally:
        envs.close()


TRAINERS: dict[str, Callable[[str, str, Case, int, int], int]] = {
    "tianshou": train_tianshou, "torchrl": train_torchrl, "skrl": train_skrl, "cleanrl": train_cleanrl,
}  # fmt: skip


def first_line(exc: BaseException) -> str:
    """``Type: first line of the message``."""
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0] if lines else ''}".rstrip(": ")


def run_case(case: Case, endpoint: str, sim_id: str, num_envs: int, steps: int) -> int:
    """Run one case in this process and print its result line; the exit code is 0 either way."""
    # The driver sends SIGUSR1 to a hung case: its threads' stacks go to stderr. (A watchdog
    # timer, dump_traceback_later, can crash a busy process: it reads running threads' frames.)
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    result: dict[str, Any]
    try:
        if case.parent_opened:
            from covrl.trainer import RemoteCoverageEnv

            env = RemoteCoverageEnv(connect=endpoint, sim_id=sim_id)
            env.reset(seed=0)
            env.close()
        importlib.import_module(LIBRARY_MODULES[case.library])
        started = time.perf_counter()
        done = TRAINERS[case.library](endpoint, sim_id, case, num_envs, steps)
        result = {"status": "ok", "steps": done, "seconds": time.perf_counter() - started}
    except Exception as exc:
        traceback.print_exc()
        result = {"status": "error", "detail": first_line(exc)}
    print(RESULT_PREFIX + json.dumps(result), flush=True)
    return 0


# ---------------------------------------------------------------------------------------------
# The driver: one process per case, a fresh simulator each, a hard timeout


@dataclass
class Row:
    """What a case did: ``ok``, ``error`` or ``hang`` (or ``crash``), with the rate and a detail."""

    case: Case
    status: str
    rate: float | None = None
    detail: str = ""
    stderr: str = ""


def group_pids(pgid: int) -> list[int]:
    """The processes of process group ``pgid`` (from /proc)."""
    pids = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                if os.getpgid(int(entry)) == pgid:
                    pids.append(int(entry))
            except OSError:
                continue
    return sorted(pids)


def dump_stacks(pgid: int) -> str:
    """``py-spy dump`` of each process of the group (empty when py-spy is not on PATH)."""
    py_spy = shutil.which("py-spy") or shutil.which("py-spy", path=os.path.dirname(sys.executable))
    if py_spy is None:
        return ""
    dumps = []
    for pid in group_pids(pgid):
        try:
            done = subprocess.run([py_spy, "dump", "--pid", str(pid)], capture_output=True, text=True, timeout=60)
        except subprocess.TimeoutExpired:
            dumps.append(f"py-spy dump --pid {pid}: no answer within 60 s")
            continue
        dumps.append(done.stdout + done.stderr)
    return "\n".join(dumps)


def forked_error_note(stderr: str) -> str:
    """A note when a worker refused Zenoh after fork (covrl's ForkedProcessError) on the way."""
    return "workers: ForkedProcessError" if "ForkedProcessError" in stderr else ""


def drive(case: Case, args: argparse.Namespace) -> Row:
    """Run ``case`` in a child Python process against a fresh simulator; kill its whole group after the timeout."""
    with LocalSimulator() as sim:
        command = [
            sys.executable, "-m", "experiments.other_libraries", "--run-case", case.name,
            "--connect", sim.endpoint, "--sim-id", sim.sim_id, "--num-envs", str(args.num_envs),
            "--steps", str(args.steps),
        ]  # fmt: skip
        child = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        try:
            stdout, stderr = child.communicate(timeout=args.timeout)
        except subprocess.TimeoutExpired:
            stacks = dump_stacks(child.pid)
            child.send_signal(signal.SIGUSR1)  # faulthandler: the case process's own dump, on stderr
            time.sleep(1.0)
            os.killpg(child.pid, signal.SIGKILL)
            stdout, stderr = child.communicate()
            note = forked_error_note(stderr)
            return Row(case, "hang", detail=f"killed after {args.timeout:g} s" + (f"; {note}" if note else ""),
                       stderr=stderr + "\n" + stacks)  # fmt: skip
        finally:
            if child.poll() is None:
                os.killpg(child.pid, signal.SIGKILL)
    lines = [line for line in stdout.splitlines() if line.startswith(RESULT_PREFIX)]
    if not lines:
        return Row(case, "crash", detail=f"exit code {child.returncode}, no result line", stderr=stderr)
    result = json.loads(lines[-1][len(RESULT_PREFIX):])
    note = forked_error_note(stderr)
    detail = "; ".join(part for part in (result.get("detail", ""), note) if part)
    rate = result["steps"] / result["seconds"] if result["status"] == "ok" else None
    return Row(case, result["status"], rate, detail, stderr)


def versions() -> str:
    """The versions of the libraries and of what they run on."""
    names = ("tianshou", "torchrl", "tensordict", "skrl", "gymnasium", "torch", "numpy", "eclipse-zenoh")
    found = []
    for name in names:
        try:
            found.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            found.append(f"{name} (not installed)")
    return ", ".join(found) + f", Python {sys.version.split()[0]}"


def table(rows: list[Row]) -> str:
    """The markdown table of the results."""
    lines = ["| library | vector env | start method | env opened in parent first | result | env-steps/s | detail |",
             "|---|---|---|---|---|---:|---|"]  # fmt: skip
    for row in rows:
        case = row.case
        rate = f"{row.rate:,.0f}" if row.rate is not None else ""
        detail = row.detail.replace("|", "\\|")
        lines.append(f"| {case.library} | {case.vector} | {case.method or 'in-process'} | "
                     f"{'yes' if case.parent_opened else 'no'} | {row.status} | {rate} | {detail} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the selected cases, one process each, and print a markdown table of ok / error / hang."""
    parser = argparse.ArgumentParser(prog="python -m experiments.other_libraries", description=__doc__.splitlines()[0])
    parser.add_argument("--library", action="append", choices=LIBRARIES, help="only this library (repeatable)")
    parser.add_argument("--case", action="append", default=[], metavar="NAME", help="only this case (repeatable; see --list)")
    parser.add_argument("--num-envs", type=int, default=2, metavar="N", help="environments per vector env (default 2)")
    parser.add_argument("--steps", type=int, default=1024, metavar="N", help="environment steps of training (default 1024)")
    parser.add_argument("--timeout", type=float, default=180.0, metavar="S", help="seconds before a case counts as hung (default 180)")
    parser.add_argument("--verbose", action="store_true", help="print each case's stderr (and stacks of a hang)")
    parser.add_argument("--list", action="store_true", help="print the case names and exit")
    parser.add_argument("--run-case", metavar="NAME", help=argparse.SUPPRESS)  # inside the child process
    parser.add_argument("--connect", help=argparse.SUPPRESS)
    parser.add_argument("--sim-id", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    cases = {case.name: case for case in all_cases()}
    if args.run_case:
        return run_case(cases[args.run_case], args.connect, args.sim_id, args.num_envs, args.steps)
    if args.list:
        print("\n".join(cases))
        return 0
    unknown = [name for name in args.case if name not in cases]
    if unknown:
        parser.error(f"unknown case(s) {', '.join(unknown)}: see --list")
    selected = [case for case in cases.values()
                if (not args.library or case.library in args.library) and (not args.case or case.name in args.case)]  # fmt: skip
    rows = []
    for case in selected:
        row = drive(case, args)
        print(f"{case.name}: {row.status} {row.detail}", flush=True)
        if args.verbose or row.status in ("hang", "crash"):
            print(row.stderr[-6000:], flush=True)
        rows.append(row)
    print(f"\n{versions()}; {args.num_envs} envs, {args.steps} env steps of training per case, timeout {args.timeout:g} s\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
