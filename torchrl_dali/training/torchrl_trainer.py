"""Hooks that plug an agent into TorchRL's generic :class:`~torchrl.trainers.Trainer`.

The Trainer sums the ``loss_*`` entries of one loss module and steps one optimiser;
an agent has four losses on disjoint parameter groups, per-group gradient clipping and
a slow critic. :class:`AgentOptimizationStepper` replaces the Trainer's optimisation
step by :meth:`Agent.update` (all of that); :class:`SelectStoredKeys` keeps only what
the replay buffer needs. TorchRL's own :class:`~torchrl.trainers.ReplayBufferTrainer`
does the extend / sample, and the Trainer waits for ``collector.init_random_frames``
(the random prefill) before the first update::

    trainer = Trainer(collector=collector, total_frames=N, frame_skip=1, optim_steps_per_batch=50,
                      loss_module=agent.world_model_loss, optimizer=agent.optimizer(),
                      optimization_stepper=AgentOptimizationStepper(agent))
    SelectStoredKeys(stored_keys("observation", ["gravity", "actuator_strength"])).register(trainer)
    ReplayBufferTrainer(replay, batch_size=None).register(trainer)
    trainer.train()

>>> import torch
>>> from tensordict import TensorDict
>>> hook = SelectStoredKeys(["observation"])
>>> hook(TensorDict({"observation": torch.zeros(2, 3), "belief": torch.zeros(2, 8)}, [2])).keys()
_StringKeys(dict_keys(['observation']))
"""

from __future__ import annotations

from collections.abc import Sequence

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.trainers.trainers import OptimizationStepper, TrainerHookBase

from torchrl_dali.training.replay import from_storage, to_storage

__all__ = ["AgentOptimizationStepper", "SelectStoredKeys"]


class AgentOptimizationStepper(OptimizationStepper):
    """One Trainer optimisation step = :meth:`Agent.update` on the sampled ``[B, T]`` sequences.

    Args:
        agent: the :class:`~torchrl_dali.agent.Agent`; the Trainer's ``optimizer`` must be
            ``agent.optimizer()`` (its parameter groups).
    """

    def __init__(self, agent):
        self.agent = agent

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        if trainer.optimizer is None:
            raise RuntimeError("AgentOptimizationStepper needs the Trainer's optimizer=agent.optimizer()")
        losses = self.agent.update(from_storage(sub_batch), trainer.optimizer)
        return TensorDict({k: v for k, v in losses.items() if k.startswith("loss_")}, [])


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
