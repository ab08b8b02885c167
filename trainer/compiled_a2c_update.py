"""A2C's update compiled by ``torch.compile``: SB3's ``A2C.train()``, the same update in one kernel call.

With the paper's Table 1 (one environment, ``n_steps`` 5) A2C updates every five steps, on five
samples, and SB3's ``train()`` costs about 2 ms of torch's per-operation overhead: the forward
pass, the loss, the backward pass, gradient clipping and RMSprop, some hundred operations on
tensors of five rows. That is 40% of a 1-environment A2C run's time here (a profile of
``covrl train --algo a2c``). :class:`CompiledA2CUpdate` runs the same update as one compiled
function (the loss by :func:`a2c_loss`, its gradient by ``torch.func.grad``, ``clip_grad_norm_``
and RMSprop's step on the optimizer's own state tensors, in place), with the pieces PPO's
compiled update uses (:mod:`covrl.trainer.compiled_update`).

What stays SB3's and torch's: the buffer is read as ``RolloutBuffer.get`` reads it (its one
``np.random.permutation``, drawn where SB3 draws it, and the samples in that order), the
learning-rate schedule, the loss (``normalize_advantage`` too), the norm clipping, RMSprop's
arithmetic (``alpha``, ``eps`` added to the root, no momentum, not centred) and the logged values.
So from the same parameters and buffer the update gives the same parameters and RMSprop state
within float rounding (``tests/test_compiled_update.py``), and checkpoints are SB3's.

Covered: a discrete action space, SB3's flattening extractor and torch's RMSprop without weight
decay, momentum or centring (SB3's A2C default, ``use_rms_prop``). Anything else runs SB3's own
``train()``, as does every update after ``torch.compile`` failed here, after a warning.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3 import A2C
from stable_baselines3.common.utils import explained_variance

from covrl.trainer.compiled_update import (
    CompiledUpdate,
    PolicyLoss,
    buffer_tensors,
    clip_coefficient,
    compiled,
    float_tensor,
    give_up_compiling,
    optimizer_state,
    policy_outputs,
)

# Indices of the statistics the step returns.
_POLICY_LOSS, _VALUE_LOSS, _ENTROPY_LOSS = range(3)

_ran = False  # the compiled update has run in this process (so compiling works here)


def a2c_loss(
    policy: Any,
    observations: torch.Tensor,
    actions: torch.Tensor,
    advantages: torch.Tensor,
    returns: torch.Tensor,
    coefficients: torch.Tensor,
    normalize_advantage: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """
    SB3's A2C loss of the whole buffer, for a discrete action space and a flattening extractor.

    :param policy: an SB3 ``ActorCriticPolicy``.
    :param observations: ``(batch, *obs_shape)`` float observations.
    :param actions: ``(batch,)`` long actions.
    :param advantages: ``(batch,)`` advantages.
    :param returns: ``(batch,)`` returns (the value targets).
    :param coefficients: ``[ent_coef, vf_coef]`` as a tensor.
    :param normalize_advantage: normalize the advantages over the batch.
    :return: the loss, and the detached statistics ``[policy loss, value loss, entropy loss]``.
    """
    ent_coef, vf_coef = coefficients.unbind()
    log_prob, entropy, values = policy_outputs(policy, observations, actions)
    if normalize_advantage:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    policy_loss = -(advantages * log_prob).mean()
    value_loss = F.mse_loss(returns, values)
    entropy_loss = -torch.mean(entropy)
    loss = policy_loss + ent_coef * entropy_loss + vf_coef * value_loss
    return loss, torch.stack([policy_loss, value_loss, entropy_loss]).detach()


def a2c_step(
    loss_module: PolicyLoss,
    params: dict[str, torch.Tensor],
    rmsprop: tuple[list[torch.Tensor], list[torch.Tensor]],
    hyper: torch.Tensor,
    batch: tuple[torch.Tensor, ...],
    coefficients: torch.Tensor,
    normalize_advantage: bool,
) -> torch.Tensor:
    """
    One SB3 A2C update: the loss, its gradient, norm clipping and RMSprop, in place.

    :param loss_module: the policy's :class:`PolicyLoss` of :func:`a2c_loss`.
    :param params: the policy's parameters by name (``policy.<name>``), detached: updated in place.
    :param rmsprop: RMSprop's state of each parameter in ``params``' order, ``(steps, square_avgs)``:
        updated in place.
    :param hyper: ``[lr, alpha, eps, max_grad_norm]``.
    :param batch: ``(observations, actions, advantages, returns)``.
    :param coefficients: see :func:`a2c_loss`.
    :return: the statistics of :func:`a2c_loss`.
    """
    lr, alpha, eps, max_grad_norm = hyper.unbind()

    def loss_of(p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        loss, stats = torch.func.functional_call(loss_module, p, (*batch, coefficients, normalize_advantage))
        return loss, stats

    grads, stats = torch.func.grad(loss_of, has_aux=True)(params)
    gradients = [grads[name] for name in params]
    clip = clip_coefficient(gradients, max_grad_norm)
    steps, square_avgs = rmsprop
    for param, grad, step, square_avg in zip(params.values(), gradients, steps, square_avgs):
        # torch.optim.RMSprop (not centred, no momentum, weight decay or maximize).
        grad = grad * clip
        new_square_avg = square_avg * alpha + (1 - alpha) * grad * grad
        step.add_(1)
        square_avg.copy_(new_square_avg)
        param.copy_(param - lr * grad / (new_square_avg.sqrt() + eps))
    return stats


class CompiledA2CUpdate(CompiledUpdate):
    """Mixin for SB3's ``A2C`` (before it in the bases): ``train()`` as one compiled function."""

    def compiles_update(self) -> bool:
        """Whether :meth:`train` runs the compiled update for this model (else SB3's own ``train()``)."""
        model: Any = self
        group = model.policy.optimizer.param_groups[0]
        return (
            isinstance(self, A2C) and self._compilable(torch.optim.RMSprop)
            and not group.get("momentum") and not group.get("centered")
        )  # fmt: skip

    def _compiled_train(self, policy: Any, optimizer: torch.optim.Optimizer) -> None:
        """One A2C update on the rollout buffer: SB3's ``A2C.train()``, compiled."""
        model: Any = self
        group = optimizer.param_groups[0]
        hyper = float_tensor([group["lr"], group["alpha"], group["eps"], model.max_grad_norm], model.device)
        coefficients = float_tensor([model.ent_coef, model.vf_coef], model.device)
        buffer = model.rollout_buffer
        random_state = np.random.get_state()
        order = np.random.permutation(buffer.buffer_size * buffer.n_envs)  # as RolloutBuffer.get draws it
        observations, actions, _, _, advantages, returns = buffer_tensors(buffer, model.device)
        index = torch.as_tensor(order, device=model.device)
        batch = (observations[index], actions[index], advantages[index], returns[index])
        params = {f"policy.{name}": p.detach() for name, p in policy.named_parameters()}
        rmsprop = optimizer_state(optimizer, list(policy.parameters()), ("square_avg",))
        arguments = (PolicyLoss(policy, a2c_loss), params, rmsprop, hyper, batch, coefficients, model.normalize_advantage)
        global _ran
        try:
            stats = compiled(a2c_step)(*arguments).cpu().numpy()
        except Exception as exc:  # torch.compile's backends raise their own types
            if _ran:  # it compiled and ran in this process before: a later failure is not this machine's
                raise
            give_up_compiling(exc, "A2C")
            np.random.set_state(random_state)  # nothing changed: SB3's update from the start
            return super().train()  # type: ignore[misc]
        _ran = True
        model._n_updates += 1
        model.logger.record("train/n_updates", model._n_updates, exclude="tensorboard")
        model.logger.record("train/explained_variance", explained_variance(buffer.values.flatten(), buffer.returns.flatten()))
        model.logger.record("train/entropy_loss", float(stats[_ENTROPY_LOSS]))
        model.logger.record("train/policy_loss", float(stats[_POLICY_LOSS]))
        model.logger.record("train/value_loss", float(stats[_VALUE_LOSS]))
