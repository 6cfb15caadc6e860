"""The in-training probe of ĉ: its scores, the episodes it reads, its logging, and that it changes no result."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage

from torchrl_dali.envs import normalize_context
from torchrl_dali.objectives.context_diagnostics import context_swap_test, forward_dynamics_rows
from torchrl_dali.training.config import make_config
from torchrl_dali.training.context_monitor import probe_scores, recent_episodes
from torchrl_dali.training.loop import Training

NAMES = ["gravity", "string_length"]


def _episodes(num_episodes=12, steps=30, seed=0):
    g = torch.Generator().manual_seed(seed)
    context = (torch.rand(num_episodes, 1, 2, generator=g) * 2 - 1).expand(num_episodes, steps, 2)
    return context, g


def test_probe_scores_are_high_when_the_features_carry_the_context_and_low_otherwise():
    context, g = _episodes(num_episodes=40)
    linear = context @ torch.randn(2, 8, generator=g) + 0.05 * torch.randn(40, 30, 8, generator=g)
    scores = probe_scores(linear, context, NAMES, seed=1)
    assert set(scores) == {"r2_gravity", "r2_gravity_episode", "r2_string_length", "r2_string_length_episode"}
    assert min(scores.values()) > 0.95
    noise = torch.randn(40, 30, 8, generator=g)  # carries nothing about the context
    scores = probe_scores(noise, context, NAMES, seed=1)
    assert max(scores.values()) < 0.3
    # Only one factor in the features: that one is readable, the other is not.
    scores = probe_scores(context[..., :1] * 3.0 + 1.0, context, NAMES, seed=1)
    assert scores["r2_gravity"] > 0.99 and scores["r2_string_length"] < 0.3


def test_probe_scores_need_six_contexts_and_matching_shapes():
    context, g = _episodes(num_episodes=5)
    assert probe_scores(torch.randn(5, 30, 4, generator=g), context, NAMES) == {}
    assert len(probe_scores(torch.randn(5, 30, 4, generator=g), context, NAMES, min_contexts=4)) == 4
    context, g = _episodes(num_episodes=3)
    with pytest.raises(ValueError, match=r"expected features \[E, T, D\] and contexts \[E, T, F\]"):
        probe_scores(torch.randn(3, 29, 4), context, NAMES)
    with pytest.raises(ValueError, match=r"1 names \['gravity'\] for 2 context factors"):
        probe_scores(torch.randn(3, 30, 4), context, ["gravity"])


def test_every_context_is_scored_by_a_probe_fit_without_it():
    # Features carry the context exactly, except in the episodes of one context, where they carry noise. A
    # single held-out draw of ~30 % of the contexts misses that context for most seeds and reports R² ~1;
    # the out-of-fold predictions score it under every deal.
    context, g = _episodes(num_episodes=12)
    features = torch.cat([context, torch.zeros(12, 30, 2)], -1)
    features[5] = 3.0 * torch.randn(30, 4, generator=g)
    for seed in range(10):
        scores = probe_scores(features, context, NAMES, seed=seed)
        assert scores["r2_gravity_episode"] < 0.95 and scores["r2_string_length_episode"] < 0.95, (seed, scores)
    clean = probe_scores(torch.cat([context, torch.zeros(12, 30, 2)], -1), context, NAMES, seed=0)
    assert min(clean.values()) > 0.999


def test_folds_grow_until_every_probe_is_fit_on_four_contexts(monkeypatch):
    import torchrl_dali.training.context_monitor as monitor

    fits = []
    ridge_probe = monitor.ridge_probe
    monkeypatch.setattr(monitor, "ridge_probe", lambda x, y, **kw: fits.append(len(x)) or ridge_probe(x, y, **kw))
    context, g = _episodes(num_episodes=6, steps=30)
    probe_scores(torch.randn(6, 30, 4, generator=g), context, NAMES, folds=2)  # 2 folds would fit on 3 contexts
    assert fits == [4 * 30] * 3
    fits.clear()
    probe_scores(torch.randn(6, 30, 4, generator=g), context, NAMES, folds=4)  # folds of 2, 2, 1, 1 contexts
    assert sorted(fits) == [4 * 30, 4 * 30, 5 * 30, 5 * 30]
    with pytest.raises(ValueError, match="folds must be at least 2 .* got 1"):
        probe_scores(torch.randn(6, 30, 4), context, NAMES, folds=1)


def _written(storage, steps):
    for i, row in enumerate(steps):
        storage.set(i % storage.max_size, row)


def test_recent_episodes_reads_the_last_whole_episodes_in_time_order():
    # One env, episodes of 5 steps, 23 steps written into a round-robin storage of 16.
    storage = LazyTensorStorage(16)
    steps = [TensorDict({"t": torch.tensor([i])}, []) for i in range(23)]
    _written(storage, steps)
    episodes = recent_episodes(storage, 23, episode_length=5)
    assert episodes["t"].squeeze(-1).tolist() == [[10, 11, 12, 13, 14], [15, 16, 17, 18, 19]]
    assert recent_episodes(storage, 23, episode_length=5, max_episodes=1)["t"][:, 0, 0].tolist() == [15]
    assert recent_episodes(LazyTensorStorage(16), 0, episode_length=5) is None
    # Two lockstep envs, 4-step episodes collected 2 steps per env per batch: stored env by env.
    storage, rows = LazyTensorStorage(64), []
    for batch in range(4):
        for env in range(2):
            for k in range(2):
                t = 2 * (batch % 2) + k
                rows.append(TensorDict({"episode": torch.tensor(2 * (batch // 2) + env), "t": torch.tensor(t)}, []))
    _written(storage, rows)
    episodes = recent_episodes(storage, 16, episode_length=4, num_envs=2)
    assert episodes["episode"][:, 0].tolist() == [0, 1, 2, 3]
    assert episodes["t"].tolist() == [[0, 1, 2, 3]] * 4


def _run(tmp_path, name, probe_every, *, steps=320):
    cfg = make_config(
        "dali-s",
        "ball_in_cup-catch",
        preset="test",
        overrides=[f"total_steps={steps}", f"probe_every={probe_every}", "logger=csv"],
    )
    run = Training(cfg, tmp_path / name)
    run.run()
    return run


@pytest.mark.slow
def test_the_monitor_logs_its_scores_and_changes_no_training_result(tmp_path):
    watched, plain = _run(tmp_path, "watched", 40), _run(tmp_path, "plain", 0)
    assert plain.monitor is None and plain.probe_scores == {}
    for (name, p), q in zip(watched.modules.state_dict().items(), plain.modules.state_dict().values(), strict=True):
        assert torch.equal(p, q), name
    scalars = tmp_path / "watched" / "logs" / "scalars" / "context"
    for key in ("r2_gravity", "r2_gravity_episode", "r2_string_length", "r2_string_length_episode", "swap_ratio"):
        rows = (scalars / f"{key}.csv").read_text().split()
        # probes at 240, 280, 320 env steps (6, 7, 8 whole episodes; fewer than 6 contexts give none)
        assert [int(r.split(",")[0]) for r in rows] == [240, 280, 320], key
    assert not (tmp_path / "plain" / "logs" / "scalars" / "context").exists()
    assert watched._probe_text != "" and watched.monitor_time > 0

    # A ĉ that is a linear function of the true context is read back perfectly by the same probe.
    monitor = watched.monitor
    loss = watched.agent.world_model_loss
    real = loss.context_embeddings

    def oracle(sample, start=0):
        values = torch.cat([sample.get(("next", "context", n)) for n in NAMES], -1)[..., start:, :]
        mixing = torch.tensor([[1.0, -2.0, 0.5], [0.3, 1.0, 2.0]])
        return normalize_context("ball_in_cup-catch", values.float()) @ mixing

    episodes = recent_episodes(watched.replay.storage, 320, episode_length=40)
    loss.context_embeddings, monitor.swap = oracle, False  # (the oracle's ĉ does not fit the forward model)
    try:
        scores = monitor(episodes, 320)
    finally:
        loss.context_embeddings, monitor.swap = real, True
    assert min(scores.values()) > 0.999
    assert monitor(episodes, 320) == pytest.approx(watched.probe_scores, rel=1e-9)  # what the run logged last

    # swap_ratio: the run's forward model on L_FD's rows of the same episodes, by hand.
    rows = forward_dynamics_rows(
        loss.context,
        episodes["observation"],
        episodes["action"],
        episodes["is_init"],
        episodes["next", "observation"],
    )
    truth = torch.cat([episodes.get(("next", "context", n))[:, 0] for n in NAMES], -1)
    by_hand = context_swap_test(loss.forward_model, rows, truth)["swap_ratio"]
    assert watched.probe_scores["swap_ratio"] == pytest.approx(by_hand, rel=1e-6)


def test_bad_probe_intervals_are_rejected():
    with pytest.raises(ValueError, match=r"probe_every must be None or a non-negative integer, got -5"):
        make_config("dali-s", "walker-walk", preset="test", overrides=["probe_every=-5"])
    with pytest.raises(ValueError, match=r"variant 'dreamer-dr' does not have; use probe_every=0"):
        make_config("dreamer-dr", "walker-walk", preset="test", overrides=["probe_every=40"])
    # The default: every eval_every (or log_every) for DALI, off for the others.
    assert make_config("dali-s-x", "walker-walk", preset="cpu").probe_interval == 500
    assert make_config("dali-s-x", "walker-walk").probe_interval == 10_000
    assert make_config("crssm-s", "walker-walk", preset="cpu").probe_interval == 0
