"""Put DALI into your own training loop: every piece built by hand, a few hundred updates.

    python examples/compose_loss.py                 # DALI-S-chi on walker-walk, 300 updates
    python examples/compose_loss.py --trainer       # the same pieces inside TorchRL's Trainer

Reads top to bottom: env -> agent (world model, context encoder, policy, losses) ->
collector -> replay buffer of sequences -> losses and optimiser -> loop. The full
script with checkpoints, logging and evaluation is ``examples/train.py``
(``torchrl_dali.training.loop.Training``); this one shows what it is made of.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage
from torchrl.envs.utils import ExplorationType

from torchrl_dali.agent import make_agent
from torchrl_dali.data.history_slices import HistoryReplayBuffer, HistorySliceSampler
from torchrl_dali.envs import make_env

parser = argparse.ArgumentParser(description="DALI by hand: env, policy, collector, replay, losses")
parser.add_argument("--variant", default="dali-s-x")
parser.add_argument("--task", default="walker-walk")
parser.add_argument("--updates", type=int, default=300)
parser.add_argument("--trainer", action="store_true", help="run the updates inside torchrl.trainers.Trainer")
parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1; 0: torch's own default)")
args = parser.parse_args()
# A tiny model gains nothing from intra-op threads, and on a shared CPU torch's default (one per core) made this
# script many times slower (benchmarks/bench_threads.py --compose-loss; torchrl_dali/threads.py): choose one.
if args.threads:
    torch.set_num_threads(args.threads)
torch.manual_seed(0)

# --- 1. a contextual env: a new physical context (gravity, actuator strength) every episode --------
B, L, K = 8, 16, 16  # batch of sequences, world-model steps per sequence, context window
FRAMES_PER_BATCH, PREFILL = 100, 1000
env = make_env(args.task, modality="featurized", contexts="double", seed=0)

# --- 2. the agent: world model, context encoder g_phi, forward model, actor, critic and losses -------
agent = make_agent(args.variant, env, size="tiny", window=K, encoder_hidden=64, horizon=10)
env = agent.prime_env(env)  # zeros for the policy's recurrent entries (z, h, previous action, K-window) at reset
# agent.policy: a TensorDictModule that pushes [o_t, a_{t-1}] into its window, infers c_t = g_phi(window),
# filters z_t, h_t with the world model and samples a_t. agent.world_model_loss is DALIWorldModelLoss:
# the DreamerV3 world-model terms (c_t detached) + L_FD + lambda_cross * L_cross (theta detached).

# --- 3. a TorchRL collector driven by that policy (random actions for the first PREFILL steps) -------
collector = Collector(
    env,
    agent.policy,
    frames_per_batch=FRAMES_PER_BATCH,
    total_frames=-1,
    init_random_frames=PREFILL,
    exploration_type=ExplorationType.RANDOM,
)

# --- 4. a replay buffer of sequences that never cross an episode end --------------------------------
T = agent.sample_length(L)  # L world-model steps + the K - 1 steps of window history before them
# HistorySliceSampler: TorchRL's SliceSampler of the L world-model steps (any start, step 0 included), plus the
# agent.history = K - 1 steps before them, zero-padded before the episode start (HistoryReplayBuffer pads them).
replay = HistoryReplayBuffer(
    storage=LazyTensorStorage(100_000),
    sampler=HistorySliceSampler(
        slice_len=T - agent.history,
        history=agent.history,
        end_key=("next", "done"),
        traj_key=None,
        strict_length=True,
        init_key=None,  # keep the stored episode starts: do not mark every slice start is_init
        output_layout="batch_time",
    ),
    batch_size=B * (T - agent.history),
)
KEEP = ["observation", "action", "is_init", ("context", "gravity"), ("context", "actuator_strength")]
KEEP += [("next", k) for k in ("observation", "reward", "done", "terminated", "truncated")]
KEEP += [("next", "context", "gravity"), ("next", "context", "actuator_strength")]


def store(batch: TensorDictBase) -> None:
    # The policy's recurrent entries are not stored: the loss restarts h, z at zero and rebuilds the windows.
    replay.extend(batch.select(*KEEP))


# --- 5. one optimiser, a parameter group (and learning rate) per module -----------------------------
optimizer = agent.optimizer()  # world_model, context (alpha_g), actor, critic


def update(sample: TensorDictBase) -> TensorDictBase:
    """One update, spelled out (agent.update(sample, optimizer) does the same)."""
    wm_losses, wm_out = agent.world_model_loss(sample)  # world model + L_FD (+ L_cross)
    actor_losses, imagined = agent.actor_loss(agent.actor_loss.start_states(wm_out))  # imagination, c fixed
    value_losses, _ = agent.value_loss(imagined.detach())
    losses = wm_losses.apply(lambda v: v.reshape(())).update(actor_losses).update(value_losses)
    total = sum(v for k, v in losses.items() if k.startswith("loss_"))  # the groups are disjoint
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    agent.clip_gradients()
    optimizer.step()
    agent.target_updater.step()  # slow critic
    return losses.detach()


UPDATES_PER_BATCH = 50  # train ratio = 50 * B * L / FRAMES_PER_BATCH replayed steps per env step
start = time.time()
if not args.trainer:
    updates = 0
    for batch in collector:
        store(batch)
        if len(replay) < PREFILL:
            continue
        for _ in range(UPDATES_PER_BATCH):
            losses = update(replay.sample())
            updates += 1
        print(
            f"{updates:4d} updates  world model {losses['loss_model_reco'] + losses['loss_model_reward']:.3f}  "
            f"L_FD {losses.get('loss_forward_dynamics', torch.zeros(())):.3f}  actor {losses['loss_actor']:.4f}  "
            f"value {losses['loss_value']:.3f}  ({time.time() - start:.0f} s)",
            flush=True,
        )
        if updates >= args.updates:
            break
    collector.shutdown()
else:
    # --- the same pieces in TorchRL's Trainer: the agent's update is the optimisation stepper ------
    from torchrl.trainers import Trainer

    from torchrl_dali.training.torchrl_trainer import (
        AgentOptimizationStepper,
        ProgressLine,
        SelectStoredKeys,
        SliceReplayBufferTrainer,
    )

    trainer = Trainer(
        collector=collector,
        total_frames=PREFILL + FRAMES_PER_BATCH * max(1, args.updates // UPDATES_PER_BATCH),
        frame_skip=1,
        optim_steps_per_batch=UPDATES_PER_BATCH,
        loss_module=agent.world_model_loss,
        optimizer=optimizer,
        optimization_stepper=AgentOptimizationStepper(agent),
        progress_bar=False,  # (its bar redraws each update twice: a log shows every line twice)
    )
    SelectStoredKeys(KEEP).register(trainer)  # "batch_process": drop the recurrent entries
    # "batch_process": extend; "process_optim_batch": sample (TorchRL's ReplayBufferTrainer without its
    # deprecated post_loss priority hook). The Trainer starts updating once the collector's
    # init_random_frames (the random prefill) are in.
    SliceReplayBufferTrainer(replay, batch_size=None).register(trainer)
    ProgressLine(lambda line: print(line, flush=True)).register(trainer)  # "post_steps": a line per batch
    trainer.train()  # (shuts the collector down at the end)
    print(
        f"Trainer: {trainer.collected_frames} frames, {trainer._optim_count} optimisation steps "
        f"({time.time() - start:.0f} s)"
    )
