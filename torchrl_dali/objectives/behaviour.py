"""Behaviour learning in imagination: TorchRL's DreamerV3 actor loss with a fixed context.

:class:`DALIActorLoss` *is* a :class:`~torchrl.objectives.DreamerV3ActorLoss` (return
normalisation, TD(λ), discount weights, REINFORCE / reparameterisation, entropy bonus, output keys)
with one method replaced: the imagination. Instead of :class:`~torchrl.envs.model_based.DreamerEnv`
(several TensorDict operations per step) it is one tensor loop that holds the start state's ``ĉ``
(detached) fixed over the horizon for the prior, heads, actor and critic of deep variants
(Algorithms 3 / 4; the prior alone for ``shallow_input="recurrence"``), draws the actor's and the
prior's samples in ``DreamerEnv.rollout``'s order, and computes the rewards and continuations of all
imagined states in one batched call. For Dreamer-DR it is TorchRL's loss exactly (tests/test_agent.py).
The value loss is TorchRL's :class:`~torchrl.objectives.DreamerV3ValueLoss` as it is.

Gradients: the world model is held out (``hold_out_net``), the start states and ``ĉ`` are detached,
and the critic is held out inside the actor loss: the actor loss trains the actor only, the value
loss the critic only.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.distributions.utils import has_analytic_entropy, rsample_and_log_prob
from torchrl.objectives import DreamerV3ActorLoss
from torchrl.objectives.utils import hold_out_net

from torchrl_dali.modules.actor_critic import _at_least_float32
from torchrl_dali.modules.contextual_rssm import prior_input
from torchrl_dali.modules.fused_rollout import FusedPrior
from torchrl_dali.modules.world_model import ContextWorldModel

__all__ = ["DALIActorLoss", "Imagination"]


def _match_trailing_dim(source: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    # As torchrl.objectives.dreamer_v3._match_trailing_dim (private there).
    if source.ndim == reference.ndim:
        return source
    if source.ndim == reference.ndim - 1:
        return source.unsqueeze(-1)
    if source.ndim == reference.ndim + 1:
        return source.sum(-1, keepdim=True)
    raise ValueError(f"cannot align shape {tuple(source.shape)} to {tuple(reference.shape)}")


class Imagination(nn.Module):
    """The world model's imagination pieces (prior, reward, continue) as one module to hold out.

    Args:
        world_model: the :class:`ContextWorldModel`.
        use_continuation: predict continuation probabilities (``sigmoid`` of the continue head).

    Examples:
        >>> import torch
        >>> wm = ContextWorldModel((3,), 1, size="tiny")
        >>> im = Imagination(wm)
        >>> reward, cont = im.reward_and_continuation(torch.zeros(2, 5, wm.size.state_dim), torch.zeros(2, 5, 64))
        >>> reward.shape, cont.shape
        (torch.Size([2, 5, 1]), torch.Size([2, 5, 1]))
    """

    def __init__(self, world_model: ContextWorldModel, use_continuation: bool = True):
        super().__init__()
        self.prior = world_model.nets.prior
        self.reward = world_model.nets.reward
        self.reward_decoder = world_model.nets.reward_decoder
        self.cont = world_model.nets.cont
        self.deep = world_model.deep
        self.recurrent_context = world_model.context_in_recurrence
        self.use_continuation = use_continuation
        self.__dict__["_world_model"] = world_model  # for its rollout_backend (not a second registration)
        self._step_fn = None

    def transition(self):
        """The prior network to imagine with: TorchRL's, or its :class:`FusedPrior` (``rollout_backend="fused"``)."""
        return FusedPrior(self.prior) if self._world_model.rollout_backend == "fused" else self.prior

    def step(self, state, belief, action, context=None, prior=None):
        """One imagined step: a prior sample ``(z', h')`` (of ``prior``, by default the world model's)."""
        prior = self.prior if prior is None else prior
        if self.recurrent_context:
            _, state, belief = prior(state, belief, prior_input(action, context))
        else:
            _, state, belief = prior(state, belief, action)
        return state, belief

    def _inputs(self, state, belief, context):
        return (state, belief, context) if self.deep else (state, belief)

    def reward_and_continuation(self, state, belief, context=None):
        """The decoded reward and the continuation probability of model states ``[..., ·]``."""
        inputs = self._inputs(state, belief, context)
        reward = self.reward_decoder(_at_least_float32(self.reward(*inputs)))
        cont = torch.sigmoid(_at_least_float32(self.cont(*inputs))) if self.use_continuation else None
        return reward, cont


class DALIActorLoss(DreamerV3ActorLoss):
    """TorchRL's DreamerV3 actor loss, imagining with a tensor loop and a fixed context.

    Args:
        actor_model: the probabilistic actor.
        value_model: the critic (held out here; trained by the value loss).
        world_model: the :class:`ContextWorldModel` whose prior, reward and continue heads imagine.
        imagination_horizon: the horizon ``H`` (DreamerV3: 15).
        use_continuation: weight returns by the predicted continuation (DreamerV3: yes).
        imagination_starts: ``None`` (DreamerV3) imagines from every posterior state of the sample, ``n``
            from a random subset of ``n`` (drawn anew at each call; the cost is about proportional).
        **kwargs: :class:`~torchrl.objectives.DreamerV3ActorLoss` keywords.

    Call :meth:`make_value_estimator` (TD(λ)) before use, as for TorchRL's loss.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives.utils import ValueEstimators
        >>> from torchrl_dali.modules.actor_critic import make_actor, make_critic
        >>> wm = ContextWorldModel((3,), 1, size="tiny", integration="deep", context_dim=2)
        >>> f = wm.size.feature_dim + 2
        >>> actor = make_actor(f, 1, hidden=8, layers=1, context_key="context_embedding")
        >>> critic = make_critic(f, hidden=8, layers=1, context_key="context_embedding")
        >>> loss = DALIActorLoss(actor, critic, wm, imagination_horizon=4)
        >>> loss.make_value_estimator(ValueEstimators.TDLambda, gamma=0.99, lmbda=0.95)
        >>> start = TensorDict({"state": torch.zeros(6, wm.size.state_dim), "belief": torch.zeros(6, 64),
        ...                     "context_embedding": torch.randn(6, 2)}, [6])
        >>> losses, imagined = loss(start)
        >>> imagined.shape, imagined["context_embedding"].shape
        (torch.Size([6, 4]), torch.Size([6, 4, 2]))
    """

    @dataclass
    class _AcceptedKeys(DreamerV3ActorLoss._AcceptedKeys):
        """TorchRL's keys, plus ``context_embedding`` (the fixed context of deep variants)."""

        context_embedding: NestedKey = "context_embedding"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        actor_model: TensorDictModuleBase,
        value_model: TensorDictModuleBase,
        world_model: ContextWorldModel,
        *,
        imagination_horizon: int = 15,
        use_continuation: bool = True,
        imagination_starts: int | None = None,
        **kwargs,
    ):
        if imagination_starts is not None and (
            isinstance(imagination_starts, bool) or not isinstance(imagination_starts, int) or imagination_starts < 1
        ):
            raise ValueError(f"imagination_starts must be None or a positive integer, got {imagination_starts!r}")
        imagination = Imagination(world_model, use_continuation)
        super().__init__(actor_model, value_model, imagination, imagination_horizon=imagination_horizon, **kwargs)
        self.deep = world_model.deep
        self.recurrent_context = world_model.context_in_recurrence
        self.use_continuation = use_continuation
        self.imagination_starts = imagination_starts
        self._step_fn = None
        if world_model.integration != "none":
            self.set_keys(context_embedding=world_model.context_key)

    @property
    def imagination(self) -> Imagination:
        return self.model_based_env

    def start_states(self, world_model_output: TensorDictBase) -> TensorDictBase:
        """The flat, detached posterior states of a world-model pass (or :attr:`imagination_starts` of them)."""
        keys = self.tensor_keys
        selected = [("next", keys.state), ("next", keys.belief)]
        if self.recurrent_context:
            selected.append(("next", keys.context_embedding))
        start = world_model_output.select(*selected).get("next").detach().reshape(-1)
        count = self.imagination_starts
        if count is not None and count < start.numel():
            index = torch.randperm(start.numel(), device=start.device)[:count]
            start = start[index]
        return start

    def _imagine_step(self, state, belief, context, prior=None):
        """One imagined step: the actor's sample at ``(z, h[, c])``, then the prior's ``(z', h')``."""
        keys = self.tensor_keys
        step = TensorDict({keys.state: state, keys.belief: belief}, state.shape[:-1])
        if context is not None:
            step.set(keys.context_embedding, context)
        step = self.actor_model(step)
        state, belief = self.imagination.step(state, belief, step.get(keys.action), context, prior)
        return step, state, belief

    def compile_imagination(self, **compile_kwargs) -> None:
        """Compiles one imagination step (actor + prior; ``dynamic=False`` by default): its draws differ from eager."""
        compile_kwargs.setdefault("dynamic", False)
        self._step_fn = torch.compile(self._imagine_step, **compile_kwargs)

    def imagine(self, start: TensorDictBase) -> TensorDictBase:
        """Imagined trajectories ``[*N, H]`` from start states ``[*N]`` (keys as ``DreamerEnv.rollout``'s)."""
        keys = self.tensor_keys
        state = start.get(keys.state).detach()
        belief = start.get(keys.belief).detach()
        context = None
        if self.recurrent_context:
            context = start.get(keys.context_embedding, None)
            if context is None:
                raise KeyError(
                    f"{type(self).__name__}: a world model whose recurrence reads the context imagines with a "
                    f"fixed context {keys.context_embedding!r}, which is missing from the start states"
                )
            context = context.detach()
        steps, states, beliefs = [], [state], [belief]
        step_fn = self._step_fn or self._imagine_step
        with hold_out_net(self.imagination), set_exploration_type(ExplorationType.RANDOM):
            prior = self.imagination.transition()
            for _ in range(self.imagination_horizon):
                step, state, belief = step_fn(state, belief, context, prior)
                steps.append(step)
                states.append(state)
                beliefs.append(belief)
            all_states = torch.stack(states, -2)  # s_0 .. s_H
            all_beliefs = torch.stack(beliefs, -2)
            all_context = None
            if context is not None:
                all_context = context.unsqueeze(-2).expand(*context.shape[:-1], self.imagination_horizon + 1, -1)
            reward, cont = self.imagination.reward_and_continuation(all_states, all_beliefs, all_context)
        batch = (*start.batch_size, self.imagination_horizon)
        imagined = torch.stack(steps, len(start.batch_size))
        false = torch.zeros(*batch, 1, dtype=torch.bool, device=state.device)
        nxt = TensorDict(
            {
                keys.state: all_states[..., 1:, :],
                keys.belief: all_beliefs[..., 1:, :],
                keys.reward: reward[..., 1:, :],
                keys.done: false,
                keys.terminated: false,
            },
            batch,
        )
        if all_context is not None:
            nxt.set(keys.context_embedding, all_context[..., 1:, :])
        imagined.set("next", nxt)
        imagined.set(keys.done, false.clone())
        imagined.set(keys.terminated, false.clone())
        if cont is not None:
            imagined.set(keys.continuation, cont[..., :-1, :])
            imagined.set(("next", keys.continuation), cont[..., 1:, :])
        return imagined

    def forward(self, tensordict: TensorDictBase) -> tuple[TensorDictBase, TensorDictBase]:
        # As DreamerV3ActorLoss.forward, with self.imagine() in place of DreamerEnv.rollout.
        keys = self.tensor_keys
        fake_data = self.imagine(tensordict)
        next_tensordict = fake_data.get("next").select(*self.value_model.in_keys, strict=False)
        with hold_out_net(self.value_model):
            next_tensordict = self.value_model(next_tensordict)
        next_value = next_tensordict.get(keys.value)
        reward = fake_data.get(("next", keys.reward))
        continuation = fake_data.get(("next", keys.continuation), None)
        root_continuation = fake_data.get(keys.continuation, None)
        lambda_target = self.lambda_target(reward, next_value, continuation)
        fake_data.set("lambda_target", lambda_target)

        if not self.discount_loss:
            discount = torch.ones_like(lambda_target)
        else:
            gamma = self.value_estimator.gamma.to(lambda_target.device)
            continuations = root_continuation if continuation is not None else torch.ones_like(lambda_target)
            discount = torch.cat([continuations[..., :1, :], gamma * continuations[..., 1:, :]], dim=-2).cumprod(dim=-2)
        discount = discount.detach()
        fake_data.set(keys.discount_weight, discount)

        if self.use_reinforce or self.entropy_bonus > 0:
            actor_inputs = fake_data.select(*self.actor_model.in_keys, strict=False).detach()
            policy_distribution = self.actor_model.get_dist(actor_inputs)
        if self.use_reinforce:
            action = fake_data.get(keys.action).detach()
            log_prob = _match_trailing_dim(policy_distribution.log_prob(action), lambda_target)
            with hold_out_net(self.value_model):
                baseline_td = fake_data.select(*self.value_model.in_keys, strict=False)
                self.value_model(baseline_td)
            baseline = baseline_td.get(keys.value)
            advantage = (lambda_target - baseline).detach()
            return_scale = self._return_scale(lambda_target)
            actor_loss = -(discount * log_prob * advantage / return_scale).mean()
        else:
            return_scale = self._return_scale(lambda_target)
            actor_loss = -(discount * lambda_target / return_scale).mean()
        if self.entropy_bonus > 0:
            if has_analytic_entropy(policy_distribution):
                entropy = policy_distribution.entropy()
            else:
                _, entropy_log_prob = rsample_and_log_prob(policy_distribution)
                entropy = -entropy_log_prob
            entropy = (discount * _match_trailing_dim(entropy, discount)).mean()
            actor_loss = actor_loss - self.entropy_bonus * entropy
        else:
            entropy = actor_loss.new_zeros(())
        losses = TensorDict(
            {
                "loss_actor": actor_loss,
                "actor_entropy": entropy.detach(),
                "return_low": self.return_low.detach().clone(),
                "return_high": self.return_high.detach().clone(),
                "return_scale": return_scale.detach().clone(),
                "continuation_mean": (
                    continuation.mean().detach()
                    if continuation is not None
                    else torch.ones((), device=actor_loss.device)
                ),
            },
            [],
        )
        return losses, fake_data.data
