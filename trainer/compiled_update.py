"""PPO's update with its minibatch loss compiled by ``torch.compile``: the same update, fewer operations.

With the paper's Table 2 (batch 64, 10 epochs, 64-64 networks) SB3's ``PPO.train()`` takes 320
minibatch steps per rollout of 2048, each a few dozen operations on tensors of 64 rows, and
the time goes to torch's per-operation overhead (about 12 us for a 64 x 11 ``Linear``), not to
arithmetic. :class:`CompiledPPOUpdate` runs the same update with two changes of *how*, none of
*what*:

- the minibatch's forward pass and loss (SB3's ``evaluate_actions``, the clipped surrogate, the
  value and entropy terms, the logged statistics) are one function compiled by ``torch.compile``,
  so the forward and the backward pass each run as a few fused kernels;
- the rollout buffer becomes tensors once per update, and each minibatch is an index into them,
  instead of six numpy-to-torch copies per minibatch.

The minibatches are SB3's: one ``np.random.permutation`` per epoch, drawn where SB3 draws it,
split in order; the buffer is flattened in place as SB3's ``RolloutBuffer.get`` does. Gradient
clipping, the optimizer step, the learning-rate and clip-range schedules, ``target_kl``'s early
stop and the logged values are SB3's. So from the same parameters and buffer the update gives
the same parameters within float rounding (``tests/test_compiled_update.py``), and the random
generators end in the same state.

Only set-ups whose loss this module writes out are compiled: a discrete action space and SB3's
flattening feature extractor (covrl's observations). Anything else (another action space, a
feature extractor such as ``frontier_distance``, MaskablePPO) runs SB3's own ``train()``. When
``torch.compile`` cannot run here (it needs a C++ compiler), the first update says so in a
warning and the same loss runs eagerly, still without the per-minibatch copies.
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

# Indices of the statistics the loss returns beside it (one row per minibatch).
_PG_LOSS, _VALUE_LOSS, _ENTROPY_LOSS, _CLIP_FRACTION, _APPROX_KL = range(5)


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
        a schedule does not recompile the function); ``clip_range_vf`` is read only with ``clip_values``.
    :param normalize_advantage: normalize the advantages within the minibatch.
    :param clip_values: clip the value change by ``clip_range_vf``.
    :return: the loss, and the detached statistics ``[policy gradient loss, value loss,
        entropy loss, clip fraction, approximate KL]``.
    """
    clip_range, clip_range_vf, ent_coef, vf_coef = coefficients.unbind()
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


_compiled_loss: Callable[..., tuple[torch.Tensor, torch.Tensor]] | None = None


def _loss_function() -> Callable[..., tuple[torch.Tensor, torch.Tensor]]:
    """The compiled loss (compiled once per process; one graph serves every policy of the same shapes)."""
    global _compiled_loss
    if _compiled_loss is None:
        _compiled_loss = torch.compile(ppo_minibatch_loss, dynamic=False)
    return _compiled_loss


class CompiledPPOUpdate:
    """Mixin for SB3's ``PPO`` (before it in the bases): ``train()`` with the compiled loss.

    ``compile_update`` (default True) turns it off per model; set-ups the compiled loss does not
    cover use SB3's ``train()`` (see the module's docstring).
    """

    compile_update: bool = True

    def compiles_update(self) -> bool:
        """Whether :meth:`train` runs the compiled loss for this model (else SB3's own ``train()``)."""
        policy = self.policy  # type: ignore[attr-defined]
        return (
            self.compile_update
            and isinstance(self, PPO)
            and isinstance(self.action_space, spaces.Discrete)
            and isinstance(policy.features_extractor, FlattenExtractor)
            and isinstance(self.observation_space, spaces.Box)
        )

    def train(self) -> None:
        """One PPO update on the rollout buffer: SB3's ``PPO.train()``, the loss compiled."""
        if not self.compiles_update():
            return super().train()  # type: ignore[misc]
        model: Any = self
        policy = model.policy
        policy.set_training_mode(True)
        model._update_learning_rate(policy.optimizer)
        progress = model._current_progress_remaining
        clip_range = model.clip_range(progress)
        clip_range_vf = model.clip_range_vf(progress) if model.clip_range_vf is not None else None
        coefficients = torch.tensor(
            [clip_range, clip_range_vf or 0.0, model.ent_coef, model.vf_coef], dtype=torch.float32, device=model.device
        )
        data = _buffer_tensors(model.rollout_buffer, model.device)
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
                loss, minibatch_stats = _run_loss(
                    policy, *(tensor[index] for tensor in data), coefficients, normalize, clip_range_vf is not None
                )
                stats.append(minibatch_stats)
                if model.target_kl is not None:
                    approx_kl = minibatch_stats[_APPROX_KL].item()
                    if approx_kl > 1.5 * model.target_kl:
                        continue_training = False
                        if model.verbose >= 1:
                            print(f"Early stopping at step {epoch} due to reaching max kl: {approx_kl:.2f}")
                        break
                policy.optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(policy.parameters(), model.max_grad_norm)
                policy.optimizer.step()
            model._n_updates += 1
            if not continue_training:
                break
        table = torch.stack(stats).cpu().numpy()
        _log(model, table, table[epoch_start:, _APPROX_KL], loss, clip_range, clip_range_vf)


def _buffer_tensors(buffer: Any, device: torch.device) -> list[torch.Tensor]:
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


_eager_fallback = False  # this machine could not compile the loss: run it eagerly
_compiled_once = False


def _run_loss(*args: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """The compiled loss; the eager one, after one warning, when this machine cannot compile it."""
    global _eager_fallback, _compiled_once
    if _eager_fallback:
        return ppo_minibatch_loss(*args)
    if _compiled_once:
        return _loss_function()(*args)
    try:
        result = _loss_function()(*args)
    except Exception as exc:  # torch.compile's backends raise their own types (no C++ compiler, ...)
        _eager_fallback = True
        lines = str(exc).strip().splitlines()
        warnings.warn(
            f"torch.compile could not compile PPO's loss ({lines[0] if lines else type(exc).__name__}); the "
            "update runs eagerly, about 1.5x slower. Install a C++ compiler (apt-get install g++) to compile it, "
            "or pass --no-compile to silence this.",
            RuntimeWarning,
            stacklevel=2,
        )
        return ppo_minibatch_loss(*args)
    _compiled_once = True
    return result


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


# Compiling takes 3-15 s here, once per process; with Table 2 it then saves about 1.5 ms per
# minibatch of 64, 0.5 s per 2048 steps: it pays after some 20k-60k steps. ``covrl train``
# compiles by default when at least this many steps are left to train.
COMPILE_MIN_STEPS = 100_000


def worth_compiling(steps_to_go: int) -> bool:
    """Whether a run with ``steps_to_go`` steps left gains from compiling (``covrl train``'s default)."""
    return steps_to_go >= COMPILE_MIN_STEPS


_COMPILED_CLASSES: dict[type, type] = {}


def compiled_update_class(cls: type) -> type:
    """
    ``cls`` with :class:`CompiledPPOUpdate`'s ``train()`` (its models save and load as ``cls``'s).

    :param cls: SB3's ``PPO`` or a subclass of it (e.g. :class:`~covrl.trainer.overlap.OverlappedPPO`).
    :raises ValueError: for a class that is not a PPO (A2C's update is one step per rollout: nothing to gain).
    """
    if not issubclass(cls, PPO):
        raise ValueError(f"the compiled update is PPO's: {cls.__name__} is not a PPO")
    if issubclass(cls, CompiledPPOUpdate):
        return cls
    if cls not in _COMPILED_CLASSES:
        _COMPILED_CLASSES[cls] = type(f"Compiled{cls.__name__}", (CompiledPPOUpdate, cls), {"__doc__": cls.__doc__})
    return _COMPILED_CLASSES[cls]
