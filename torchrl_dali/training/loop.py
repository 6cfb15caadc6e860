"""The training loop of Algorithm 1 on TorchRL parts, with exact checkpoint / resume.

:class:`Training` wires, for a :class:`~torchrl_dali.training.config.TrainConfig`: the env
(:func:`~torchrl_dali.envs.make_env`; with ``num_envs > 1`` a TorchRL ``SerialEnv`` / ``ParallelEnv``,
:func:`build_training_env`), a TorchRL :class:`~torchrl.collectors.Collector` driven by the agent's policy
(random for the first ``prefill_episodes``), the sequence replay buffer (:mod:`~torchrl_dali.training.replay`),
:meth:`Agent.update <torchrl_dali.agent.Agent.update>` with one Adam of a parameter group per module,
TorchRL's :class:`~torchrl.trainers.algorithms.DreamerV3UpdateRatio` (``train_ratio / (B * L)`` updates
per env step), logging, the periodic evaluation by the evaluator it is handed, NaN / inf detection and
checkpoints.

**Resume** (docs/training.md, "Checkpoint and resume"): a periodic checkpoint ends an episode in every env
and holds the models, optimiser, schedule, counters, random states, replay chunks and each env's draw state
(:mod:`~torchrl_dali.training.env_state`), so that the resumed run continues the interrupted one step for
step. **Stop signals** (``run(handle_signals=True)``): SIGTERM / SIGINT stop at the next update or batch end
with a checkpoint there, mid-episode if need be (the envs' physics and the collector's carried tensordict);
:attr:`Counters.phase` records what is left of the batch's work, which a resume finishes first.

>>> import tempfile
>>> from torchrl_dali.training.config import make_config
>>> cfg = make_config("dreamer-dr", "walker-walk", preset="test", overrides=["total_steps=80"])
>>> run = Training(cfg, tempfile.mkdtemp())
>>> summary = run.run()
>>> summary["env_steps"], summary["updates"] > 0, run.checkpoints.exists()
(80, True, True)
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import random
import signal
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import ExplorationType
from torchrl.trainers.algorithms import DreamerV3UpdateRatio

from torchrl_dali._constants import CHECKPOINT_DIR
from torchrl_dali.agent import Agent, make_agent
from torchrl_dali.devices import resolve_device
from torchrl_dali.envs import ContextSet, make_env
from torchrl_dali.training import env_state
from torchrl_dali.training.checkpoint import CheckpointManager
from torchrl_dali.training.config import TrainConfig
from torchrl_dali.training.context_monitor import ContextMonitor, progress_text
from torchrl_dali.training.faults import no_space_guard
from torchrl_dali.training.loggers import Progress, make_logger, truncate_csv_logs
from torchrl_dali.training.replay import from_storage, make_replay_buffer, stored_keys, to_storage
from torchrl_dali.training.resume import load_optimizer_state, record_session, resumed_config_changes
from torchrl_dali.training.run_lock import RunLock, release_on_error

__all__ = [
    "Training",
    "Counters",
    "NonFiniteLossError",
    "lr_key_of",
    "build_env",
    "build_agent",
    "seeded_env_and_agent",
    "build_training_env",
    "env_seeds",
]

#: An evaluator of :class:`Training`, called as :func:`torchrl_dali.evaluation.evaluate` (results with ``.mean``).
Evaluator = Callable[..., Sequence[Any]]

#: The losses shown on the progress bar (when present).
MAIN_LOSSES = ("loss_model_reco", "loss_model_reward", "loss_forward_dynamics", "loss_actor", "loss_value")


class NonFiniteLossError(RuntimeError):
    """A loss became NaN or inf; training stopped before writing another checkpoint.

    Attributes:
        loss: the loss's name; update: the update (1-based) that produced it; env_steps: env steps collected;
        checkpoint_steps: env steps of the last good checkpoint (``None``: none written yet).

    Examples:
        >>> from pathlib import Path
        >>> from torchrl_dali.training import NonFiniteLossError
        >>> error = NonFiniteLossError("loss_model_reco", float("nan"), update=12, env_steps=600,
        ...                            checkpoint_steps=None, checkpoint_path=Path("runs/x/checkpoints/state.pt"))
        >>> print(error)
        loss_model_reco is nan at update 12 (env step 600); training stopped, no checkpoint had been written yet: ...
    """

    def __init__(self, loss, value, update, env_steps, checkpoint_steps, checkpoint_path, config=None):
        self.loss, self.value, self.update, self.env_steps = loss, value, update, env_steps
        self.checkpoint_steps = checkpoint_steps
        key = lr_key_of(loss)
        lower = ""
        if config is not None:
            now = getattr(config.agent, key.removeprefix("agent."))
            lower = f" --set {key}={now / 10:.3g} (now {now:g})"
        if checkpoint_steps is not None:
            kept = (
                f"the last good checkpoint ({checkpoint_path}, env step {checkpoint_steps}) is kept: resume from it "
                f"with a lower learning rate, e.g. torchrl-dali train --run-dir {Path(checkpoint_path).parent.parent} "
                f"--resume{lower} (learning rates, Adam eps and gradient clips may change on resume)"
            )
        else:
            example = lower or f" {key}"
            kept = f"no checkpoint had been written yet: start again with a lower learning rate, e.g.{example}"
        super().__init__(f"{loss} is {value} at update {update} (env step {env_steps}); training stopped, {kept}")


def lr_key_of(loss: str) -> str:
    """The learning rate of the parameters a loss trains (``loss_actor`` -> ``agent.lr_actor``, ...)."""
    if loss.startswith("loss_actor"):
        return "agent.lr_actor"
    if loss.startswith("loss_value"):
        return "agent.lr_critic"
    if loss.startswith(("loss_forward_dynamics", "loss_cross")):
        return "agent.lr_context"
    return "agent.lr_world_model"


@dataclass
class Counters:
    """Progress of a run (saved in checkpoints)."""

    env_steps: int = 0
    updates: int = 0
    episodes: int = 0
    last_return: float | None = None
    next_log: int = 0
    next_eval: int = 0
    next_checkpoint: int = 0
    elapsed: float = 0.0  # wall-clock seconds over all sessions, up to the last checkpoint
    checkpoint_steps: int | None = None
    next_episode: int = 0  # the next replay episode id (num_envs > 1)
    next_probe: int = 0  # env step of the next probe of ĉ (context_monitor)
    # Where the work on the latest collected batch stands ("": done; "train", "evaluate", "probe": a signal stopped
    # it there and a resume finishes it first), its updates still owed, its update count, whether it ended an episode.
    phase: str = ""
    owed_updates: int = 0
    batch_updates: int = 0
    batch_boundary: bool = False


def build_env(config: TrainConfig, seed: int | None = None):
    """The training env of ``config`` (``make_env`` with its task, modality, contexts, action repeat, truncation)."""
    seed = config.seed if seed is None else seed
    return make_env(config.task, modality=config.modality, contexts=config.contexts, seed=seed,
                    action_repeat=config.action_repeat, context_seed=config.context_seed,
                    max_episode_steps=config.max_episode_steps)  # fmt: skip


def env_seeds(config: TrainConfig) -> list[int]:
    """The seed of each of the ``num_envs`` envs: ``seed`` for env 0, then streams derived from ``(seed, i)``."""
    derived = [int(np.random.SeedSequence([config.seed, i]).generate_state(1)[0]) for i in range(1, config.num_envs)]
    return [config.seed, *derived]


def _draw_state_env(config: TrainConfig, seed: int) -> env_state.DrawStateEnv:
    return env_state.DrawStateEnv(build_env(config, seed=seed))


def build_training_env(config: TrainConfig):
    """The ``num_envs`` envs as one ``SerialEnv`` / ``ParallelEnv`` (``env_backend``) of ``DrawStateEnv``s."""
    makers = [functools.partial(_draw_state_env, config, seed) for seed in env_seeds(config)]
    if config.env_backend == "serial":
        return SerialEnv(config.num_envs, makers)
    # num_threads: keep the learner's torch threads (ParallelEnv would lower them by its number of workers)
    return ParallelEnv(config.num_envs, makers, num_threads=torch.get_num_threads())


def build_agent(config: TrainConfig, env, *, device: str | torch.device | None = None, compile: bool = True) -> Agent:
    """``make_agent`` with the config's variant, model size, window and agent settings, on ``device`` (``None``:
    the CPU), compiled as ``config.compile`` asks unless ``compile=False``."""
    overrides = dataclasses.asdict(config.agent)
    agent = make_agent(config.variant, env, size=config.model, window=config.window, device=device, **overrides)
    if compile and config.compile != "none":
        agent.compile(config.compile)  # lazy: nothing compiles before the first update
    return agent


def seeded_env_and_agent(config: TrainConfig, *, device: str | torch.device | None = None) -> tuple[Any, Agent]:
    """The env and agent a new run starts from (torch, NumPy and ``random`` seeded with ``config.seed`` first)."""
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    env = build_env(config)
    return env, build_agent(config, env, device=device)


class Training:
    """One training run (the module docstring says what it wires and how it resumes).

    Args:
        config: the run's :class:`TrainConfig`.
        run_dir: where ``config.json``, ``checkpoints/``, ``logs/`` (and a memmap replay) go.
        resume: continue the run saved in ``run_dir`` (its config may differ only in
            :data:`~torchrl_dali.training.config.RESUMABLE_KEYS`: :mod:`~torchrl_dali.training.resume`).
        record_losses: keep every update's losses in :attr:`loss_history` (tests).
        evaluate: the evaluator of the periodic evaluation on training contexts, called as
            :func:`torchrl_dali.evaluation.evaluate` (pass that one); needed when ``config.eval_every > 0``.

    Raises:
        FileNotFoundError: ``resume`` without a checkpoint in ``run_dir``.
        FileExistsError: a fresh run in a directory that holds a checkpoint.
        ValueError: a bad config, ``eval_every > 0`` without ``evaluate``, a config that differs from the
            saved one, episodes shorter than a replay slice, or (naming the file) a bad ``state.pt`` or chunk.
        ImportError: the configured logger's backend is not installed.
        NoSpaceError: the disk is full (also from :meth:`run`).
        RunLockedError: another process holds ``run_dir``'s lock (held from construction until :meth:`close`).

    Examples:
        Train a micro Dreamer-DR for 80 env steps, then resume it with a larger budget:

        >>> import tempfile
        >>> from torchrl_dali.training import Training, make_config
        >>> run_dir = tempfile.mkdtemp()
        >>> config = make_config("dreamer-dr", "walker-walk", preset="test", overrides=["total_steps=80"])
        >>> run = Training(config, run_dir)
        >>> run.run()["env_steps"], run.checkpoints.exists()
        (80, True)
        >>> run.close()
        >>> longer = make_config("dreamer-dr", "walker-walk", preset="test", overrides=["total_steps=120"])
        >>> resumed = Training(longer, run_dir, resume=True)  # continues from the checkpoint at step 80
        >>> resumed.run()["env_steps"]
        120
        >>> resumed.close()
    """

    @release_on_error
    def __init__(self, config: TrainConfig, run_dir: str | os.PathLike, *, resume: bool = False,
                 record_losses: bool = False, evaluate: Evaluator | None = None):  # fmt: skip
        self.config = cfg = config.validate()
        if cfg.eval_every and evaluate is None:
            raise ValueError(
                f"eval_every={cfg.eval_every} evaluates the agent on training contexts, which needs an evaluator: "
                "pass evaluate=torchrl_dali.evaluation.evaluate (deterministic zero-shot episodes), or set eval_every=0"
            )
        self.evaluator = evaluate  #: the evaluator of the periodic evaluation (``None``: ``eval_every`` is 0)
        self.run_dir = Path(run_dir)
        self._run_lock = RunLock(self.run_dir, purpose="training").acquire()  # before anything is read or written
        self.checkpoints = CheckpointManager(self.run_dir / CHECKPOINT_DIR)
        state, changes = None, {}  # changes: resumable keys changed on resume (config_history.jsonl)
        if resume:
            state = self.checkpoints.load()  # (state.pt unreadable: state.prev.pt and a warning; both: a ValueError)
            changes = resumed_config_changes(state, self.checkpoints.loaded_path, cfg, self.run_dir)
        elif self.checkpoints.exists():
            raise FileExistsError(
                f"{self.run_dir} already holds a checkpoint: resume it (--resume) or pick another run directory"
            )
        #: the state file this run continues from (``None``: a fresh start)
        self.resumed_from: Path | None = self.checkpoints.loaded_path if state is not None else None
        self.counters = Counters(next_log=cfg.log_every, next_eval=cfg.eval_every or 0,
                                 next_checkpoint=cfg.checkpoint_every, next_probe=cfg.probe_interval)  # fmt: skip
        if state is not None:
            try:
                self.counters = Counters(**state["counters"])
            except TypeError as error:
                raise ValueError(
                    f"{self.checkpoints.loaded_path}: invalid counters in the checkpoint: {error}"
                ) from None
        self._run_id = (state or {}).get("logger", {}).get("run_id") or (
            f"{self.run_dir.name}-{os.getpid()}-{int(time.time())}"
        )
        self.logger = make_logger(cfg.logger, self.run_dir, config=cfg.to_dict(), project=cfg.wandb_project,
                                  online=cfg.wandb_online, run_id=self._run_id,
                                  resume_step=self.counters.env_steps)  # fmt: skip
        self.device = resolve_device(cfg.device)
        env, self.agent = seeded_env_and_agent(cfg, device=self.device)  # on its device before an optimizer
        self.snapshot: env_state.ResetSnapshot | None = None
        if cfg.num_envs == 1:
            self.env = self.agent.prime_env(env)
            self.snapshot = env_state.ResetSnapshot()
            self.env.append_transform(self.snapshot)
        else:  # the single env above only gave the agent its specs
            env.close()
            primer = self.agent.primer()
            primer.expand_specs = True  # the policy's entries, per env of the batch
            self.env = TransformedEnv(build_training_env(cfg), primer)
        self._episode_ids = torch.full((cfg.num_envs,), -1, dtype=torch.long)  # each env's current episode
        agent = self.agent
        self.modules = nn.ModuleDict(
            {"world_model_loss": agent.world_model_loss, "actor_loss": agent.actor_loss, "value_loss": agent.value_loss}
        )
        self.sample_length = agent.sample_length(cfg.sequence_length)
        if cfg.episode_length < self.sample_length - agent.history:  # the history may be zero-padded
            raise ValueError(
                f"episodes of {cfg.episode_length} steps are shorter than a replay slice of "
                f"{self.sample_length - agent.history} world-model steps "
                f"(sequence_length={cfg.sequence_length}): lower sequence_length, or raise max_episode_steps"
            )
        self.optimizer = agent.optimizer()
        self.schedule = DreamerV3UpdateRatio(cfg.updates_per_env_step)
        interleaved = cfg.num_envs > 1  # the envs' episodes interleave in the storage
        names = ContextSet.from_name(cfg.task, "default").names
        self.keys = stored_keys(agent.policy.obs_key, names, episode_keys=interleaved)
        self.replay = make_replay_buffer(sample_length=self.sample_length, batch_size=cfg.batch_size,
                                         capacity=cfg.replay_capacity or cfg.total_steps, storage=cfg.replay_storage,
                                         scratch_dir=self.run_dir / "replay_storage", interleaved=interleaved,
                                         history=agent.history)  # fmt: skip
        self.pending: list[TensorDictBase] = []  # stored steps since the last checkpoint
        self.loss_keys: list[str] | None = None
        self._loss_sum: torch.Tensor | None = None
        self._loss_count = 0
        self._last_losses: torch.Tensor | None = None
        self.loss_history: list[torch.Tensor] | None = [] if record_losses else None
        self.eval_history: list[tuple[int, float]] = []
        self._rng: dict[str, Any] | None = None  # to restore after building the collector
        self._collected = self._stop_requested = self._mid_episode = self._warned_lockstep = False
        self._abort_ok = False  # a stop signal may abandon the work in progress (an evaluation, a probe)
        self._episode_state: dict[str, Any] | None = None  # the episode in progress at a signal's checkpoint
        self._session_updates = self._session_batches = 0  # (this process's counts: the stop time estimate)
        #: wall seconds per phase of the loop in this process (collect, store, update, log_eval, checkpoint)
        self.timings = dict.fromkeys(("collect", "store", "update", "log_eval", "checkpoint"), 0.0)
        #: the in-training probe of ĉ (DALI variants, ``probe_every``); its wall seconds (within log_eval)
        self.monitor = ContextMonitor(agent, cfg.task, seed=cfg.seed) if cfg.probe_interval else None
        self.monitor_time, self.probe_scores, self._probe_text = 0.0, {}, ""
        if state is not None:
            try:
                self._load(state)
            except BaseException:
                self.close()
                raise
        # On every start drop the CSV rows logged after the step this session starts from (one uninterrupted log).
        truncate_csv_logs(self.run_dir, self.counters.env_steps if state is not None else None)
        self._write_config()
        record_session(self.run_dir, "resume" if state is not None else "start", self.counters.env_steps, changes)

    # ------------------------------------------------------------------ state
    def start_text(self) -> str:
        """One line: the checkpoint file, env step and update count this run continues from, or a fresh start."""
        c = self.counters
        if self.resumed_from is None:
            return f"starting fresh: no checkpoint in {self.checkpoints.directory}"
        where = []
        if self._episode_state is not None:
            steps = self._episode_state["carrier"]["data"].get("step_count")
            where.append("mid-episode" if steps is None else f"mid-episode, step {int(steps.reshape(-1)[0])}")
        if c.owed_updates:
            where.append(f"{c.owed_updates} of the last batch's {c.batch_updates} updates to do")
        elif c.phase:
            where.append(f"the last batch's {'evaluation' if c.phase == 'evaluate' else c.phase} to redo")
        detail = f" ({'; '.join(where)})" if where else ""
        return (
            f"resuming from {self.resumed_from}: env step {c.env_steps}{detail}, {c.updates} updates, "
            f"{c.episodes} episodes"
        )

    def _write_config(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        tmp = self.run_dir / ".config.json.tmp"
        with no_space_guard(self.run_dir / "config.json"):
            tmp.write_text(json.dumps(self.config.to_dict(), indent=2, default=str))
            os.replace(tmp, self.run_dir / "config.json")

    def state_dict(self) -> dict[str, Any]:
        """Everything a checkpoint holds except the replay steps (those go to chunks)."""
        return {
            "config": self.config.to_dict(),
            "counters": dataclasses.asdict(self.counters),
            "modules": self.modules.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "schedule": self.schedule.state_dict(),
            "rng": env_state.capture_rng(),
            "env": self._draw_states(),
            "log": {"keys": self.loss_keys, "sum": self._loss_sum, "count": self._loss_count},
            "eval_history": [list(e) for e in self.eval_history],
            "logger": {"run_id": self._run_id},
            "episode": self._episode_state,
        }

    def _load(self, state: dict[str, Any]) -> None:
        path, n = self.checkpoints.loaded_path, self.config.num_envs
        try:
            self.modules.load_state_dict(state["modules"])
            load_optimizer_state(self.optimizer, state["optimizer"])  # the config's lr / eps (may change on resume)
            self.schedule.load_state_dict(state["schedule"])
        except (RuntimeError, KeyError, TypeError, ValueError) as error:
            first = (str(error).splitlines() or [""])[0][:300]
            raise ValueError(f"{path}: the checkpoint does not fit the run its config builds: {first}") from None
        for chunk in self.checkpoints.replay_chunks(state):  # (an unreadable chunk: a ValueError naming it)
            self.replay.extend(chunk)
        if len(self.replay) != state["replay"]["count"] and not self.config.replay_capacity:
            raise ValueError(
                f"{path}: replay restored {len(self.replay)} steps, the checkpoint lists {state['replay']['count']}"
            )
        envs = state["env"]
        envs = [envs] if isinstance(envs, dict) else envs  # (single-env checkpoints before num_envs existed)
        self._episode_state = state.get("episode")  # a run stopped mid-episode: restored by _make_collector
        if self._episode_state is not None:
            self._episode_ids = self._episode_state["episode_ids"].clone()
        elif envs is not None and all(e is not None for e in envs):
            if len(envs) != n:
                raise ValueError(f"the checkpoint holds the draw states of {len(envs)} envs, not {n}")
            self._restore_draw_states(envs)
            self._collected = False
        log = state["log"]
        self.loss_keys, self._loss_sum, self._loss_count = log["keys"], log["sum"], log["count"]
        self.eval_history = [tuple(e) for e in state["eval_history"]]
        self._rng = state["rng"]

    def save(self, collector: Collector | None = None) -> Path:
        """Writes a checkpoint: at an episode boundary, or (``collector``: the one running) where the loop stands,
        with the episode in progress."""
        self._episode_state = None if collector is None else self._capture_episode(collector)
        self.counters.checkpoint_steps = self.counters.env_steps
        self.counters.elapsed += time.monotonic() - self._session_start
        self._session_start = time.monotonic()
        path = self.checkpoints.save(self.state_dict(), self.pending)
        self.pending = []
        return path

    def _capture_episode(self, collector: Collector) -> dict[str, Any]:
        """Each env's episode in progress, the collector's carried tensordict and the episode ids."""
        carrier = collector._carrier  # (TorchRL's name for the tensordict carried from one step to the next)
        single = self.snapshot is not None
        envs = [env_state.episode_state(self.env)] if single else env_state.episode_states(self.env.base_env)
        return {
            "envs": envs,
            "carrier": {"batch_size": list(carrier.batch_size), "data": carrier.to_dict()},
            "episode_ids": self._episode_ids.clone(),
        }

    def _restore_episode(self, collector: Collector) -> None:
        """Puts :attr:`_episode_state` into the envs and ``collector`` (built, hence reset once, just before)."""
        saved = self._episode_state
        envs = saved["envs"]
        if len(envs) != self.config.num_envs:
            raise ValueError(f"the checkpoint holds the episodes of {len(envs)} envs, not {self.config.num_envs}")
        if self.snapshot is not None:
            env_state.restore_episode_state(self.env, envs[0])
        else:
            env_state.restore_episode_states(self.env.base_env, envs)
        carrier = TensorDict.from_dict(saved["carrier"]["data"], batch_size=saved["carrier"]["batch_size"])
        missing = set(collector._carrier.keys(True, True)) - set(carrier.keys(True, True))
        if missing:
            raise ValueError(
                f"the checkpoint's episode in progress does not fit the collector of this run: it lacks "
                f"{sorted(map(str, missing))}"
            )
        collector._carrier.update(carrier)  # (with the last step's action, which a fresh reset has not)

    def _draw_states(self) -> list[dict[str, Any] | None] | None:
        """Each env's draw state before its latest reset (``None``: not reset yet)."""
        if self.snapshot is not None:
            return None if self.snapshot.snapshot is None else [self.snapshot.snapshot]
        if self.env.base_env.is_closed:
            return None
        states = env_state.draw_snapshots(self.env.base_env)
        return None if any(s is None for s in states) else states

    def _restore_draw_states(self, states: list[dict[str, Any]]) -> None:
        if self.snapshot is not None:
            env_state.restore_draw_state(self.env, states[0])
        else:
            env_state.restore_draw_snapshots(self.env.base_env, states)

    def close(self) -> None:
        """Closes the envs (stops the workers of ``env_backend="parallel"``) and releases the run directory's lock."""
        if not self.env.is_closed:
            self.env.close()
        self._run_lock.release()

    # ------------------------------------------------------------------ loop
    def _make_collector(self) -> Collector:
        cfg, c = self.config, self.counters
        states = self._draw_states() if self._collected and self._episode_state is None else None
        if states is not None:
            # A previous run() left the envs reset into their next episodes: the new collector resets them
            # again, so make that reset draw the same episodes.
            self._restore_draw_states(states)
        rng = self._rng if self._rng is not None else env_state.capture_rng()
        prefill = max(0, cfg.prefill_steps - c.env_steps)
        collector = Collector(self.env, self.agent.policy, frames_per_batch=cfg.frames_per_batch,
                              total_frames=cfg.total_steps - c.env_steps, init_random_frames=prefill or None,
                              exploration_type=ExplorationType.RANDOM, policy_device=self.device, env_device="cpu",
                              storing_device="cpu")  # fmt: skip
        if self._episode_state is not None:  # a run stopped mid-episode: continue that episode, not the new one
            self._restore_episode(collector)
        env_state.restore_rng(rng)  # building the collector (a reset, a policy probe) must not move the streams
        self._rng, self._collected = None, True
        return collector

    def run(self, max_env_steps: int | None = None, *, time_limit: float | None = None,
            handle_signals: bool = False) -> dict[str, Any]:  # fmt: skip
        """Collects and trains until ``total_steps`` (or ``max_env_steps``, at an episode boundary).

        Args:
            max_env_steps: stop (with a checkpoint) at the first episode boundary at or after this many
                env steps; ``None``: run to ``total_steps``.
            time_limit: stop after the collected batch during which this many seconds have passed (a
                checkpoint only if that batch ends an episode). For time-budgeted benchmarks.
            handle_signals: on SIGINT / SIGTERM, stop before the next update or after the batch being collected
                (an evaluation or probe in progress is abandoned and redone on resume), write a checkpoint there,
                mid-episode if need be, and return; a second signal raises ``KeyboardInterrupt`` at once.

        Returns:
            A summary: ``env_steps``, ``updates``, ``episodes``, ``last_return``, ``finished``,
            ``stopped``, ``eval_history``, ``elapsed`` (seconds).

        Raises:
            NonFiniteLossError: a loss became NaN or inf (no checkpoint is written after it).
        """
        cfg, c, timings, clock = self.config, self.counters, self.timings, time.perf_counter
        self._session_start = time.monotonic()
        deadline = None if time_limit is None else time.monotonic() + time_limit
        if self._mid_episode:
            raise RuntimeError(
                "this run stopped mid-episode (time_limit): continue from its last checkpoint with "
                "Training(config, run_dir, resume=True)"
            )
        if c.env_steps >= cfg.total_steps and not c.phase:
            return self.summary(stopped=False)
        self._stop_requested = False
        previous_handlers = self._install_signals() if handle_signals else {}
        progress = Progress(cfg.total_steps, c.env_steps, enabled=cfg.progress)
        collector = self._make_collector() if c.env_steps < cfg.total_steps else None
        stopped = False
        try:
            batch_start = clock()
            if c.phase:  # a signal stopped the work on the last batch: finish it first
                stopped = self._finish_batch(collector, progress, max_env_steps, deadline, batch_start)
            for data in collector if collector is not None and not stopped else ():
                t_collected = clock()
                timings["collect"] += t_collected - batch_start
                self._session_batches += 1
                at_boundary = self._observe(data)
                n_updates = 0
                if c.env_steps >= cfg.prefill_steps:
                    n_updates = self.schedule(c.env_steps) + (cfg.pretrain_updates if c.updates == 0 else 0)
                c.phase, c.owed_updates, c.batch_updates, c.batch_boundary = "train", n_updates, n_updates, at_boundary
                timings["store"] += clock() - t_collected
                if self._finish_batch(collector, progress, max_env_steps, deadline, batch_start):
                    stopped = True
                    break
                batch_start = clock()
        finally:
            if collector is not None:
                collector.shutdown(close_env=False)
            progress.close()
            for sig, handler in previous_handlers.items():
                signal.signal(sig, handler)
        return self.summary(stopped=stopped)

    def _finish_batch(self, collector, progress: Progress, max_env_steps, deadline, batch_start: float) -> bool:
        """The latest batch's work from where :attr:`Counters.phase` stands (owed updates, logging, evaluation,
        probe, checkpoint); ``True``: the run stops here (a signal, ``max_env_steps`` or ``time_limit``)."""
        cfg, c, timings, clock = self.config, self.counters, self.timings, time.perf_counter
        at_boundary = c.batch_boundary
        t_start = clock()
        if c.phase == "train":
            done = self._train(c.owed_updates)
            c.owed_updates -= done
            t_updated = clock()
            timings["update"] += t_updated - t_start
            if c.owed_updates:  # a signal before one of the updates
                return self._stop_here(collector, at_boundary)
            self._maybe_log(progress, c.batch_updates, done, t_updated - t_start, t_updated - batch_start)
            c.phase = "evaluate"
        t_logged = clock()
        try:
            if c.phase == "evaluate":
                self._maybe_evaluate(progress)
                c.phase = "probe"
            if c.phase == "probe":
                self._maybe_probe()
                c.phase = ""
        except _Abandoned:  # a signal during the evaluation or probe: redone on resume
            timings["log_eval"] += clock() - t_logged
            return self._stop_here(collector, at_boundary)
        t_evaluated = clock()
        timings["log_eval"] += t_evaluated - t_logged
        c.owed_updates, c.batch_updates, c.batch_boundary = 0, 0, False
        stop = self._stop_requested or (max_env_steps is not None and c.env_steps >= max_env_steps)
        end = c.env_steps >= cfg.total_steps
        if at_boundary and (end or stop or (cfg.checkpoint_every and c.env_steps >= c.next_checkpoint)):
            c.next_checkpoint = c.env_steps + cfg.checkpoint_every  # before save: a resume must not add one
            self.save()
        timings["checkpoint"] += clock() - t_evaluated
        if end:
            return False
        if at_boundary and stop:
            return True
        if self._stop_requested:  # mid-episode
            return self._stop_here(collector, at_boundary)
        if deadline is not None and time.monotonic() >= deadline:
            self._mid_episode = not at_boundary
            return True
        return False

    def _stop_here(self, collector: Collector | None, at_boundary: bool) -> bool:
        """A signal's checkpoint where the loop stands (``next_checkpoint`` stays, as in the uninterrupted run)."""
        start = time.perf_counter()
        self.save(None if at_boundary else collector)
        self.timings["checkpoint"] += time.perf_counter() - start
        return True

    def summary(self, stopped: bool = False) -> dict[str, Any]:
        c = self.counters
        return {
            "env_steps": c.env_steps,
            "updates": c.updates,
            "episodes": c.episodes,
            "last_return": c.last_return,
            "finished": c.env_steps >= self.config.total_steps,
            "stopped": stopped,
            "eval_history": list(self.eval_history),
            "elapsed": c.elapsed,
        }

    def _observe(self, data: TensorDictBase) -> bool:
        """Counts and stores the batch's steps; ``True`` if it ends an episode (in every env)."""
        c, n = self.counters, self.config.num_envs
        start = c.env_steps
        c.env_steps += data.numel()
        done = data.get(("next", "done")).reshape(n, -1)
        ends = done.t().nonzero().tolist()  # (time, env), in the order the episodes ended
        returns = data.get(("next", "episode_reward")).reshape(n, -1) if ends else None
        for t, i in ends:
            c.episodes += 1
            c.last_return = value = float(returns[i, t])
            if self.logger is not None:  # the env step counts every env's steps up to time t
                self.logger.log_scalar("train/episode_return", value, step=start + (t + 1) * n)
        if n > 1:
            data = data.reshape(n, -1)
            data.set("episode", self._episode_ids_of(data))
            stored = to_storage(data, self.keys).reshape(-1)  # env by env: [env 0's steps, env 1's, ...]
        else:
            stored = to_storage(data, self.keys)
        self.replay.extend(stored)
        self.pending.append(stored)
        last = done[:, -1]
        if last.any() and not last.all() and not self._warned_lockstep:
            self._warned_lockstep = True
            warnings.warn(
                "the envs left lockstep (an episode ended in some envs only): checkpoints wait for a batch that "
                "ends an episode in every env",
                RuntimeWarning,
                stacklevel=2,
            )
        return bool(last.all())

    def _episode_ids_of(self, data: TensorDictBase) -> torch.Tensor:
        """A run-wide unique id per episode for every step of ``data`` ``[num_envs, T]``, in order of start."""
        c = self.counters
        starts = data.get("is_init").reshape(data.shape).t().nonzero()  # (time, env)
        ids = torch.full(data.shape, -1, dtype=torch.long)
        ids[starts[:, 1], starts[:, 0]] = c.next_episode + torch.arange(len(starts))
        c.next_episode += len(starts)
        ids[:, 0] = torch.where(ids[:, 0] >= 0, ids[:, 0], self._episode_ids)
        ids = ids.cummax(dim=1).values  # ids grow in time: forward-fill each episode's id
        if (ids < 0).any():
            raise RuntimeError("a collected batch continues an episode this run never saw start")
        self._episode_ids = ids[:, -1].clone()
        return ids

    def _train(self, n: int) -> int:
        """Up to ``n`` updates (fewer after a stop signal), one finiteness check over all; returns the updates done."""
        rows = []
        for _ in range(max(n, 0)):
            if self._stop_requested:
                break
            losses = self.agent.update(from_storage(self.replay.sample()).to(self.device), self.optimizer)
            if self.loss_keys is None:
                self.loss_keys = [k for k in losses.keys() if k.startswith("loss_")]
            rows.append(torch.stack([losses.get(k).reshape(()) for k in self.loss_keys]))
        if not rows:
            return 0
        n, c = len(rows), self.counters
        stacked = torch.stack(rows).cpu()
        if not torch.isfinite(stacked).all():
            step, k = (~torch.isfinite(stacked)).nonzero()[0].tolist()
            raise NonFiniteLossError(self.loss_keys[k], float(stacked[step, k]), c.updates + step + 1, c.env_steps,
                                     c.checkpoint_steps, self.checkpoints.state_path, self.config)  # fmt: skip
        c.updates += n
        for row in stacked:  # row by row: the same sums whether a signal split the batch's updates or not
            self._loss_sum = row.clone() if self._loss_sum is None else self._loss_sum + row
        self._loss_count += n
        self._last_losses = stacked.mean(0)
        if self.loss_history is not None:
            self.loss_history.append(stacked)
        self._session_updates += n
        return n

    def _maybe_log(self, progress: Progress, batch_updates: int, done: int, update_time: float, batch_time: float):
        """Progress, and every ``log_every`` env steps the logger's rows (``done``: updates run in this session)."""
        cfg, c = self.config, self.counters
        fields: dict[str, Any] = {"upd": c.updates}
        if batch_updates and done and update_time > 0:
            fields["upd/s"] = done / update_time
        if c.last_return is not None:
            fields["return"] = c.last_return
        if self._probe_text:
            fields["c_r2"] = self._probe_text  # mean per-episode R² of the probe of ĉ
        if self._last_losses is not None and self.loss_keys is not None:
            values = dict(zip(self.loss_keys, self._last_losses.tolist(), strict=True))
            fields.update({key.removeprefix("loss_"): values[key] for key in MAIN_LOSSES if key in values})
        progress.update(c.env_steps, fields)
        if c.env_steps < c.next_log:
            return
        c.next_log = c.env_steps + cfg.log_every
        if self.logger is None:
            return
        log, step = self.logger.log_scalar, c.env_steps
        log("train/updates", c.updates, step=step)
        log("train/episodes", c.episodes, step=step)
        if batch_time > 0:
            log("train/env_steps_per_s", cfg.frames_per_batch / batch_time, step=step)
        if "upd/s" in fields:
            log("train/updates_per_s", fields["upd/s"], step=step)
        if self._loss_count:
            for key, value in zip(self.loss_keys, (self._loss_sum / self._loss_count).tolist(), strict=True):
                log(f"train/{key}", value, step=step)
            self._loss_sum, self._loss_count = None, 0

    def _maybe_evaluate(self, progress: Progress) -> None:
        cfg, c = self.config, self.counters
        if not cfg.eval_every or c.env_steps < c.next_eval or c.env_steps < cfg.prefill_steps:
            return  # (nothing to see during the random prefill)
        mean = self._abortable(self.evaluate_training_contexts)
        c.next_eval = c.env_steps + cfg.eval_every
        self.eval_history.append((c.env_steps, mean))
        if self.logger is not None:
            self.logger.log_scalar("eval/return", mean, step=c.env_steps)
        progress.write(
            f"[eval] env step {c.env_steps}: mean return {mean:.1f} over {cfg.eval_contexts} training contexts"
        )

    def _maybe_probe(self) -> None:
        """Every ``probe_interval`` env steps: the ridge probe of ĉ on recent replay episodes (no random draw)."""
        c = self.counters
        if self.monitor is None or c.env_steps < c.next_probe:
            return
        start = time.perf_counter()
        self.probe_scores = self._abortable(
            self.monitor.probe_replay, self.replay, c.env_steps, self.config, self.device
        )
        c.next_probe = c.env_steps + self.config.probe_interval
        self._probe_text = progress_text(self.probe_scores) or self._probe_text
        if self.logger is not None:
            for key, value in self.probe_scores.items():
                self.logger.log_scalar(f"context/{key}", value, step=c.env_steps)
        self.monitor_time += time.perf_counter() - start

    def evaluate_training_contexts(self) -> float:
        """Mean deterministic return on the first ``eval_contexts`` training contexts (random streams untouched)."""
        cfg = self.config
        contexts = ContextSet.from_name(cfg.task, cfg.contexts, seed=cfg.context_seed)[: cfg.eval_contexts]
        with env_state.preserve_rng():
            results = self.evaluator(self.agent, cfg.task, contexts, episodes=cfg.eval_episodes, modality=cfg.modality,
                                     action_repeat=cfg.action_repeat, max_episode_steps=cfg.max_episode_steps,
                                     seed=cfg.seed + 10_000)  # fmt: skip
        return float(np.mean([r.mean for r in results]))

    def _abortable(self, work, *args):
        """``work(*args)``, abandoned (:class:`_Abandoned`) by a stop signal before or during it (callers record
        its result after it returns: a signal finds nothing half-recorded)."""
        if self._stop_requested:
            raise _Abandoned
        self._abort_ok = True
        try:
            return work(*args)
        finally:
            self._abort_ok = False

    def _install_signals(self) -> dict:
        def handler(signum, frame):
            if self._stop_requested:
                raise KeyboardInterrupt
            self._stop_requested = True
            sys.stderr.write(self._stop_text(signal.Signals(signum).name) + "\n")
            sys.stderr.flush()
            if self._abort_ok:
                self._abort_ok = False
                raise _Abandoned

        return {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}

    def _stop_text(self, name: str) -> str:
        """What a first stop signal does, and what a second one loses."""
        t, c = self.timings, self.counters
        waits = []
        if self._session_updates:
            waits.append(f"one update takes ~{t['update'] / self._session_updates:.1f} s")
        if self._session_batches:
            waits.append(f"collecting a batch ~{t['collect'] / self._session_batches:.1f} s")
        measured = f" ({', '.join(waits)})" if waits else ""
        last = (
            "all the work so far (no checkpoint yet)"
            if c.checkpoint_steps is None
            else f"the work since the checkpoint of env step {c.checkpoint_steps}"
        )
        return (
            f"{name} received: stopping at the next update or batch end{measured}, with a checkpoint there "
            f"(mid-episode if need be: a resume continues exactly); a second signal stops at once and loses {last}"
        )


class _Abandoned(BaseException):
    """An evaluation or probe interrupted by a stop signal (a ``BaseException``: no ``except Exception`` hides it)."""
