"""Hooks that plug an agent into TorchRL's generic :class:`~torchrl.trainers.Trainer`.

The Trainer sums one loss module's ``loss_*`` and steps one optimiser; an agent has four losses on disjoint
parameter groups, per-group clipping and a slow critic. :class:`AgentOptimizationStepper` makes
:meth:`Agent.update` the Trainer's optimisation step; :class:`SelectStoredKeys` keeps what the replay buffer
needs; :class:`SliceReplayBufferTrainer` is TorchRL's ``ReplayBufferTrainer`` without its priority hook (whose
``post_loss`` stage TorchRL deprecates); :class:`ProgressLine` says one line per collected batch (the Trainer's
own bar redraws every update twice). The recipe is in docs/training.md, "Inside TorchRL's Trainer".

>>> import torch
>>> from tensordict import TensorDict
>>> hook = SelectStoredKeys(["observation"])
>>> hook(TensorDict({"observation": torch.zeros(2, 3), "belief": torch.zeros(2, 8)}, [2])).keys()
_StringKeys(dict_keys(['observation']))
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.trainers.trainers import OptimizationStepper, ReplayBufferTrainer, TrainerHookBase

from torchrl_dali.training.replay import from_storage, to_storage

__all__ = ["AgentOptimizationStepper", "ProgressLine", "SelectStoredKeys", "SliceReplayBufferTrainer"]


class AgentOptimizationStepper(OptimizationStepper):
    """One Trainer optimisation step = :meth:`Agent.update` of ``agent`` on the sampled ``[B, T]`` sequences
    (the Trainer's ``optimizer`` must be ``agent.optimizer()``)."""

    def __init__(self, agent):
        self.agent = agent
        self.last_losses: TensorDictBase | None = None  # the ``loss_*`` terms of the latest update

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        if trainer.optimizer is None:
            raise RuntimeError("AgentOptimizationStepper needs the Trainer's optimizer=agent.optimizer()")
        losses = self.agent.update(from_storage(sub_batch), trainer.optimizer)
        self.last_losses = TensorDict({k: v for k, v in losses.items() if k.startswith("loss_")}, [])
        return self.last_losses


class SliceReplayBufferTrainer(ReplayBufferTrainer):
    """TorchRL's ``ReplayBufferTrainer`` (``batch_process``: extend, ``process_optim_batch``: sample) without
    its deprecated ``post_loss`` priority update (the slice samplers here have no priorities)."""

    def register(self, trainer, name: str = "replay_buffer") -> None:
        trainer.register_op("batch_process", self.extend)
        trainer.register_op("process_optim_batch", self.sample)
        trainer.register_module(name, self)


class _StatelessHook(TrainerHookBase):
    stage, default_name = "", ""

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict) -> None:
        return None

    def register(self, trainer, name: str | None = None) -> None:
        trainer.register_op(self.stage, self)
        trainer.register_module(name or self.default_name, self)


class ProgressLine(_StatelessHook):
    """A ``post_steps`` hook: every ``every``-th collected batch, one line through ``say`` (e.g. ``print``):
    frames, optimisation steps, the latest losses (with an :class:`AgentOptimizationStepper`), seconds since
    :meth:`register`. Use it with the Trainer's ``progress_bar=False``."""

    stage = "post_steps"

    def __init__(self, say: Callable[[str], None], every: int = 1):
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.say, self.every = say, every
        self.trainer = None
        self._batches, self._start = 0, time.monotonic()

    def __call__(self) -> None:
        trainer = self.trainer
        self._batches += 1
        if self._batches % self.every:
            return
        line = f"{trainer.collected_frames}/{trainer.total_frames} frames, {trainer._optim_count} optimisation steps"
        losses = getattr(trainer.optimization_stepper, "last_losses", None)
        if losses is not None:
            world_model = sum(float(v) for k, v in losses.items() if k.startswith("loss_model"))
            line += f", world model loss {world_model:.3f}"
            line += "".join(f", {k} {float(losses[k]):.3f}" for k in ("loss_actor", "loss_value") if k in losses)
        self.say(f"{line} ({time.monotonic() - self._start:.0f} s)")

    def register(self, trainer, name: str = "progress_line") -> None:
        self.trainer, self._start = trainer, time.monotonic()
        super().register(trainer, name)


class SelectStoredKeys(_StatelessHook):
    """A ``batch_process`` hook: the collected batch reduced to the stored keys (pixels as ``uint8``)."""

    stage, default_name = "batch_process", "select_stored_keys"

    def __init__(self, keys: Sequence[NestedKey]):
        self.keys = list(keys)

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        return to_storage(batch, self.keys)
