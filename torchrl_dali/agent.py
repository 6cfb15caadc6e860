"""``make_agent``: the modules, losses and parameter groups of one of the seven variants.

>>> from torchrl_dali.agent import make_agent
>>> from torchrl_dali.envs import make_env
>>> agent = make_agent("dali-s-x", make_env("walker-walk"), size="tiny", window=8)
>>> sorted(agent.param_groups)
['actor', 'context', 'critic', 'world_model']
>>> agent.sample_length(16)  # 7 steps of window history before 16 world-model steps
23
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.objectives import DreamerV3ValueLoss, SoftUpdate
from torchrl.objectives.utils import ValueEstimators

from torchrl_dali.envs.transforms import ContextTransform
from torchrl_dali.modules.actor_critic import make_actor, make_critic
from torchrl_dali.modules.context_encoder import ContextEncoder
from torchrl_dali.modules.context_source import GroundTruthContext, InferredContext
from torchrl_dali.modules.cross_modal import CrossModalMaps
from torchrl_dali.modules.forward_model import ForwardModel
from torchrl_dali.modules.policy import ContextPolicy
from torchrl_dali.modules.presets import ModelSize, get_preset
from torchrl_dali.modules.variants import (
    Variant,
    check_context_settings,
    check_freeze_context,
    check_posterior_context_gradient,
    check_shallow_input,
    get_variant,
)
from torchrl_dali.modules.world_model import ContextWorldModel, check_rollout_backend
from torchrl_dali.objectives.behaviour import DALIActorLoss
from torchrl_dali.objectives.functional import CONTEXT_NORMS
from torchrl_dali.objectives.world_model_loss import (
    CROSS_CONTEXTS,
    CROSS_TARGETS,
    FD_CONTEXTS,
    FD_TARGETS,
    DALIWorldModelLoss,
)
from torchrl_dali.threads import warn_if_oversubscribed

__all__ = [
    "AgentConfig",
    "Agent",
    "make_agent",
    "check_agent_options",
    "make_torchrl_actor_loss",
    "CROSS_CONTEXT_WEIGHT",
    "FD_CONTEXT",
    "CROSS_CONTEXT",
]

#: The default weight of L_cross's ĉ-term ``||ĉ - W_ĉ z||²`` (Eq. 2: 1; chosen by the encoder study).
CROSS_CONTEXT_WEIGHT = 0.1

#: The default ``ĉ`` L_FD reads where it is taken at every step: the segment's first (Eq. 1: each
#: transition's own window, ``"window"``; chosen by the held-ĉ screen, docs/results/encoder_learning/held_context/).
FD_CONTEXT = "held"

#: The default ``ĉ`` L_cross pairs with each step's ``z_t`` where neither it nor ``cross_targets`` is set: the
#: segment's first, at every step (Eq. 2: ``ĉ_t``, at the segment end by default; chosen by the held-ĉ L_cross
#: confirmation at 30,000 steps, docs/results/encoder_learning/held_cross_confirm/).
CROSS_CONTEXT = "held"


@dataclass(frozen=True)
class AgentConfig:
    """Hyper-parameters (DreamerV3 paper values unless noted; every field is a ``make_agent`` override).

    Context (DALI, Appendix C): ``context_dim`` 8; ``encoder_hidden`` / ``forward_hidden`` (``None``: the size
    preset's, the paper's 256 / 128 for ``"small"``), ``forward_layers`` 2; ``lambda_cross`` (``None``: the
    variant's 0 or 1); ``history``, ``fd_targets``, ``cross_targets`` (``None``: :class:`DALIWorldModelLoss`'s
    defaults, L_FD at every step, L_cross at the segment end, or at every step with ``cross_context="held"``;
    ``"all"`` / ``"end"``); ``fd_context``, the ``ĉ``
    L_FD reads (``None``: :data:`FD_CONTEXT`, ``"held"``, the segment's first for every transition, not in the
    paper; with ``fd_targets="end"``, ``"window"``: Eq. 1's own ``ĉ_t`` for each transition); ``cross_context``, the
    ``ĉ`` L_cross pairs with ``z_t`` (``None``: :data:`CROSS_CONTEXT`, ``"held"``, the segment's first, at every
    step, not in the paper; with ``cross_targets="end"`` or ``posterior_context_gradient``, ``"window"``: Eq. 2's
    ``ĉ_t``); ``cross_context_norm``
    (``None``: ĉ as it is, Eq. 2; ``"batch"``: standardised over the batch); ``cross_context_weight``, L_cross's
    ĉ-term weight (``None``: :data:`CROSS_CONTEXT_WEIGHT`, not Eq. 2's 1, which shrinks ĉ into ``W_z``:
    docs/results/encoder_learning/README.md); ``shallow_input`` ``"posterior"`` (§4) or ``"recurrence"`` (the
    GRU input, as the authors' code); ``posterior_context_gradient`` False (True: L_cross also trains φ
    through the shallow posterior, θ frozen); ``freeze_context`` False (True: φ, the forward model and the
    cross maps keep their initial weights, as in the authors' code; the token statistics still follow the data).
    World model: ``unimix`` 0.01, ``free_bits`` 1, ``lambda_dynamic`` 0.5, ``lambda_representation`` 0.1.
    Behaviour: ``horizon`` 15, ``gamma`` 1 - 1/333, ``lmbda`` 0.95, ``entropy_bonus`` 3e-4, ``use_reinforce``
    False (dynamics backprop), ``slow_critic_tau`` 0.02, ``slow_critic_regularization`` 1,
    ``imagination_starts`` ``None`` (every posterior state, as DreamerV3; an integer: a random subset of that many
    per update, not in the paper).
    ``rollout_backend`` ``"fused"`` (TorchRL's recurrence on its modules, eager, fewer operators per step:
    :mod:`~torchrl_dali.modules.fused_rollout`), ``"loop"`` (TorchRL's ``RSSMRolloutV3``, eager) or ``"scan"``
    (its ``compile_rollout("scan")``), all with the same values and draws. Adam: ``lr_world_model`` 1e-4,
    ``lr_context`` (α_g) 1e-4, ``lr_actor`` / ``lr_critic`` 3e-5, ``eps_model`` / ``eps_behaviour`` 1e-8 / 1e-5,
    gradient-norm clips ``clip_model`` / ``clip_behaviour`` 1000 / 100. ``task``: cRSSM's task
    (``None``: read from the env).

    Examples:
        >>> from torchrl_dali import AgentConfig, make_agent, make_env
        >>> AgentConfig().horizon, AgentConfig().lr_context
        (15, 0.0001)
        >>> agent = make_agent("dali-d", make_env("walker-walk"), size="tiny", window=8, horizon=5, lr_context=3e-4)
        >>> agent.config.horizon, agent.learning_rates["context"]
        (5, 0.0003)
    """

    context_dim: int = 8
    encoder_hidden: int | None = None
    forward_hidden: int | None = None
    forward_layers: int = 2
    lambda_cross: float | None = None
    history: int | None = None
    fd_targets: str | None = None
    fd_context: str | None = None
    cross_targets: str | None = None
    cross_context: str | None = None
    cross_context_norm: str | None = None
    cross_context_weight: float | None = None
    shallow_input: str = "posterior"
    posterior_context_gradient: bool = False
    freeze_context: bool = False
    unimix: float = 0.01
    free_bits: float = 1.0
    lambda_dynamic: float = 0.5
    lambda_representation: float = 0.1
    horizon: int = 15
    gamma: float = 1 - 1 / 333
    lmbda: float = 0.95
    entropy_bonus: float = 3e-4
    use_reinforce: bool = False
    slow_critic_tau: float = 0.02
    slow_critic_regularization: float = 1.0
    imagination_starts: int | None = None
    rollout_backend: str = "fused"
    lr_world_model: float = 1e-4
    lr_context: float = 1e-4
    lr_actor: float = 3e-5
    lr_critic: float = 3e-5
    eps_model: float = 1e-8
    eps_behaviour: float = 1e-5
    clip_model: float = 1000.0
    clip_behaviour: float = 100.0
    task: str | None = None


@dataclass
class Agent:
    """Everything one variant trains and acts with (see :func:`make_agent`).

    Attributes:
        variant, config, size: what was built.
        world_model: the :class:`ContextWorldModel` (θ); context: the context source (``None``,
            :class:`GroundTruthContext`, :class:`InferredContext`); forward_model, cross_maps: DALI's ``f^w_φ``
            and ``W_z, W_ĉ`` (or ``None``); actor, critic: the behaviour networks.
        policy: the acting :class:`ContextPolicy` (a TensorDictModule for collectors).
        world_model_loss, actor_loss, value_loss, target_updater: :class:`DALIWorldModelLoss` (world model +
            context losses), :class:`DALIActorLoss`, TorchRL's ``DreamerV3ValueLoss`` and the slow critic's
            ``SoftUpdate``.
        param_groups, learning_rates: ``{"world_model", "context", "actor", "critic"}`` -> disjoint parameters
            (``freeze_context``: the context group's require no gradients), and each group's learning rate.

    Examples:
        One update of a tiny DALI-S-χ on random walker-like sequences (:mod:`torchrl_dali.testing`):

        >>> import torch
        >>> from torchrl_dali import make_agent, make_env
        >>> from torchrl_dali.testing import random_sequences
        >>> agent = make_agent("dali-s-x", make_env("walker-walk"), size="tiny", window=4)
        >>> optimizer = agent.optimizer()  # one Adam, a parameter group (and learning rate) per module
        >>> sample = random_sequences(2, agent.sample_length(8))  # [B, K - 1 + L]
        >>> encoder = [p.detach().clone() for p in agent.param_groups["context"]]
        >>> losses = agent.update(sample, optimizer)
        >>> sorted(k for k in losses.keys() if k.startswith("loss_"))  # doctest: +NORMALIZE_WHITESPACE
        ['loss_actor', 'loss_cross_context', 'loss_cross_z', 'loss_forward_dynamics', 'loss_model_continue',
         'loss_model_dynamic', 'loss_model_reco', 'loss_model_representation', 'loss_model_reward', 'loss_value']
        >>> any(not torch.equal(a, b) for a, b in zip(encoder, agent.param_groups["context"]))  # φ trained
        True
    """

    variant: Variant
    config: AgentConfig
    size: ModelSize
    world_model: ContextWorldModel
    context: nn.Module | None
    forward_model: nn.Module | None
    cross_maps: nn.Module | None
    actor: TensorDictModuleBase
    critic: TensorDictModuleBase
    policy: ContextPolicy
    world_model_loss: DALIWorldModelLoss
    actor_loss: DALIActorLoss
    value_loss: DreamerV3ValueLoss
    target_updater: SoftUpdate
    param_groups: dict[str, list[nn.Parameter]] = field(default_factory=dict)
    learning_rates: dict[str, float] = field(default_factory=dict)
    _forward_backward_fn: object = field(default=None, repr=False)
    _graphed: bool = field(default=False, repr=False)  # the gradients are static buffers of a CUDA graph

    def modules(self) -> nn.ModuleDict:
        """Every module of the agent in one :class:`~torch.nn.ModuleDict` (shared parameters appear once)."""
        # the world-model loss holds the world model and the context pieces; the value loss the (slow) critic
        names = ("world_model_loss", "actor_loss", "value_loss", "policy", "actor", "critic")
        return nn.ModuleDict({name: getattr(self, name) for name in names})

    @property
    def device(self) -> torch.device:
        """The device of the agent's parameters (:meth:`to` moves them)."""
        return next(iter(self.world_model.parameters())).device

    def to(self, device: str | torch.device) -> Agent:
        """Moves every module, parameter and buffer (slow critic, running statistics included) to ``device``.

        The parameters keep their identity, so :attr:`param_groups` stay valid (build optimizers after the move:
        their state is not moved).

        Raises:
            RuntimeError: a parameter did not move (a module that replaces its parameters on a device
                change; with ``device="meta"``, set ``torch.__future__.set_swap_module_params_on_conversion(True)``),
                or the update was recorded as a CUDA graph on another device.

        Examples:
            >>> from torchrl_dali.envs import make_env
            >>> agent = make_agent("dali-s-x", make_env("walker-walk"), size="tiny", window=4)
            >>> agent.to("cpu").device
            device(type='cpu')
        """
        from torchrl_dali.devices import same_device

        device = torch.device(device)
        if self._graphed and not same_device(self.device, device):
            raise RuntimeError(
                f"this agent's update is recorded as a CUDA graph on {self.device}: it cannot move to {device} "
                f"(move it before Agent.compile('update+cudagraphs'))"
            )
        self.modules().to(device)
        self._refresh_target_updater()
        stray = [
            f"{name}{tuple(p.shape)} on {p.device}"
            for name, params in self.param_groups.items()
            for p in params
            if not same_device(p.device, device)
        ]
        if stray:
            raise RuntimeError(f"Agent.to({str(device)!r}) left parameters behind: {stray[:4]}")
        return self

    def _refresh_target_updater(self) -> None:
        # SoftUpdate caches the slow critic's and its source's tensors (private `_sources_val` / `_targets_val`):
        # re-read them after a device move (a new SoftUpdate would also reset the slow critic to the critic).
        updater = self.target_updater
        for attr, prop in (("_sources_val", "_sources"), ("_targets_val", "_targets")):
            cached = updater.__dict__.get(attr)
            if cached is None:
                continue
            keys = list(cached.keys(True, True))
            updater.__dict__[attr] = None
            updater.__dict__[attr] = getattr(updater, prop).select(*keys).lock_()

    def primer(self):
        """The :class:`~torchrl.envs.transforms.TensorDictPrimer` of the policy's recurrent entries."""
        return self.policy.primer()

    def prime_env(self, env: EnvBase) -> TransformedEnv:
        """``env`` (in place for a ``TransformedEnv``) with the primer that collecting with :attr:`policy` needs."""
        if isinstance(env, TransformedEnv):
            return env.append_transform(self.primer())
        return TransformedEnv(env, self.primer())

    def sample_length(self, sequence_length: int) -> int:
        """Replay slice length for ``sequence_length`` world-model steps (adds the window history)."""
        return self.world_model_loss.min_length(sequence_length)

    @property
    def history(self) -> int:
        """The leading steps of a replay sample that only feed context windows (``K - 1`` for DALI, else 0), which
        ``make_replay_buffer(..., history=agent.history)`` zero-pads before an episode start."""
        return self.world_model_loss.history

    def optimizer(self, optimizer_class=torch.optim.Adam, **kwargs) -> torch.optim.Optimizer:
        """One optimizer with the parameters that require gradients (``freeze_context``: not the context's),
        by group, with their learning rates / eps."""
        c = self.config
        eps = {"world_model": c.eps_model, "context": c.eps_model, "actor": c.eps_behaviour, "critic": c.eps_behaviour}
        trainable = {name: [p for p in params if p.requires_grad] for name, params in self.param_groups.items()}
        groups = [
            {"params": params, "lr": self.learning_rates[name], "eps": eps[name], "name": name}
            for name, params in trainable.items()
            if params
        ]
        return optimizer_class(groups, **kwargs)

    def clip_gradients(self) -> None:
        """Clips each group's gradient norm (DreamerV3: 1000 for the model, 100 for actor and critic)."""
        c = self.config
        for name, params in self.param_groups.items():
            if params:
                limit = c.clip_model if name in ("world_model", "context") else c.clip_behaviour
                torch.nn.utils.clip_grad_norm_(params, limit)

    def losses(self, sample: TensorDictBase) -> TensorDictBase:
        """All losses of one update (world model, context, actor, value) on a replay sample ``[B, T]``."""
        wm_losses, output = self.world_model_loss(sample)
        actor_losses, imagined = self.actor_loss(self.actor_loss.start_states(output))
        value_losses, _ = self.value_loss(imagined.detach())
        result = wm_losses.apply(lambda v: v.reshape(()))
        return result.update(actor_losses).update(value_losses)

    def forward_backward(self, sample: TensorDictBase) -> TensorDictBase:
        """Every loss and one backward of their sum (the losses touch disjoint parameter groups)."""
        losses = self.losses(sample)
        total = sum(value for key, value in losses.items() if key.startswith("loss_"))
        total.backward()
        return losses.detach()

    def update(self, sample: TensorDictBase, optimizer: torch.optim.Optimizer) -> TensorDictBase:
        """One full update: :meth:`forward_backward`, gradient clipping, optimizer step, slow-critic update."""
        if not self._graphed:  # (a captured update zeroes its static gradients itself)
            optimizer.zero_grad(set_to_none=True)
        losses = (self._forward_backward_fn or self.forward_backward)(sample)
        self.clip_gradients()
        optimizer.step()
        self.target_updater.step()
        return losses

    def compile(self, scope: str = "steps", *, warmup: int = 5, **compile_kwargs) -> None:
        """Opt-in :func:`torch.compile` (eager by default).

        Args:
            scope: ``"steps"`` compiles one rollout step (TorchRL's ``compile_rollout("step")``) and one
                imagination step (:meth:`DALIActorLoss.compile_imagination`): quick to compile; ``"update"``
                the whole :meth:`forward_backward` (faster; minutes to compile on a 2-core CPU);
                ``"update+cudagraphs"`` (CUDA), as TorchRL 0.15's ``DreamerV3OptimizationStepper``: the compiled
                forward + backward recorded as one CUDA graph (``CudaGraphModule``) and replayed at each update,
                its gradients static buffers (zeroed inside it), the samples of fixed shape.
            warmup: ``"update+cudagraphs"``: the call that records the graph (the calls before compile it).
            **compile_kwargs: forwarded to :func:`torch.compile`.

        Raises:
            ValueError: an unknown scope, or ``"update+cudagraphs"`` off a CUDA device (:meth:`to` it first).
        """
        if scope == "steps":
            if self.world_model.rollout_backend == "loop":  # the "scan" backend is compiled already
                self.world_model.rollout.compile_rollout("step", **compile_kwargs)
            self.actor_loss.compile_imagination(**compile_kwargs)
        elif scope == "update":
            self._forward_backward_fn = torch.compile(self.forward_backward, **compile_kwargs)
            self._graphed = False
        elif scope == "update+cudagraphs":
            device = self.device
            if device.type != "cuda":
                raise ValueError(
                    f"compile scope 'update+cudagraphs' records CUDA graphs: the agent is on {str(device)!r}; "
                    f"move it to a CUDA device first (agent.to('cuda')) or use scope 'update'"
                )
            from tensordict.nn import CudaGraphModule

            compiled = torch.compile(self._zeroed_forward_backward, **compile_kwargs)
            self._forward_backward_fn = CudaGraphModule(compiled, warmup=warmup, in_keys=[], device=device)
            self._graphed = True
        else:
            raise ValueError(
                f"unknown compile scope {scope!r}; allowed scopes are ['steps', 'update', 'update+cudagraphs']"
            )

    def _zeroed_forward_backward(self, sample: TensorDictBase) -> TensorDictBase:
        # Gradients zeroed in place (not set to None): a CUDA graph writes them into the same buffers each replay.
        for params in self.param_groups.values():
            for p in params:
                if p.grad is not None:
                    p.grad.zero_()
        return self.forward_backward(sample)


def _find_task(env: EnvBase) -> str | None:
    while isinstance(env, TransformedEnv):
        transforms = getattr(env.transform, "transforms", [env.transform])
        for transform in transforms:
            if isinstance(transform, ContextTransform):
                return transform.contexts.task
        env = env.base_env
    return None


def check_agent_options(variant: str | Variant, config: AgentConfig, prefix: str = "") -> None:
    """The one check of an :class:`AgentConfig`'s choices and their fit to ``variant`` (the ``check_*`` of
    :mod:`torchrl_dali.modules.variants`), run by :func:`make_agent` and a run's config (``prefix="agent."``);
    a run's numeric ranges are :data:`~torchrl_dali.training.config_checks.AGENT_BOUNDS`.

    Raises:
        ValueError: the first bad option, named (with ``prefix``) with what is allowed.

    Examples:
        >>> check_agent_options("dali-s-x", AgentConfig(cross_targets="all"))
        >>> check_agent_options("crssm-s", AgentConfig(freeze_context=True), prefix="agent.")
        Traceback (most recent call last):
        ...
        ValueError: agent.freeze_context=True keeps the context encoder, ... (use a DALI variant)
    """
    choices = (
        ("fd_targets", FD_TARGETS),
        ("fd_context", FD_CONTEXTS),
        ("cross_targets", CROSS_TARGETS),
        ("cross_context", CROSS_CONTEXTS),
        ("cross_context_norm", CONTEXT_NORMS),
    )
    for name, allowed in choices:
        value = getattr(config, name)
        if value is not None and value not in allowed:
            raise ValueError(f"unknown {prefix}{name} {value!r}; allowed values are None or {list(allowed)}")
    if config.task is not None and not isinstance(config.task, str):
        raise ValueError(f"{prefix}task must be None or a task name, got {config.task!r}")
    c, p = config, prefix
    check_rollout_backend(c.rollout_backend, name=f"{p}rollout_backend")
    check_shallow_input(variant, c.shallow_input, name=f"{p}shallow_input")
    name = f"{p}posterior_context_gradient"
    check_posterior_context_gradient(variant, c.posterior_context_gradient, c.shallow_input, c.lambda_cross, name=name)
    check_freeze_context(variant, c.freeze_context, c.posterior_context_gradient, name=f"{p}freeze_context")
    cross = dict(
        cross_context=c.cross_context,
        cross_context_norm=c.cross_context_norm,
        cross_context_weight=c.cross_context_weight,
    )
    check_context_settings(
        variant, c.lambda_cross, c.history, c.fd_targets, c.cross_targets, p, fd_context=c.fd_context, **cross
    )


def make_agent(
    variant: str | Variant,
    env: EnvBase,
    size: str | ModelSize = "small",
    window: int = 64,
    *,
    device: str | torch.device | None = None,
    **overrides,
) -> Agent:
    """Builds the world model, context pieces, actor, critic, acting policy and losses of a variant.

    Args:
        variant: one of ``dreamer-dr``, ``crssm-s``, ``crssm-d``, ``dali-s``, ``dali-s-x``, ``dali-d``, ``dali-d-x``.
        env: e.g. :func:`torchrl_dali.envs.make_env`'s; its specs give the observation (``"observation"`` or
            ``"pixels"``) and action sizes, its :class:`ContextTransform` cRSSM's task.
        size: ``"small"`` (the paper's), ``"tiny"`` or a :class:`ModelSize`.
        window: the context history ``K``.
        device: where the agent lives (``None``: the CPU, where it is built; else :meth:`Agent.to` it,
            checked first by :func:`~torchrl_dali.devices.resolve_device`).
        **overrides: :class:`AgentConfig` fields.

    Raises:
        ValueError: unknown variant, size or override; a cRSSM variant whose task cannot be found; a device
            that is not available.

    Examples:
        >>> from torchrl_dali import make_agent, make_env
        >>> env = make_env("ball_in_cup-catch", contexts="double", seed=0)
        >>> agent = make_agent("dali-s-x", env, size="tiny", window=8)
        >>> env = agent.prime_env(env)  # the policy's recurrent entries and K-window, reset at every episode
        >>> td = env.rollout(10, agent.policy)  # ĉ inferred online
        >>> td["context_embedding"].shape, td["context", "gravity"].shape  # inferred vs ground truth
        (torch.Size([10, 8]), torch.Size([10, 1]))
        >>> make_agent("dali-z", env)
        Traceback (most recent call last):
        ...
        ValueError: unknown variant 'dali-z'; allowed variants are ...
    """
    if device is not None:
        from torchrl_dali.devices import resolve_device

        device = resolve_device(device)
    variant = get_variant(variant)
    fields = {f.name for f in dataclasses.fields(AgentConfig)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f"unknown make_agent overrides {unknown}; allowed overrides are {sorted(fields)}")
    config = AgentConfig(**overrides)
    check_agent_options(variant, config)
    size = get_preset(size)
    spec = env.observation_spec
    obs_key = next((key for key in ("observation", "pixels") if key in spec.keys()), None)
    if obs_key is None:
        raise ValueError(f"the env has neither an 'observation' nor a 'pixels' entry: {list(spec.keys())}")
    obs_shape = tuple(spec[obs_key].shape[len(env.batch_size) :])
    action_spec = env.action_spec
    action_dim = action_spec.shape[-1]
    low = high = None
    if hasattr(action_spec, "space") and hasattr(action_spec.space, "low"):
        low = action_spec.space.low.reshape(-1, action_dim)[0].float()
        high = action_spec.space.high.reshape(-1, action_dim)[0].float()

    context = None
    context_dim = config.context_dim if variant.learns_context else 0
    if variant.source == "ground_truth":
        task = config.task or _find_task(env)
        if task is None:
            raise ValueError(
                f"variant {variant.name!r} normalises the ground-truth context over the task's training range: "
                f"pass task=... (the env has no ContextTransform to read it from)"
            )
        context = GroundTruthContext(task, variant.name)
        context_dim = context.dim
    world_model = ContextWorldModel(
        obs_shape,
        action_dim,
        size=size,
        integration=variant.integration,
        context_dim=context_dim,
        shallow_input=config.shallow_input,
        obs_key=obs_key,
        unimix=config.unimix,
    )
    forward_model = cross_maps = None
    if variant.learns_context:
        token_features = world_model.embed_dim if world_model.pixels else obs_shape[0]
        hidden = config.encoder_hidden or size.context_hidden
        encoder = ContextEncoder(token_features + action_dim, config.context_dim, hidden, max_window=max(256, window))
        context = InferredContext(encoder, window)
        hidden = config.forward_hidden or size.forward_hidden
        forward_model = ForwardModel(token_features, action_dim, config.context_dim, hidden, config.forward_layers)
    lambda_cross = variant.lambda_cross if config.lambda_cross is None else config.lambda_cross
    if variant.learns_context and lambda_cross:
        cross_maps = CrossModalMaps(config.context_dim, size.state_dim)

    context_key = "context_embedding" if variant.deep else None
    behaviour_in = size.feature_dim + (context_dim if variant.deep else 0)
    actor = make_actor(behaviour_in, action_dim, hidden=size.hidden, layers=size.layers, context_key=context_key)
    critic = make_critic(
        behaviour_in, hidden=size.hidden, layers=size.layers, num_bins=size.num_bins, context_key=context_key
    )
    policy = ContextPolicy(world_model, actor, context, obs_key=obs_key, action_low=low, action_high=high)

    cross_context = config.cross_context or "window"
    if config.cross_context is None and variant.learns_context and lambda_cross and config.cross_targets != "end":
        cross_context = "window" if config.posterior_context_gradient else CROSS_CONTEXT  # (z_t is ĉ_t's posterior)
    wm_loss = DALIWorldModelLoss(
        world_model,
        context=context,
        forward_model=forward_model,
        cross_maps=cross_maps,
        lambda_cross=lambda_cross if variant.learns_context else 0.0,
        history=config.history,
        fd_targets=config.fd_targets,
        fd_context=config.fd_context or (FD_CONTEXT if config.fd_targets in (None, "all") else "window"),
        cross_targets=config.cross_targets,
        cross_context=cross_context,
        cross_context_norm=config.cross_context_norm or "none",
        cross_context_weight=(
            CROSS_CONTEXT_WEIGHT if config.cross_context_weight is None else config.cross_context_weight
        ),
        posterior_context_gradient=config.posterior_context_gradient,
        variant=variant.name,
        kl_mode="separate",
        lambda_dynamic=config.lambda_dynamic,
        lambda_representation=config.lambda_representation,
        unimix=config.unimix,
        free_bits=config.free_bits,
        lambda_continue=1.0,
        num_reward_bins=size.num_bins,
        reco_symlog=not world_model.pixels,
    )
    wm_loss.set_keys(pixels=obs_key, reco_pixels=world_model.reco_key, observation=obs_key)
    actor_loss = DALIActorLoss(
        actor,
        critic,
        world_model,
        imagination_horizon=config.horizon,
        entropy_bonus=config.entropy_bonus,
        use_reinforce=config.use_reinforce,
        imagination_starts=config.imagination_starts,
    )
    actor_loss.make_value_estimator(ValueEstimators.TDLambda, gamma=config.gamma, lmbda=config.lmbda)
    value_loss = DreamerV3ValueLoss(
        critic,
        value_loss="two_hot",
        num_value_bins=size.num_bins,
        actor_loss=actor_loss,
        slow_critic_regularization=config.slow_critic_regularization,
    )
    target_updater = SoftUpdate(value_loss, tau=config.slow_critic_tau)

    context_params = [p for m in (context, forward_model, cross_maps) if m is not None for p in m.parameters()]
    if config.freeze_context:
        for p in context_params:
            p.requires_grad_(False)
    param_groups = {
        "world_model": list(world_model.parameters()),
        "context": context_params,
        "actor": list(actor.parameters()),
        "critic": [p for p in value_loss.parameters() if p.requires_grad],
    }
    learning_rates = {name: getattr(config, f"lr_{name}") for name in param_groups}
    agent = Agent(
        variant=variant,
        config=config,
        size=size,
        world_model=world_model,
        context=context,
        forward_model=forward_model,
        cross_maps=cross_maps,
        actor=actor,
        critic=critic,
        policy=policy,
        world_model_loss=wm_loss,
        actor_loss=actor_loss,
        value_loss=value_loss,
        target_updater=target_updater,
        param_groups=param_groups,
        learning_rates=learning_rates,
    )
    world_model.set_rollout_backend(config.rollout_backend)
    if device is not None:
        agent.to(device)
    parameters = sum(p.numel() for group in param_groups.values() for p in group)
    warn_if_oversubscribed(parameters, device="cpu" if device is None else str(device))
    return agent


def make_torchrl_actor_loss(agent: Agent):
    """TorchRL's own DreamerV3 actor loss (imagination through ``DreamerEnv``) on a Dreamer-DR agent's modules.

    TorchRL's recipe (a :class:`~torchrl.envs.model_based.DreamerEnv` over the prior and the reward head, the
    continue head as continuation model): the reference :class:`DALIActorLoss` reproduces, ``bench_update``'s baseline.

    Raises:
        ValueError: the agent integrates a context (TorchRL's actor loss keeps only state and belief).
    """
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.data import Bounded, Composite, Unbounded
    from torchrl.envs.model_based.dreamer import DreamerEnv
    from torchrl.modules import WorldModelWrapper
    from torchrl.objectives import DreamerV3ActorLoss

    if agent.variant.uses_context:
        raise ValueError(f"TorchRL's DreamerV3ActorLoss cannot carry a context; variant {agent.variant.name!r} has one")
    wm, c = agent.world_model, agent.config
    transition = TensorDictModule(
        wm.nets.prior, in_keys=["state", "belief", "action"], out_keys=["_", "state", "belief"]
    )
    reward = TensorDictSequential(
        TensorDictModule(wm.nets.reward, in_keys=["state", "belief"], out_keys=["reward_logits"]),
        TensorDictModule(wm.nets.reward_decoder, in_keys=["reward_logits"], out_keys=["reward"]),
    )
    continuation = TensorDictSequential(
        TensorDictModule(wm.nets.cont, in_keys=["state", "belief"], out_keys=["continue_logits"]),
        TensorDictModule(torch.sigmoid, in_keys=["continue_logits"], out_keys=["continuation"]),
    )
    mb_env = DreamerEnv(
        WorldModelWrapper(transition, reward), prior_shape=(wm.size.state_dim,), belief_shape=(wm.size.deter,)
    )
    mb_env.observation_spec = Composite(state=Unbounded(wm.size.state_dim), belief=Unbounded(wm.size.deter))
    mb_env.state_spec = mb_env.observation_spec.clone()
    mb_env.action_spec = Bounded(-1.0, 1.0, (wm.action_dim,))
    mb_env.reward_spec = Unbounded((1,))
    loss = DreamerV3ActorLoss(
        agent.actor,
        agent.critic,
        mb_env,
        continuation_model=continuation,
        imagination_horizon=c.horizon,
        entropy_bonus=c.entropy_bonus,
        use_reinforce=c.use_reinforce,
    )
    loss.make_value_estimator(ValueEstimators.TDLambda, gamma=c.gamma, lmbda=c.lmbda)
    return loss
