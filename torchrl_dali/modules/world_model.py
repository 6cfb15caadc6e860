"""The context-conditioned DreamerV3 world model, built from TorchRL's DreamerV3 pieces.

One class covers the seven variants. The context (DALI's ``ĉ``, cRSSM's normalised ground truth,
nothing for Dreamer-DR) is read from ``("next", "context_embedding")``, **detached** where it
enters (world-model losses never train the encoder), and enters

- nowhere (``integration="none"``): TorchRL's DreamerV3 world model as it is;
- the posterior (``"shallow"``): ``q(z_t | h_t, o_t, c_t)``, concatenated to the observation
  embedding; ``shallow_input="recurrence"`` feeds the recurrence instead (the authors' code);
- the recurrence and the heads (``"deep"``): ``h_t = f(h_{t-1}, z_{t-1}, a_{t-1}, c_t)``
  (:class:`~torchrl_dali.modules.contextual_rssm.ContextRSSMPriorV3`, per-step input
  ``"action_context"``) and reward / continue / decoder inputs ``[z_t, h_t, c_t]``.

Key layout (TorchRL's): entry ``t`` holds ``o_t``, ``a_t`` and under ``"next"`` the latent of
``o_{t+1}`` (``"state"``, ``"belief"``, logits, reconstruction, ``"reward"``, ``"continue_pred"``),
hence the context of ``o_{t+1}`` under ``"next"``.
"""

from __future__ import annotations

import functools
from types import SimpleNamespace

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import (
    DreamerV3ImageDecoder,
    DreamerV3ImageEncoder,
    DreamerV3MLP,
    RSSMPosteriorV3,
    RSSMPriorV3,
    RSSMRolloutV3,
    SymExpTwoHot,
)
from torchrl.objectives import symexp, symlog

from torchrl_dali.modules.actor_critic import _at_least_float32
from torchrl_dali.modules.contextual_rssm import ContextRSSMPriorV3, ContextRSSMRolloutV3, prior_input
from torchrl_dali.modules.fused_rollout import fused_rollout, supports_fused_rollout
from torchrl_dali.modules.presets import ModelSize, get_preset
from torchrl_dali.modules.variants import SHALLOW_INPUTS

__all__ = ["ContextWorldModel", "SymlogMLPEncoder", "INTEGRATIONS", "ROLLOUT_BACKENDS", "SHALLOW_INPUTS"]

INTEGRATIONS = ("none", "shallow", "deep")
#: How the posterior rollout runs the recurrence: TorchRL's eager loop, TorchRL's ``compile_rollout("scan")``,
#: or :func:`~torchrl_dali.modules.fused_rollout.fused_rollout` (eager, fewer operators).
ROLLOUT_BACKENDS = ("loop", "scan", "fused")
_CNN_MULTS = (2, 3, 4, 4)


def check_rollout_backend(backend: str, name: str = "rollout_backend") -> None:
    """Raises ``ValueError`` naming ``backend`` and :data:`ROLLOUT_BACKENDS` unless it is one of them."""
    if not isinstance(backend, str) or backend not in ROLLOUT_BACKENDS:
        raise ValueError(f"unknown {name} {backend!r}; allowed values are {list(ROLLOUT_BACKENDS)}")


class SymlogMLPEncoder(nn.Module):
    """DreamerV3's vector encoder: ``MLP(symlog(o))``, the last hidden activation as embedding.

    Examples:
        >>> import torch
        >>> SymlogMLPEncoder(5, hidden=16, layers=2)(torch.randn(3, 5)).shape
        torch.Size([3, 16])
    """

    def __init__(self, obs_dim: int, hidden: int, layers: int, norm_eps: float = 1e-4):
        super().__init__()
        self.mlp = DreamerV3MLP(obs_dim, None, depth=layers, num_cells=hidden, norm_eps=norm_eps)
        self.out_features = hidden

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.mlp(symlog(observation))


def _detach(value: torch.Tensor) -> torch.Tensor:
    return value.detach()


def _detach_and_prior_input(context: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    context = context.detach()
    return context, prior_input(action, context)


def _concat_detached(embedding: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
    return torch.cat([embedding, context.detach().to(embedding.dtype)], -1)


class ContextWorldModel(TensorDictSequential):
    """DreamerV3 world model (TorchRL pieces) with an optional context input.

    A :class:`~tensordict.nn.TensorDictSequential` for :class:`~torchrl.objectives.DreamerV3ModelLoss`
    (``set_keys(pixels=obs_key, reco_pixels=model.reco_key)``); the networks are also plain modules
    under :attr:`nets` (``encoder``, ``prior``, ``posterior``, ``decoder``, ``reward``,
    ``reward_decoder``, ``cont``) for acting and imagination.

    Args:
        obs_shape: ``(D,)`` (symlog-MLP encoder, symexp MLP decoder) or ``(3, H, W)`` (DreamerV3 CNNs).
        action_dim: size of the action.
        size: a preset name (``"small"``, ``"tiny"``) or a :class:`ModelSize`.
        integration: ``"none"``, ``"shallow"`` or ``"deep"``.
        context_dim: size of the context (0 iff ``integration="none"``).
        shallow_input: ``"posterior"`` (the paper) or ``"recurrence"`` (shallow only: the authors' code).
        obs_key, context_key: read under ``"next"``.
        action_key: action key (root).
        reset_key: episode-start key (root), where the rollout zeroes ``z``, ``h`` and ``a``.
        unimix: uniform mixture of the categorical latents (DreamerV3: 0.01).
        norm_eps: RMSNorm epsilon.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> wm = ContextWorldModel((5,), 2, size="tiny", integration="deep", context_dim=3)
        >>> td = TensorDict({
        ...     "state": torch.zeros(2, 4, wm.size.state_dim), "belief": torch.zeros(2, 4, wm.size.deter),
        ...     "action": torch.randn(2, 4, 2), "is_init": torch.zeros(2, 4, 1, dtype=torch.bool),
        ...     "next": {"observation": torch.randn(2, 4, 5), "context_embedding": torch.randn(2, 4, 3)},
        ... }, [2, 4])
        >>> out = wm(td)
        >>> out["next", "reco_observation"].shape, out["next", "reward"].shape
        (torch.Size([2, 4, 5]), torch.Size([2, 4, 1]))
    """

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        action_dim: int,
        *,
        size: str | ModelSize = "tiny",
        integration: str = "none",
        context_dim: int = 0,
        shallow_input: str = "posterior",
        obs_key: NestedKey = "observation",
        context_key: NestedKey = "context_embedding",
        action_key: NestedKey = "action",
        reset_key: NestedKey = "is_init",
        unimix: float = 0.01,
        norm_eps: float = 1e-4,
    ):
        if integration not in INTEGRATIONS:
            raise ValueError(f"unknown integration {integration!r}; allowed values are {list(INTEGRATIONS)}")
        if (integration == "none") != (context_dim == 0):
            raise ValueError(
                f"context_dim must be 0 for integration='none' and positive otherwise, "
                f"got context_dim={context_dim} with integration={integration!r}"
            )
        if shallow_input not in SHALLOW_INPUTS:
            raise ValueError(f"unknown shallow_input {shallow_input!r}; allowed values are {list(SHALLOW_INPUTS)}")
        if shallow_input != "posterior" and integration != "shallow":
            raise ValueError(
                f"shallow_input={shallow_input!r} places the context of shallow integration; "
                f"integration={integration!r} has its own placement (use shallow_input='posterior')"
            )
        obs_shape = tuple(obs_shape)
        if len(obs_shape) not in (1, 3):
            raise ValueError(f"obs_shape must be (D,) or (C, H, W), got {obs_shape}")
        size = get_preset(size)
        pixels = len(obs_shape) == 3
        deep = integration == "deep"
        in_posterior = integration == "shallow" and shallow_input == "posterior"
        in_recurrence = deep or shallow_input == "recurrence"
        nxt = lambda key: ("next",) + (key if isinstance(key, tuple) else (key,))  # noqa: E731
        ctx = nxt(context_key)

        # Encoder -------------------------------------------------------------
        if pixels:
            encoder = DreamerV3ImageEncoder(obs_shape[0], depth=size.cnn_depth, mults=_CNN_MULTS, norm_eps=norm_eps)
            embed_dim = encoder.output_features(obs_shape)
        else:
            encoder = SymlogMLPEncoder(obs_shape[0], size.hidden, size.layers, norm_eps)
            embed_dim = encoder.out_features
        posterior_in = embed_dim + (context_dim if in_posterior else 0)

        # RSSM -----------------------------------------------------------------
        rssm_kwargs = dict(
            hidden_dim=size.hidden,
            rnn_hidden_dim=size.deter,
            num_categoricals=size.stoch,
            num_classes=size.classes,
            action_dim=action_dim,
            num_blocks=size.blocks,
            num_layers=size.dyn_layers,
            prior_num_layers=size.layers,
            norm_eps=norm_eps,
            unimix=unimix,
        )
        if in_recurrence:
            prior = ContextRSSMPriorV3(context_dim=context_dim, **rssm_kwargs)
        else:
            prior = RSSMPriorV3(action_shape=(action_dim,), recurrent_model="block_gru", **rssm_kwargs)
        posterior = RSSMPosteriorV3(
            hidden_dim=size.hidden,
            num_categoricals=size.stoch,
            num_classes=size.classes,
            rnn_hidden_dim=size.deter,
            obs_embed_dim=posterior_in,
            use_rms_norm=True,
            num_layers=size.posterior_layers,
            norm_eps=norm_eps,
            unimix=unimix,
        )

        # Heads: [z, h] (+ c for deep) -----------------------------------------
        head_in = size.feature_dim + (context_dim if deep else 0)
        if pixels:
            blocks = 8 if head_in % 8 == 0 else 1
            decoder = DreamerV3ImageDecoder(
                head_in, obs_shape, depth=size.cnn_depth, mults=_CNN_MULTS, num_blocks=blocks, norm_eps=norm_eps
            )
        else:
            decoder = DreamerV3MLP(head_in, obs_shape[0], depth=size.layers, num_cells=size.hidden, norm_eps=norm_eps)
        reward = DreamerV3MLP(
            head_in, size.num_bins, depth=size.layers, num_cells=size.hidden, outscale=0.0, norm_eps=norm_eps
        )
        reward_decoder = SymExpTwoHot(size.num_bins)
        cont = DreamerV3MLP(head_in, 1, depth=size.layers, num_cells=size.hidden, norm_eps=norm_eps)

        # TensorDict wiring ----------------------------------------------------
        obs_next = nxt(obs_key)
        head_keys = [("next", "state"), ("next", "belief")] + ([ctx] if deep else [])
        modules = []
        # The recurrence's per-step input [a, ĉ] is written by the first module, with the detached ĉ, so that
        # the module indices (and checkpoints' parameter names) are the same for every variant.
        step_key = "action_context" if in_recurrence else action_key
        if in_recurrence:
            modules.append(
                TensorDictModule(_detach_and_prior_input, in_keys=[ctx, action_key], out_keys=[ctx, step_key])
            )
        elif integration != "none":
            modules.append(TensorDictModule(_detach, in_keys=[ctx], out_keys=[ctx]))
        if in_posterior:
            modules.append(TensorDictModule(encoder, in_keys=[obs_next], out_keys=[("next", "obs_embedding")]))
            modules.append(
                TensorDictModule(
                    _concat_detached,
                    in_keys=[("next", "obs_embedding"), ctx],
                    out_keys=[("next", "encoded_latents")],
                )
            )
        else:
            modules.append(TensorDictModule(encoder, in_keys=[obs_next], out_keys=[("next", "encoded_latents")]))
        prior_module = TensorDictModule(
            prior,
            in_keys=["state", "belief", step_key],
            out_keys=[("next", "prior_logits"), ("next", "state"), ("next", "belief")],
        )
        posterior_module = TensorDictModule(
            posterior,
            in_keys=[("next", "belief"), ("next", "encoded_latents")],
            out_keys=[("next", "posterior_logits"), ("next", "state")],
        )
        rollout_class = ContextRSSMRolloutV3 if in_recurrence else RSSMRolloutV3
        rollout = rollout_class(prior_module, posterior_module, reset_key=reset_key, action_key=step_key)
        modules.append(rollout)
        latent_modules = list(modules)
        if pixels:
            reco_key = "reco_pixels"
            modules.append(TensorDictModule(decoder, in_keys=head_keys, out_keys=[("next", reco_key)]))
        else:
            reco_key = "reco_observation"
            modules += [
                TensorDictModule(decoder, in_keys=head_keys, out_keys=[("next", "reco_symlog_observation")]),
                TensorDictModule(symexp, in_keys=[("next", "reco_symlog_observation")], out_keys=[("next", reco_key)]),
            ]
        modules += [
            TensorDictModule(reward, in_keys=head_keys, out_keys=[("next", "reward_logits")]),
            # The two-hot reward needs at least float32 logits (e.g. under bfloat16 autocast).
            TensorDictModule(
                _at_least_float32, in_keys=[("next", "reward_logits")], out_keys=[("next", "reward_logits")]
            ),
            TensorDictModule(reward_decoder, in_keys=[("next", "reward_logits")], out_keys=[("next", "reward")]),
            TensorDictModule(cont, in_keys=head_keys, out_keys=[("next", "continue_pred")]),
        ]
        super().__init__(*modules)

        # Plain attributes (not registered twice as submodules).
        self.size = size
        self.integration = integration
        self.shallow_input = shallow_input
        #: Whether the context enters the posterior / the recurrence / the heads (and, with them, the behaviour).
        self.context_in_posterior = in_posterior
        self.context_in_recurrence = in_recurrence
        self.context_in_heads = deep
        self.context_dim = context_dim
        self.action_dim = action_dim
        self.obs_shape = obs_shape
        self.pixels = pixels
        self.embed_dim = embed_dim
        self.obs_key = obs_key
        self.context_key = context_key
        self.reco_key = reco_key
        self.__dict__["nets"] = SimpleNamespace(
            encoder=encoder,
            prior=prior,
            posterior=posterior,
            decoder=decoder,
            reward=reward,
            reward_decoder=reward_decoder,
            cont=cont,
        )
        self.__dict__["latent_model"] = TensorDictSequential(*latent_modules)
        self.__dict__["rollout"] = rollout

    @property
    def rollout_backend(self) -> str:
        """How TorchRL's rollout runs the recurrence: ``"loop"`` (eager, the default) or ``"scan"``."""
        return self.__dict__.get("_rollout_backend", "loop")

    def set_rollout_backend(self, backend: str) -> None:
        """Runs the recurrence as TorchRL's eager loop (``"loop"``), its ``compile_rollout("scan")`` (compiled at
        the first call, minutes on a CPU; inductor's ``fallback_random`` keeps the loop's draws) or
        :func:`~torchrl_dali.modules.fused_rollout.fused_rollout` (``"fused"``, eager; also the imagined prior).
        All give the same samples and values up to float rounding; another name raises ``ValueError``.

        Examples:
            >>> wm = ContextWorldModel((5,), 2, size="tiny")
            >>> wm.set_rollout_backend("scan"), wm.rollout_backend
            (None, 'scan')
            >>> wm.set_rollout_backend("triton")
            Traceback (most recent call last):
            ...
            ValueError: unknown rollout_backend 'triton'; allowed values are ['loop', 'scan', 'fused']
        """
        check_rollout_backend(backend)
        rollout = self.rollout
        rollout.__dict__.pop("_loop", None)  # TorchRL's own loop again
        if backend == "scan":
            rollout.compile_rollout("scan", options={"fallback_random": True})
        elif self.rollout_backend == "scan":
            rollout.compile_rollout("step", compile=False)  # back to TorchRL's eager loop, uncompiled
        if backend == "fused":
            if not supports_fused_rollout(rollout):
                raise ValueError(f"rollout_backend='fused' needs a block-GRU RSSM on TorchRL's tensor path: {rollout}")
            # TorchRL's tensor path runs `self._scan_fn or self._loop`: the fused loop takes the loop's place.
            rollout._loop = functools.partial(fused_rollout, rollout)
        self.__dict__["_rollout_backend"] = backend

    @property
    def deep(self) -> bool:
        return self.integration == "deep"

    @property
    def shallow(self) -> bool:
        return self.integration == "shallow"

    def embed(self, observation: torch.Tensor) -> torch.Tensor:
        """The observation embedding ``e(o)`` (what the posterior reads, before any context)."""
        return self.nets.encoder(observation)

    def posterior_input(self, embedding: torch.Tensor, context: torch.Tensor | None) -> torch.Tensor:
        """``[e(o), c]`` where the posterior reads the context (:attr:`context_in_posterior`), ``e(o)`` otherwise."""
        return _concat_detached(embedding, context) if self.context_in_posterior else embedding

    def transition(self, state, belief, action, context=None):
        """One prior step ``(z, h, a[, c]) -> (prior_logits, z', h')`` (a straight-through sample)."""
        if self.context_in_recurrence:
            return self.nets.prior(state, belief, prior_input(action, context))
        return self.nets.prior(state, belief, action)

    def update_belief(self, state, belief, action, context=None):
        """The recurrence only, ``h' = f(h, z, a[, c])`` (the acting path: no prior sample)."""
        if self.context_in_recurrence:
            return self.nets.prior._update_belief(state, belief, prior_input(action, context))
        return self.nets.prior._update_belief(state, belief, action)

    def head_inputs(self, state, belief, context=None) -> tuple[torch.Tensor, ...]:
        """The inputs of the reward / continue / decoder heads: ``(z, h[, c])``."""
        return (state, belief, context.detach()) if self.deep else (state, belief)

    def extra_repr(self) -> str:
        placement = f", shallow_input={self.shallow_input!r}" if self.shallow_input != "posterior" else ""
        return f"integration={self.integration!r}{placement}, context_dim={self.context_dim}, pixels={self.pixels}"
