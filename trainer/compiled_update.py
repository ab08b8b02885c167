"""PPO's update with each minibatch step compiled by ``torch.compile``: the same update, one kernel call.

With the paper's Table 2 (batch 64, 10 epochs, 64-64 networks) SB3's ``PPO.train()`` takes 320
minibatch steps per rollout of 2048, each about a hundred operations on tensors of 64 rows
(the forward pass, the loss, the backward pass, gradient clipping, Adam), and the time goes to
torch's per-operation overhead (about 12 us for a 64 x 11 ``Linear``), not to arithmetic.
:class:`CompiledPPOUpdate` runs the same update with two changes of *how*, none of *what*:

- one minibatch step (SB3's loss: ``evaluate_actions``, the clipped surrogate, the value and
  entropy terms; its gradient by ``torch.func.grad``; ``clip_grad_norm_``; Adam's step on the
  optimizer's own state tensors, in place) is one function compiled by ``torch.compile``;
- the rollout buffer becomes tensors once per update, and each minibatch is an index into them,
  instead of six numpy-to-torch copies per minibatch.

The minibatches are SB3's: one ``np.random.permutation`` per epoch, drawn where SB3 draws it,
split in order; the buffer is flattened in place as SB3's ``RolloutBuffer.get`` does. The
learning-rate and clip-range schedules, the norm clipping, Adam's arithmetic (the bias
corrections of torch's implementation), ``target_kl``'s early stop (a minibatch over the limit
leaves parameters and optimizer state untouched, then the update stops) and the logged values
are SB3's and torch's. So from the same parameters and buffer the update gives the same
parameters and Adam state within float rounding (``tests/test_compiled_update.py``), the
random generators end in the same state, and checkpoints are SB3's.

Only set-ups this module writes out are compiled: a discrete action space, SB3's flattening
feature extractor (covrl's observations) and torch's Adam without weight decay, AMSGrad or
``maximize`` (SB3's default optimizer). Anything else (another action space or optimizer, a
feature extractor such as ``frontier_distance``, MaskablePPO) runs SB3's own ``train()``, and so
does every update after ``torch.compile`` failed here (it needs a C++ compiler), after a warning.

A2C's update, compiled the same way from the pieces here (:func:`policy_outputs`,
:func:`clip_coefficient`, :class:`PolicyLoss`), is :mod:`covrl.trainer.compiled_a2c_update`;
:func:`compiled_update_class` gives either algorithm its compiled class.
"""

from __future__ import annotations

import warnings
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.utils import explained_variance

# Indices of the statistics a minibatch step returns (one row per minibatch).
_PG_LOSS, _VALUE_LOSS, _ENTROPY_LOSS, _CLIP_FRACTION, _APPROX_KL = range(5)

# Compiling the step takes about 50 s here the first time (6 s from torch's on-disk cache), and
# then saves about 2.8 ms per minibatch of 64 with Table 2, 0.9 s per 2048 steps: it pays after
# some 120k steps. ``covrl train`` compiles by default when at least this many steps are left.
COMPILE_MIN_STEPS = 300_000


def worth_compiling(steps_to_go: int) -> bool:
    """Whether a run with ``steps_to_go`` steps left gains from compiling (``covrl train``'s default)."""
    return steps_to_go >= COMPILE_MIN_STEPS


def policy_outputs(policy: Any, observations: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """SB3's ``policy.evaluate_actions`` for a discrete action space and a flattening extractor.

    :return: ``(log_prob, entropy, values)`` of ``actions``, each ``(batch,)``.
    """
    features = observations.flatten(1)  # SB3's FlattenExtractor, after preprocess_obs of a Box
    if policy.share_features_extractor:
        latent_pi, latent_vf = policy.mlp_extractor(features)
    else:
        latent_pi = policy.mlp_extractor.forward_actor(features)
        latent_vf = policy.mlp_extractor.forward_critic(features)
    logits = policy.action_net(latent_pi)
    values = policy.value_net(latent_vf).flatten()
    # torch's Categorical(logits=...): normalized logits, log_prob by index, entropy over probabilities.
    log_probs = logits - logits.logsumexp(dim=-1, keepdim=True)
    log_prob = log_probs.gather(1, actions[:, None]).squeeze(1)
    entropy = -(log_probs.clamp(min=torch.finfo(log_probs.dtype).min) * log_probs.softmax(dim=-1)).sum(-1)
    return log_prob, entropy, values


def clip_coefficient(gradients: list[torch.Tensor], max_grad_norm: torch.Tensor) -> torch.Tensor:
    """The factor ``torch.nn.utils.clip_grad_norm_`` scales the gradients by: the norm of the
    per-tensor norms, one coefficient clamped at 1."""
    total_norm = torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g, 2.0) for g in gradients]), 2.0)
    return torch.clamp(max_grad_norm / (total_norm + 1e-6), max=1.0)


def ppo_minibatch_loss(
    policy: Any,
    observations: torch.Tensor,
    actions: torch.Tensor,
    old_values: torch.Tensor,
    old_log_prob: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    coefficients: torch.Tensor,
    normalize_advantage: bool,
    clip_values: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """
    SB3's PPO loss of one minibatch, for a discrete action space and a flattening extractor.

    :param policy: an SB3 ``ActorCriticPolicy``.
    :param observations: ``(batch, *obs_shape)`` float observations.
    :param actions: ``(batch,)`` long actions.
    :param old_values: ``(batch,)`` values at collection time.
    :param old_log_prob: ``(batch,)`` log-probabilities at collection time.
    :param advantages: ``(batch,)`` advantages.
    :param returns: ``(batch,)`` returns (the value targets).
    :param coefficients: ``[clip_range, clip_range_vf, ent_coef, vf_coef]`` as a tensor (so that
        a schedule does not recompile); ``clip_range_vf`` is read only with ``clip_values``.
    :param normalize_advantage: normalize the advantages within the minibatch.
    :param clip_values: clip the value change by ``clip_range_vf``.
    :return: the loss, and the detached statistics ``[policy gradient loss, value loss,
        entropy loss, clip fraction, approximate KL]``.
    """
    clip_range, clip_range_vf, ent_coef, vf_coef = coefficients.unbind()
    log_prob, entropy, values = policy_outputs(policy, observations, actions)
    if normalize_advantage:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    ratio = torch.exp(log_prob - old_log_prob)
    policy_loss = -torch.min(advantages * ratio, advantages * torch.clamp(ratio, 1 - clip_range, 1 + clip_range)).mean()
    if clip_values:
        values = old_values + torch.clamp(values - old_values, -clip_range_vf, clip_range_vf)
    value_loss = F.mse_loss(returns, values)
    entropy_loss = -torch.mean(entropy)
    loss = policy_loss + ent_coef * entropy_loss + vf_coef * value_loss
    with torch.no_grad():
        log_ratio = log_prob - old_log_prob
        approx_kl = torch.mean((torch.exp(log_ratio) - 1) - log_ratio)
        clip_fraction = torch.mean((torch.abs(ratio - 1) > clip_range).float())
        stats = torch.stack([policy_loss, value_loss, entropy_loss, clip_fraction, approx_kl])
    return loss, stats


class PolicyLoss(torch.nn.Module):
    """A loss of the policy as a module, so that ``torch.func.functional_call`` can swap its parameters.

    :param policy: the SB3 policy (its parameters are ``policy.<name>``).
    :param loss: the loss function, called as ``loss(policy, *args)``.
    """

    def __init__(self, policy: torch.nn.Module, loss: Callable[..., tuple[torch.Tensor, torch.Tensor]]) -> None:
        super().__init__()
        self.policy = policy
        self.loss = loss

    def forward(self, *args: Any) -> tuple[torch.Tensor, torch.Tensor]:
        return self.loss(self.policy, *args)


def ppo_minibatch_step(
    loss_module: PolicyLoss,
    params: dict[str, torch.Tensor],
    adam: tuple[list[torch.Tensor], list[torch.Tensor], list[torch.Tensor]],
    hyper: torch.Tensor,
    minibatch: tuple[torch.Tensor, ...],
    coefficients: torch.Tensor,
    normalize_advantage: bool,
    clip_values: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """
    One SB3 PPO minibatch step: the loss, its gradient, norm clipping and Adam, in place.

    :param loss_module: the policy's :class:`PolicyLoss` of :func:`ppo_minibatch_loss`.
    :param params: the policy's parameters by name (``policy.<name>``), detached: updated in place.
    :param adam: Adam's state of each parameter in ``params``' order, ``(steps, exp_avg,
        exp_avg_sq)``: updated in place.
    :param hyper: ``[lr, beta1, beta2, eps, max_grad_norm, kl_limit]``; a minibatch whose
        approximate KL exceeds ``kl_limit`` (1.5 ``target_kl``, or infinity) changes nothing.
    :param minibatch: ``(observations, actions, old_values, old_log_prob, advantages, returns)``.
    :param coefficients: see :func:`ppo_minibatch_loss`.
    :return: the loss (detached) and the statistics of :func:`ppo_minibatch_loss`.
    """
    lr, beta1, beta2, eps, max_grad_norm, kl_limit = hyper.unbind()

    def loss_of(p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        loss, stats = torch.func.functional_call(loss_module, p, (*minibatch, coefficients, normalize_advantage, clip_values))
        return loss, (loss.detach(), stats)

    grads, (loss, stats) = torch.func.grad(loss_of, has_aux=True)(params)
    gradients = [grads[name] for name in params]
    clip = clip_coefficient(gradients, max_grad_norm)
    update = stats[_APPROX_KL] <= kl_limit  # SB3 stops before the optimizer step of such a minibatch
    steps, exp_avgs, exp_avg_sqs = adam
    for param, grad, step, exp_avg, exp_avg_sq in zip(params.values(), gradients, steps, exp_avgs, exp_avg_sqs):
        # torch.optim.Adam (amsgrad, weight decay and maximize off), each write kept only with ``update``.
        grad = grad * clip
        new_step = step + 1
        new_exp_avg = exp_avg.lerp(grad, 1 - beta1)
        new_exp_avg_sq = exp_avg_sq * beta2 + (1 - beta2) * grad * grad
        bias_correction1 = 1 - beta1**new_step
        bias_correction2_sqrt = (1 - beta2**new_step).sqrt()
        denom = new_exp_avg_sq.sqrt() / bias_correction2_sqrt + eps
        new_param = param - (lr / bias_correction1) * new_exp_avg / denom
        step.copy_(torch.where(update, new_step, step))
        exp_avg.copy_(torch.where(update, new_exp_avg, exp_avg))
        exp_avg_sq.copy_(torch.where(update, new_exp_avg_sq, exp_avg_sq))
        param.copy_(torch.where(update, new_param, param))
    return loss, stats


_compiled_steps: dict[Callable[..., Any], Callable[..., Any]] = {}
_BACKEND = "inductor"  # torch.compile's; the tests check some branches with "aot_eager" (the same graph, not code-generated)


def compiled(step: Callable[..., Any]) -> Callable[..., Any]:
    """``step`` compiled by ``torch.compile`` (once per process; its graph serves every policy of the same shapes)."""
    if step not in _compiled_steps:
        _compiled_steps[step] = torch.compile(step, dynamic=False, backend=_BACKEND)
    return _compiled_steps[step]


_cannot_compile = False  # torch.compile failed in this process: SB3's train() from then on


class CompiledUpdate:
    """What the compiled updates share: the ``compile_update`` switch and the set-ups they cover.

    ``compile_update`` (default True) turns the compiled update off per model; set-ups it does not
    cover use SB3's own ``train()`` (see the module's docstring).
    """

    compile_update: bool = True

    def _compilable(self, optimizer_class: type) -> bool:
        """Whether compiling is on and the model is a covered set-up with a ``optimizer_class`` optimizer."""
        model: Any = self
        optimizer = model.policy.optimizer
        group = optimizer.param_groups[0] if len(optimizer.param_groups) == 1 else {}
        return (
            self.compile_update
            and not _cannot_compile
            and isinstance(model.action_space, spaces.Discrete)
            and isinstance(model.observation_space, spaces.Box)
            and isinstance(model.policy.features_extractor, FlattenExtractor)
            and type(optimizer) is optimizer_class
            and len(group.get("params", ())) == len(list(model.policy.parameters()))
            and not group.get("maximize") and group.get("weight_decay") == 0
            and not group.get("capturable") and not group.get("differentiable")
        )  # fmt: skip

    def compiles_update(self) -> bool:
        """Whether :meth:`train` runs the compiled update for this model (else SB3's own ``train()``)."""
        raise NotImplementedError

    def train(self) -> None:
        """One update on the rollout buffer: SB3's ``train()``, compiled where :meth:`compiles_update` allows."""
        if not self.compiles_update():
            return super().train()  # type: ignore[misc]
        model: Any = self
        # What every SB3 train() does first: training mode on, the learning rate of this progress.
        model.policy.set_training_mode(True)
        model._update_learning_rate(model.policy.optimizer)
        self._compiled_train(model.policy, model.policy.optimizer)

    def _compiled_train(self, policy: Any, optimizer: torch.optim.Optimizer) -> None:
        """The compiled update (after SB3's first steps); may fall back to ``super().train()``."""
        raise NotImplementedError


def float_tensor(values: list[float], device: torch.device) -> torch.Tensor:
    """``values`` as one float32 tensor (hyperparameters passed to a compiled step, so that a schedule does not recompile)."""
    return torch.tensor(values, dtype=torch.float32, device=device)


class CompiledPPOUpdate(CompiledUpdate):
    """Mixin for SB3's ``PPO`` (before it in the bases): ``train()`` with the compiled minibatch step."""

    def compiles_update(self) -> bool:
        """Whether :meth:`train` runs the compiled step for this model (else SB3's own ``train()``)."""
        model: Any = self
        return (
            isinstance(self, PPO) and self._compilable(torch.optim.Adam)
            and not model.policy.optimizer.param_groups[0].get("amsgrad")
        )  # fmt: skip

    def _compiled_train(self, policy: Any, optimizer: torch.optim.Optimizer) -> None:
        """One PPO update on the rollout buffer: SB3's ``PPO.train()``, each minibatch step compiled."""
        model: Any = self
        progress = model._current_progress_remaining
        clip_range = model.clip_range(progress)
        clip_range_vf = model.clip_range_vf(progress) if model.clip_range_vf is not None else None
        group = optimizer.param_groups[0]
        kl_limit = float("inf") if model.target_kl is None else 1.5 * model.target_kl
        hyper = float_tensor([group["lr"], *group["betas"], group["eps"], model.max_grad_norm, kl_limit], model.device)
        coefficients = float_tensor([clip_range, clip_range_vf or 0.0, model.ent_coef, model.vf_coef], model.device)
        loss_module = PolicyLoss(policy, ppo_minibatch_loss)
        params = {f"policy.{name}": p.detach() for name, p in policy.named_parameters()}
        adam = optimizer_state(optimizer, list(policy.parameters()), ("exp_avg", "exp_avg_sq"))
        random_state = np.random.get_state()
        data = buffer_tensors(model.rollout_buffer, model.device)
        size = data[0].shape[0]
        batch_size = model.batch_size or size
        stats: list[torch.Tensor] = []
        loss, epoch_start = None, 0
        continue_training = True
        for epoch in range(model.n_epochs):
            epoch_start = len(stats)  # SB3 logs the approximate KL of the last epoch only
            order = torch.as_tensor(np.random.permutation(size), device=model.device)  # as RolloutBuffer.get draws it
            for start in range(0, size, batch_size):
                index = order[start : start + batch_size]
                normalize = model.normalize_advantage and len(index) > 1
                minibatch = tuple(tensor[index] for tensor in data)
                arguments = (loss_module, params, adam, hyper, minibatch, coefficients, normalize, clip_range_vf is not None)
                try:
                    loss, minibatch_stats = compiled(ppo_minibatch_step)(*arguments)
                except Exception as exc:  # torch.compile's backends raise their own types
                    if stats:  # only the first step compiles: a later failure is not this machine's
                        raise
                    give_up_compiling(exc, "PPO")
                    np.random.set_state(random_state)  # nothing changed: SB3's update from the start
                    return super().train()  # type: ignore[misc]
                stats.append(minibatch_stats)
                if model.target_kl is not None:
                    approx_kl = minibatch_stats[_APPROX_KL].item()
                    if approx_kl > kl_limit:  # the step left everything as it was
                        continue_training = False
                        if model.verbose >= 1:
                            print(f"Early stopping at step {epoch} due to reaching max kl: {approx_kl:.2f}")
                        break
            model._n_updates += 1
            if not continue_training:
                break
        table = torch.stack(stats).cpu().numpy()
        _log(model, table, table[epoch_start:, _APPROX_KL], loss, clip_range, clip_range_vf)


def optimizer_state(optimizer: torch.optim.Optimizer, params: list[torch.Tensor], moments: tuple[str, ...]) -> tuple[list[torch.Tensor], ...]:
    """``(steps, *moments)`` of the optimizer's state, one list entry per parameter, created as
    torch's Adam and RMSprop create them when empty (``_init_group``: a float32 step counter and
    zero tensors shaped like the parameter).

    :param moments: the state's tensors besides ``step``, e.g. ``("exp_avg", "exp_avg_sq")`` for Adam
        or ``("square_avg",)`` for RMSprop.
    """
    for p in params:
        state = optimizer.state[p]
        if not state:
            state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
            for key in moments:
                state[key] = torch.zeros_like(p, memory_format=torch.preserve_format)
    return tuple([optimizer.state[p][key] for p in params] for key in ("step", *moments))


def buffer_tensors(buffer: Any, device: torch.device) -> list[torch.Tensor]:
    """The rollout buffer as flat tensors ``[observations, actions, values, log_probs, advantages,
    returns]``, flattened in place first when ``RolloutBuffer.get`` has not done so yet."""
    if not buffer.generator_ready:
        for name in ("observations", "actions", "values", "log_probs", "advantages", "returns"):
            setattr(buffer, name, buffer.swap_and_flatten(getattr(buffer, name)))
        buffer.generator_ready = True
    return [
        torch.as_tensor(buffer.observations, device=device),
        torch.as_tensor(buffer.actions, device=device).long().flatten(),
        *(torch.as_tensor(getattr(buffer, name), device=device).flatten()
          for name in ("values", "log_probs", "advantages", "returns")),
    ]  # fmt: skip


def give_up_compiling(exc: Exception, algo: str) -> None:
    """Say once that this process cannot compile ``algo``'s update, and use SB3's updates from now on."""
    global _cannot_compile
    _cannot_compile = True
    lines = str(exc).strip().splitlines()
    warnings.warn(
        f"torch.compile could not compile {algo}'s update ({lines[0] if lines else type(exc).__name__}); SB3's own "
        "update runs instead, the same update about 3x slower. Install a C++ compiler (apt-get install g++) to "
        "compile it, or pass --no-compile to silence this.",
        RuntimeWarning,
        stacklevel=3,
    )


def _log(model: Any, stats: np.ndarray, approx_kls: np.ndarray, loss: torch.Tensor | None,
         clip_range: float, clip_range_vf: float | None) -> None:  # fmt: skip
    """SB3's ``train/`` records of a PPO update."""
    buffer = model.rollout_buffer
    model.logger.record("train/entropy_loss", float(np.mean(stats[:, _ENTROPY_LOSS])))
    model.logger.record("train/policy_gradient_loss", float(np.mean(stats[:, _PG_LOSS])))
    model.logger.record("train/value_loss", float(np.mean(stats[:, _VALUE_LOSS])))
    model.logger.record("train/approx_kl", float(np.mean(approx_kls)))
    model.logger.record("train/clip_fraction", float(np.mean(stats[:, _CLIP_FRACTION])))
    model.logger.record("train/loss", loss.item() if loss is not None else float("nan"))
    model.logger.record("train/explained_variance", explained_variance(buffer.values.flatten(), buffer.returns.flatten()))
    model.logger.record("train/n_updates", model._n_updates, exclude="tensorboard")
    model.logger.record("train/clip_range", clip_range)
    if clip_range_vf is not None:
        model.logger.record("train/clip_range_vf", clip_range_vf)


_COMPILED_CLASSES: dict[type, type] = {}


def compiled_update_class(cls: type) -> type:
    """
    ``cls`` with a compiled ``train()`` (its models save and load as ``cls``'s): PPO's
    :class:`CompiledPPOUpdate`, or A2C's :class:`~covrl.trainer.compiled_a2c_update.CompiledA2CUpdate`.

    :param cls: SB3's ``PPO`` or ``A2C``, or a subclass (e.g. :class:`~covrl.trainer.overlap.OverlappedPPO`).
    :raises ValueError: for another algorithm (MaskablePPO keeps its own update).
    """
    from stable_baselines3 import A2C

    from covrl.trainer.compiled_a2c_update import CompiledA2CUpdate

    if issubclass(cls, CompiledUpdate):
        return cls
    if issubclass(cls, PPO):
        mixin: type = CompiledPPOUpdate
    elif issubclass(cls, A2C):
        mixin = CompiledA2CUpdate
    else:
        raise ValueError(f"only PPO's and A2C's updates are compiled: {cls.__name__} is neither")
    if cls not in _COMPILED_CLASSES:
        _COMPILED_CLASSES[cls] = type(f"Compiled{cls.__name__}", (mixin, cls), {"__doc__": cls.__doc__})
    return _COMPILED_CLASSES[cls]
