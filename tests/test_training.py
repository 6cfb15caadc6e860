"""End-to-end training: every variant learns, the schedule, the replay slices, bad input, TorchRL's Trainer."""

import json

import pytest
import torch
import torch.nn.functional as F
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_dali.data.windows import context_tokens, sliding_windows
from torchrl_dali.evaluation.rollouts.zero_shot import evaluate, select_contexts, summarize
from torchrl_dali.modules.variants import VARIANTS
from torchrl_dali.training.config import TrainConfig, make_config
from torchrl_dali.training.loop import Training, build_agent, build_env
from torchrl_dali.training.replay import from_storage

TASK = "walker-walk"


def _world_model_loss(run: Training, sample) -> float:
    """The world model's own loss terms on a fixed sample, with a fixed latent draw (no statistics update)."""
    loss = run.agent.world_model_loss
    loss.eval()
    try:
        with torch.no_grad(), torch.random.fork_rng(devices=[]):
            torch.manual_seed(123)
            losses, _ = loss(sample)
    finally:
        loss.train()
    return sum(float(v.sum()) for k, v in losses.items() if k.startswith("loss_model"))


def _group_params(run: Training):
    return {g: [p.detach().clone() for p in ps] for g, ps in run.agent.param_groups.items()}


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_every_variant_trains(variant, tmp_path):
    cfg = make_config(variant, TASK, preset="test", overrides=["total_steps=240"])
    run = Training(cfg, tmp_path)
    run.run(max_env_steps=cfg.prefill_steps)  # the random prefill, then the first update
    assert run.counters.updates == 1
    torch.manual_seed(0)
    fixed = from_storage(run.replay.sample())
    before_loss, before = _world_model_loss(run, fixed), _group_params(run)
    summary = run.run()
    assert summary["finished"] and summary["env_steps"] == 240 and summary["episodes"] == 6
    # The world model fits the fixed batch better, and every parameter group moved.
    assert _world_model_loss(run, fixed) < 0.9 * before_loss
    for group, params in run.agent.param_groups.items():
        if params:
            assert any(not torch.equal(p, q) for p, q in zip(params, before[group])), group
    # The checkpoint loads into a fresh run (same parameters) whose policy acts within the action bounds.
    loaded = Training(cfg, tmp_path, resume=True)
    for (name, p), q in zip(run.modules.state_dict().items(), loaded.modules.state_dict().values()):
        assert torch.equal(p, q), name
    env = loaded.agent.prime_env(build_env(cfg, seed=7))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        actions = env.rollout(20, loaded.agent.policy)["action"]
    assert actions.shape == (20, 6) and actions.abs().max() <= 1 and actions.std(0).gt(0).all()


@pytest.mark.slow
def test_pixel_variant_trains(tmp_path):
    cfg = make_config("dali-s", "ball_in_cup-catch", modality="pixels", preset="test", overrides=["total_steps=160"])
    run = Training(cfg, tmp_path)
    run.run(max_env_steps=cfg.prefill_steps)
    stored = run.replay.storage[:4]
    assert stored["pixels"].dtype == torch.uint8 and stored["pixels"].shape[-3:] == (3, 64, 64)
    torch.manual_seed(0)
    fixed = from_storage(run.replay.sample())
    assert fixed["pixels"].dtype == torch.float32 and fixed["pixels"].max() <= 1
    before = _world_model_loss(run, fixed)
    run.run()
    assert _world_model_loss(run, fixed) < before


def test_train_ratio_schedule_and_counters(tmp_path):
    cfg = make_config("dreamer-dr", TASK, preset="test", overrides=["total_steps=120", "train_ratio=24"])
    assert cfg.updates_per_env_step == 24 / (4 * 8)
    summary = Training(cfg, tmp_path).run()
    # One update right after the 40 prefill steps, then 0.75 per env step (fractions carried over).
    assert summary["updates"] == 1 + int((120 - 40) * 0.75)
    assert summary["episodes"] == 120 // 40


def test_replay_slices_stay_in_one_episode_and_keep_the_stored_starts(tmp_path):
    cfg = make_config("dali-s-x", TASK, preset="test", overrides=["total_steps=160"])
    run = Training(cfg, tmp_path)
    run.run()
    storage = run.replay.storage[: len(run.replay)]
    assert "belief" not in storage.keys() and "context_window" not in storage.keys(True, True)
    assert run.sample_length == run.agent.sample_length(cfg.sequence_length) == 2 * cfg.window - 1 + 4
    H = run.agent.history
    torch.manual_seed(0)
    mid_episode_starts = episode_starts = padded = 0
    for _ in range(20):
        sample = run.replay.sample()
        assert sample.shape == (cfg.batch_size, run.sample_length)
        real = sample["collector", "mask"]
        assert real[:, H:].all() and (real.long().diff(dim=1) >= 0).all()  # padding only before the real steps
        both = real[:, :-1] & real[:, 1:]
        step = sample["next", "observation"][:, :-1]
        assert torch.equal(step[both], sample["observation"][:, 1:][both])  # consecutive steps
        assert not sample["observation"][~real].any()  # zeros before the episode start
        # is_init is the stored flag (init_key=None): set at an episode start only, never at a slice start.
        index = sample["index"].reshape(sample.shape)[real]
        assert torch.equal(sample["is_init"][real].reshape(-1), storage["is_init"][index].reshape(-1))
        after_padding = real & ~F.pad(real, (1, 0), value=True)[:, :-1]
        assert sample["is_init"][:, :, 0][after_padding].all()  # an episode start
        padded += int(after_padding.sum())
        first = sample["is_init"][:, H].reshape(-1)
        mid_episode_starts += int((~first).sum())
        episode_starts += int(first.sum())  # an episode's first step as the first world-model step
    assert mid_episode_starts > 0 and episode_starts > 0 and padded > 0


def test_bad_input_is_rejected_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="allowed variants"):
        make_config("dali-q", TASK)
    with pytest.raises(ValueError, match="allowed tasks"):
        make_config("dali-s", "cartpole-swingup")
    with pytest.raises(ValueError, match="unknown preset 'gpu'"):
        make_config("dali-s", TASK, preset="gpu")
    with pytest.raises(ValueError, match="unknown config key 'batch_sise'"):
        make_config("dali-s", TASK, overrides=["batch_sise=8"])
    with pytest.raises(ValueError, match="unknown agent key 'lr'"):
        make_config("dali-s", TASK, overrides={"agent.lr": 1.0})
    with pytest.raises(ValueError, match="unknown model key 'width'"):
        make_config("dali-s", TASK, overrides={"model.width": 1})
    with pytest.raises(ValueError, match="cannot parse batch_size='x'"):
        make_config("dali-s", TASK, overrides=["batch_size=x"])
    with pytest.raises(ValueError, match="must divide the episode length 40"):
        make_config("dali-s", TASK, preset="test", overrides=["frames_per_batch=30"])
    with pytest.raises(ValueError, match="allowed values are"):
        make_config("dali-s", TASK, contexts="triple")
    with pytest.raises(ValueError, match="shorter than a replay slice of 41 world-model steps"):
        Training(make_config("dali-s", TASK, preset="test", overrides=["sequence_length=41"]), tmp_path / "short")
    Training(make_config("dali-s", TASK, preset="test", overrides=["sequence_length=40"]), tmp_path / "whole")
    # The script reports the error and exits with status 2 without creating anything.
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("train", Path(__file__).parents[1] / "examples" / "train.py")
    train = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(train)
    assert train.main(["--variant", "dali-q", "--run-dir", str(tmp_path / "never")]) == 2
    assert train.main(["--preset", "test", "--set", "nope=1", "--run-dir", str(tmp_path / "never")]) == 2
    assert not (tmp_path / "never").exists()


def test_a_config_written_before_the_encoder_studys_defaults_keeps_what_it_trained_with():
    for variant, weight, targets in (("dali-s-x", 1.0, "end"), ("dali-s", None, None)):
        data = make_config(variant, "ball_in_cup-catch", preset="test").to_dict()
        del data["agent"]["cross_context_weight"]
        agent = TrainConfig.from_dict(data).agent
        assert (agent.cross_context_weight, agent.fd_targets) == (weight, targets), variant
    data = make_config("dali-s-x", "ball_in_cup-catch", preset="test").to_dict()
    assert data["agent"]["cross_context_weight"] is None  # a new run: the default, CROSS_CONTEXT_WEIGHT
    assert TrainConfig.from_dict(data).agent.cross_context_weight is None


def test_config_round_trips_and_lists_differences():
    cfg = make_config("crssm-d", TASK, preset="cpu", overrides={"agent.horizon": 7, "model.deter": 128})
    again = TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg and again.model.deter == 128 and again.agent.horizon == 7
    other = make_config("crssm-d", TASK, preset="cpu", overrides={"agent.horizon": 8, "model.deter": 128})
    assert cfg.differences(other) == {"agent.horizon": (7, 8)}


def test_csv_logs_and_periodic_evaluation(tmp_path):
    cfg = make_config(
        "dali-d", TASK, preset="test", overrides=["total_steps=120", "logger=csv", "eval_every=80", "log_every=40"]
    )
    summary = Training(cfg, tmp_path, evaluate=evaluate).run()
    scalars = tmp_path / "logs" / "scalars"
    returns = (scalars / "train" / "episode_return.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in returns] == [40, 80, 120]
    assert (scalars / "train" / "loss_forward_dynamics.csv").is_file()
    assert [step for step, _ in summary["eval_history"]] == [80]
    assert (scalars / "eval" / "return.csv").read_text().startswith("80,")
    assert json.loads((tmp_path / "config.json").read_text())["variant"] == "dali-d"


def test_training_evaluates_with_the_evaluator_it_is_handed(tmp_path):
    from types import SimpleNamespace

    cfg = make_config("dreamer-dr", TASK, preset="test", overrides=["total_steps=80", "eval_every=80"])
    with pytest.raises(ValueError, match=r"eval_every=80 .*pass evaluate=torchrl_dali\.evaluation\.evaluate"):
        Training(cfg, tmp_path / "none")  # training imports no evaluation: without an evaluator it refuses
    assert not (tmp_path / "none").exists()  # before the run directory is made
    calls = []

    def evaluator(agent, task, contexts, **kwargs):
        calls.append((task, len(contexts), kwargs["episodes"], kwargs["seed"]))
        return [SimpleNamespace(mean=7.5) for _ in contexts]

    run = Training(cfg, tmp_path / "handed", evaluate=evaluator)
    summary = run.run()
    run.close()
    assert calls == [(TASK, cfg.eval_contexts, cfg.eval_episodes, cfg.seed + 10_000)]
    assert summary["eval_history"] == [(80, 7.5)]
    quiet = make_config("dreamer-dr", TASK, preset="test", overrides=["total_steps=80", "eval_every=0"])
    assert Training(quiet, tmp_path / "quiet").run()["eval_history"] == []  # eval_every=0 needs none


def test_zero_shot_evaluation_is_deterministic_and_per_regime():
    contexts = select_contexts(TASK, per_regime=2)
    assert contexts.regimes == ("interpolate", "interpolate", "extrapolate", "extrapolate")
    cfg = make_config("dali-s-x", TASK, preset="test")
    torch.manual_seed(0)
    agent = build_agent(cfg, build_env(cfg))
    state = torch.get_rng_state()
    first = evaluate(agent, TASK, contexts[:3:2], episodes=2, max_episode_steps=15, seed=3)
    again = evaluate(agent, TASK, contexts[:3:2], episodes=2, max_episode_steps=15, seed=3)
    assert torch.equal(state, torch.get_rng_state())  # the caller's random stream is untouched
    assert [r.returns for r in first] == [r.returns for r in again]
    assert [len(r.returns) for r in first] == [2, 2]
    assert [r.context for r in first] == [contexts[0], contexts[2]]
    assert set(summarize(first)) == {"interpolate", "extrapolate"}


def test_agent_runs_inside_torchrl_trainer():
    import warnings
    from types import SimpleNamespace

    from torchrl.collectors import Collector
    from torchrl.trainers import ReplayBufferTrainer, Trainer

    from torchrl_dali.training.replay import make_replay_buffer, stored_keys
    from torchrl_dali.training.torchrl_trainer import (
        AgentOptimizationStepper,
        ProgressLine,
        SelectStoredKeys,
        SliceReplayBufferTrainer,
    )

    cfg = make_config("dali-s-x", TASK, preset="test")
    torch.manual_seed(0)
    env = build_env(cfg)
    agent = build_agent(cfg, env)
    env = agent.prime_env(env)
    collector = Collector(env, agent.policy, frames_per_batch=20, total_frames=-1, init_random_frames=40)
    replay = make_replay_buffer(sample_length=agent.sample_length(8), batch_size=4, capacity=1000)
    optimizer = agent.optimizer()
    trainer = Trainer(
        collector=collector,
        total_frames=80,
        frame_skip=1,
        optim_steps_per_batch=3,
        loss_module=agent.world_model_loss,
        optimizer=optimizer,
        optimization_stepper=AgentOptimizationStepper(agent),
        progress_bar=False,
    )
    lines = []
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        SelectStoredKeys(stored_keys("observation", ["gravity", "actuator_strength"])).register(trainer)
        SliceReplayBufferTrainer(replay, batch_size=None).register(trainer)
        ProgressLine(lines.append).register(trainer)
    assert [str(w.message) for w in seen if issubclass(w.category, FutureWarning)] == []
    stages = {}
    for hook in (ReplayBufferTrainer, SliceReplayBufferTrainer):
        ops = stages.setdefault(hook, [])
        recorder = SimpleNamespace(register_op=lambda dest, op, ops=ops, **kw: ops.append(dest))
        recorder.register_module = lambda name, module: None
        hook(replay, batch_size=None).register(recorder)
    assert stages[ReplayBufferTrainer] == ["batch_process", "process_optim_batch", "post_loss"]  # (TorchRL's)
    assert stages[SliceReplayBufferTrainer] == ["batch_process", "process_optim_batch"]
    before = [p.detach().clone() for p in agent.param_groups["context"]]
    trainer.train()
    assert len(replay) == 80 and "belief" not in replay.storage[:1].keys()
    assert trainer._optim_count == 3 * 3  # updates start once the 40 random frames are in: batches 2, 3, 4
    assert any(not torch.equal(p, q) for p, q in zip(agent.param_groups["context"], before))
    # one line per collected batch, each once
    assert [line.split(",")[0] for line in lines] == ["20/80 frames", "40/80 frames", "60/80 frames", "80/80 frames"]
    assert lines[0].startswith("20/80 frames, 0 optimisation steps (")  # no update yet: no losses
    assert lines[-1].startswith("80/80 frames, 9 optimisation steps, world model loss ")
    assert "loss_actor" in lines[-1] and "loss_value" in lines[-1] and len(set(lines)) == len(lines)


def test_collected_windows_reset_per_episode_and_replay_recomputes_the_online_context():
    """End to end: collector -> replay slices -> the loss recomputes exactly the ĉ the policy acted with."""
    from torchrl.collectors import Collector

    from torchrl_dali.training.replay import make_replay_buffer, stored_keys, to_storage

    cfg = make_config("dali-d", TASK, preset="test")
    torch.manual_seed(0)
    env = build_env(cfg)
    agent = build_agent(cfg, env)
    collector = Collector(agent.prime_env(env), agent.policy, frames_per_batch=120, total_frames=120)
    data = next(iter(collector))
    collector.shutdown()
    starts = data["is_init"].reshape(-1).nonzero().reshape(-1).tolist()
    assert starts == [0, 40, 80]
    for t in starts:  # the window carried out of an episode's first step holds that step's token only
        window = data["next", "context_window"][t]
        assert window[:-1].abs().sum() == 0 and window[-1].abs().sum() > 0
    assert data["next", "context_window"][39][:-1].abs().sum() > 0  # full history before the reset

    replay = make_replay_buffer(
        sample_length=agent.sample_length(8), history=agent.history, batch_size=64, capacity=200
    )
    replay.extend(to_storage(data, stored_keys("observation", ["gravity", "actuator_strength"])))
    loss = agent.world_model_loss
    torch.manual_seed(0)
    sample = replay.sample()
    recomputed = loss.context_embeddings(sample)  # entry j: the context of ("next", observation) at step H + j
    index = sample["index"].reshape(sample.shape)[:, loss.history :]
    done = sample["next", "done"].reshape(sample.shape)[:, loss.history :]  # the next step is another episode's
    valid = ~done & (index + 1 < 120)
    online = data["context_embedding"][(index + 1).clamp_max(119)]  # the policy's ĉ at the next step
    torch.testing.assert_close(recomputed[valid], online[valid], rtol=1e-5, atol=1e-5)
    assert valid.sum() > 50
    # Also at the first K - 1 steps of episodes (zero-padded windows), ĉ_0 included: the window ending
    # at the first world-model step's own observation.
    early = (index + 1) % 40 < cfg.window - 1
    assert (valid & early).sum() > 3
    tokens = context_tokens(sample["observation"], sample["action"], sample["is_init"])
    first = agent.context(sliding_windows(tokens, sample["is_init"], cfg.window)[:, loss.history])
    at_start = sample["is_init"][:, loss.history, 0]
    assert at_start.sum() > 2
    online_first = data["context_embedding"][index[:, 0]]
    torch.testing.assert_close(first[at_start], online_first[at_start], rtol=1e-5, atol=1e-5)
