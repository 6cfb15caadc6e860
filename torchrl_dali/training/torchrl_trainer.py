"""Hooks that plug an agent into TorchRL's generic :class:`~torchrl.trainers.Trainer`.

The Trainer sums the ``loss_*`` entries of one loss module and steps one optimiser;
an agent has four losses on disjoint parameter groups, per-group gradient clipping and
a slow critic. :class:`AgentOptimizationStepper` replaces the Trainer's optimisation
step by :meth:`Agent.update` (all of that); :class:`SelectStoredKeys` keeps only what
the replay buffer needs. :class:`SliceReplayBufferTrainer` (TorchRL's own
:class:`~torchrl.trainers.ReplayBufferTrainer` without its priority hook, whose ``post_loss``
stage TorchRL deprecates) does the extend / sample, and the Trainer waits for
``collector.init_random_frames`` (the random prefill) before the first update.
:class:`ProgressLine` says one line per collected batch; the Trainer's own progress bar
(``progress_bar=True``) redraws every update twice, which a log file or a notebook shows as
every line twice::

    trainer = Trainer(collector=collector, total_frames=N, frame_skip=1, optim_steps_per_batch=50,
                      loss_module=agent.world_model_loss, optimizer=agent.optimizer(),
                      optimization_stepper=AgentOptimizationStepper(agent), progress_bar=False)
    SelectStoredKeys(stored_keys("observation", ["gravity", "actuator_strength"])).register(trainer)
    SliceReplayBufferTrainer(replay, batch_size=None).register(trainer)
    ProgressLine(print).register(trainer)
    trainer.train()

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
    """One Trainer optimisation step = :meth:`Agent.update` on the sampled ``[B, T]`` sequences.

    Args:
        agent: the :class:`~torchrl_dali.agent.Agent`; the Trainer's ``optimizer`` must be
            ``agent.optimizer()`` (its parameter groups).
    """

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
    """TorchRL's :class:`~torchrl.trainers.ReplayBufferTrainer` (``batch_process``: extend, ``process_optim_batch``:
    sample) without its priority update.

    The parent also registers ``update_priority`` at the ``post_loss`` stage, which TorchRL deprecates
    (a ``FutureWarning`` at every registration); the slice samplers of this package have no priorities.
    """

    def register(self, trainer, name: str = "replay_buffer") -> None:
        trainer.register_op("batch_process", self.extend)
        trainer.register_op("process_optim_batch", self.sample)
        trainer.register_module(name, self)


class ProgressLine(TrainerHookBase):
    """A ``post_steps`` hook: one line per collected batch through ``say`` (e.g. ``print``).

    The line: frames collected of the total, optimisation steps, the latest update's losses (with an
    :class:`AgentOptimizationStepper`) and the seconds since :meth:`register`. Use it with the
    Trainer's ``progress_bar=False``.

    Args:
        say: called with each line.
        every: say every ``every``-th batch.
    """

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

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict) -> None:
        return None

    def register(self, trainer, name: str = "progress_line") -> None:
        self.trainer, self._start = trainer, time.monotonic()
        trainer.register_op("post_steps", self)
        trainer.register_module(name, self)


class SelectStoredKeys(TrainerHookBase):
    """A ``batch_process`` hook: the collected batch reduced to the stored keys (pixels as ``uint8``)."""

    def __init__(self, keys: Sequence[NestedKey]):
        self.keys = list(keys)

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        return to_storage(batch, self.keys)

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict) -> None:
        return None

    def register(self, trainer, name: str = "select_stored_keys") -> None:
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)
