"""The recurrent acting policy of all seven variants (a TensorDictModule for TorchRL collectors).

One step (Algorithms 1-4), the recurrent state carried as TorchRL's DreamerV3 recipe carries it
(``"state"``, ``"belief"``, ``"previous_action"``, reset where ``"is_init"``): the context (DALI
pushes ``[o_t, a_{t-1}]`` into its window ``"context_window"`` and encodes ``ĉ_t``; cRSSM normalises
the ground truth) into ``"context_embedding"``; the filter ``h_t = f(h_{t-1}, z_{t-1}, a_{t-1}[, c_t])``,
``z_t ~ q(h_t, e(o_t)[, c_t])``; the action ``a_t ~ π(z_t, h_t[, c_t])``, clipped; ``z_t, h_t, a_t``
and the window carried to ``("next", ·)``. The window and ``ĉ_t`` are exactly what
:class:`~torchrl_dali.objectives.world_model_loss.DALIWorldModelLoss` recomputes (tests/test_agent.py).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Unbounded
from torchrl.envs.transforms import TensorDictPrimer

from torchrl_dali.modules.context_source import GroundTruthContext, InferredContext
from torchrl_dali.modules.world_model import ContextWorldModel

__all__ = ["ContextPolicy"]


class ContextPolicy(TensorDictModuleBase):
    """Acting policy: context (none / ground truth / inferred), RSSM filter, actor.

    Args:
        world_model: the :class:`ContextWorldModel` (its encoder, prior and posterior are shared).
        actor: the probabilistic actor (reads ``"state"``, ``"belief"`` and, deep, the context key).
        context: ``None``, a :class:`GroundTruthContext` or an :class:`InferredContext`.
        obs_key: observation key.
        context_key: where the context embedding is written.
        window_key: the carried K-step token window (DALI only).
        uniform_key: an optional entry of ``[*B, num_categoricals]`` uniforms that replaces the posterior
            sample's ``torch.rand`` draw (batched evaluation draws each row from its own episode's stream).
        action_low, action_high: clip bounds of the sampled action (``None``: no clipping).

    Raises:
        KeyError: at a call, an input entry is missing; for the recurrent entries
            (``"state"``, ``"belief"``, ``"previous_action"``, the window) the message says
            to call ``agent.prime_env(env)`` (the env was not primed).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_dali.modules.actor_critic import make_actor
        >>> wm = ContextWorldModel((4,), 1, size="tiny")
        >>> actor = make_actor(wm.size.feature_dim, 1, hidden=8, layers=1)
        >>> policy = ContextPolicy(wm, actor)
        >>> td = TensorDict({"observation": torch.randn(2, 4), "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])
        >>> td.update(policy.primer_spec().zero((2,)))  # doctest: +ELLIPSIS
        TensorDict(...)
        >>> policy(td)["next", "belief"].shape
        torch.Size([2, 64])
    """

    def __init__(
        self,
        world_model: ContextWorldModel,
        actor: TensorDictModuleBase,
        context: GroundTruthContext | InferredContext | None = None,
        *,
        obs_key: NestedKey = "observation",
        context_key: NestedKey = "context_embedding",
        window_key: NestedKey = "context_window",
        uniform_key: NestedKey = "posterior_uniform",
        action_low: torch.Tensor | float | None = -1.0,
        action_high: torch.Tensor | float | None = 1.0,
    ):
        super().__init__()
        if (context is None) != (world_model.integration == "none"):
            raise ValueError(
                f"a world model with integration={world_model.integration!r} needs "
                f"{'no' if world_model.integration == 'none' else 'a'} context source, got {context!r}"
            )
        self.world_model = world_model
        self.actor = actor
        self.context = context
        self.obs_key, self.context_key, self.window_key = obs_key, context_key, window_key
        self.uniform_key = uniform_key
        self.inferred = isinstance(context, InferredContext)
        low = torch.as_tensor(action_low) if action_low is not None else None
        high = torch.as_tensor(action_high) if action_high is not None else None
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.in_keys = [obs_key, "is_init", "state", "belief", "previous_action"]
        if self.inferred:
            self.in_keys.append(window_key)
        elif isinstance(context, GroundTruthContext):
            self.in_keys += context.keys()
        self._required = list(self.in_keys)  # checked at every call: a clear error, not a None deep inside
        self.out_keys = ["state", "belief"] + ([context_key] if context is not None else [])
        self.out_keys += list(actor.out_keys) + [("next", "state"), ("next", "belief"), ("next", "previous_action")]
        if self.inferred:
            self.out_keys.append(("next", window_key))

    def primer_spec(self):
        """The recurrent entries a primed env must hold at reset (zeros)."""
        wm = self.world_model
        specs = {
            "state": Unbounded(wm.size.state_dim),
            "belief": Unbounded(wm.size.deter),
            "previous_action": Unbounded(wm.action_dim),
        }
        if self.inferred:
            specs[self.window_key] = Unbounded((self.context.window, self.context.token_dim))
        from torchrl.data import Composite

        return Composite(specs)

    def primer(self) -> TensorDictPrimer:
        """A :class:`~torchrl.envs.transforms.TensorDictPrimer` for the recurrent entries (append it to the env)."""
        return TensorDictPrimer(self.primer_spec(), random=False, default_value=0.0)

    def _missing(self, key: NestedKey) -> KeyError:
        if key in ("state", "belief", "previous_action", self.window_key):
            hint = (
                "it is one of the recurrent entries the env must hold from its reset: call agent.prime_env(env) "
                "(or append policy.primer() to the env) before env.rollout(..., policy) or a collector"
            )
        elif key == "is_init":
            hint = "append torchrl's InitTracker() to the env (make_env does)"
        else:
            hint = "the env must write it (make_env's envs do)"
        return KeyError(f"{type(self).__name__}: the input has no {key!r} entry; {hint}")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        wm = self.world_model
        for key in self._required:
            if tensordict.get(key, None) is None:
                raise self._missing(key)
        observation = tensordict.get(self.obs_key)
        is_init = tensordict.get("is_init")
        state = tensordict.get("state")
        reset = is_init.reshape(*state.shape[:-1], 1).bool()
        state = torch.where(reset, 0, state)
        belief = torch.where(reset, 0, tensordict.get("belief"))
        prev_action = torch.where(reset, 0, tensordict.get("previous_action"))
        embedding = wm.embed(observation)
        context = None
        if self.inferred:
            token_input = embedding.detach() if wm.pixels else observation
            context, window = self.context.online(tensordict.get(self.window_key), token_input, prev_action, reset)
            tensordict.set(("next", self.window_key), window)
        elif self.context is not None:
            context = self.context.read(tensordict)
        if context is not None:
            context = context.detach()
            tensordict.set(self.context_key, context)
        if wm.context_in_recurrence:
            # zeroed at an episode's first step with the action, as in TorchRL's rollout
            # (ContextRSSMRolloutV3); the posterior, the heads and the actor read it unmasked.
            belief = wm.update_belief(state, belief, prev_action, torch.where(reset, 0, context))
        else:
            belief = wm.update_belief(state, belief, prev_action)
        uniform = tensordict.get(self.uniform_key, None)
        _, state = wm.nets.posterior(belief, wm.posterior_input(embedding, context), _uniform=uniform)
        state, belief = state.float(), belief.float()
        tensordict.set("state", state)
        tensordict.set("belief", belief)
        tensordict = self.actor(tensordict)
        action = tensordict.get("action")
        if self.action_low is not None or self.action_high is not None:
            action = action.clamp(self.action_low, self.action_high)
        tensordict.set("action", action)
        tensordict.set(("next", "state"), state)
        tensordict.set(("next", "belief"), belief)
        tensordict.set(("next", "previous_action"), action.float())
        return tensordict
