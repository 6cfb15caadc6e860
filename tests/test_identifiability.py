"""Context identifiability (the paper's central claim), small and fast.

Random-policy ball_in_cup episodes under training contexts that vary both
gravity and string length; a (small) context encoder + forward model trained
with L_FD alone; a linear ridge probe from the 8-d ``ĉ`` to the normalised
ground truth, fit on the training contexts, scored on held-out interpolation
contexts. Trained ``ĉ`` must beat the same probe on the untrained encoder by
a wide margin. The full-size run is ``benchmarks/bench_identifiability.py``.
"""

import copy
import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_dali.data.windows import context_tokens
from torchrl_dali.envs import ContextSet
from torchrl_dali.evaluation.analysis.probe import (
    collect_random_episodes,
    identifiability_scores,
    r2_score,
    ridge_probe,
    train_forward_dynamics,
)
from torchrl_dali.modules.context_encoder import ContextEncoder
from torchrl_dali.modules.forward_model import ForwardModel

TASK = "ball_in_cup-catch"


def test_ridge_probe_recovers_a_linear_map_and_r2_scores():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(500, 8, generator=g) * torch.linspace(0.01, 100.0, 8)  # badly scaled features
    w = torch.randn(8, 2, generator=g) / torch.linspace(0.01, 100.0, 8)[:, None]
    y = x @ w + torch.tensor([1.0, -2.0]) + 0.01 * torch.randn(500, 2, generator=g)
    probe = ridge_probe(x, y, l2=1e-6)
    assert (r2_score(probe(x), y) > 0.999).all()
    # a strong penalty shrinks the fit towards the mean: R² drops
    assert (r2_score(ridge_probe(x, y, l2=100.0)(x), y) < 0.5).all()
    assert r2_score(y.mean(0).expand_as(y), y).abs().max() < 1e-9  # predicting the mean scores 0
    with pytest.raises(ValueError, match="same N"):
        ridge_probe(x, y[:10])


def _toy_episodes(E=3, T=20, obs_dim=4, action_dim=1):
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(E, T + 1, obs_dim, generator=g)
    is_init = torch.zeros(E, T, 1, dtype=torch.bool)
    is_init[:, 0] = True
    return TensorDict(
        {
            "observation": obs[:, :-1],
            "action": torch.rand(E, T, action_dim, generator=g),
            "is_init": is_init,
            ("next", "observation"): obs[:, 1:],
        },
        batch_size=[E, T],
    )


def _toy_modules():
    torch.manual_seed(0)
    return ContextEncoder(token_dim=5, context_dim=2, hidden=8, max_window=4), ForwardModel(4, 1, 2, hidden=8)


def test_train_forward_dynamics_gives_the_encoder_its_own_learning_rate():
    encoder, forward_model = _toy_modules()
    enc_before = [p.detach().clone() for p in encoder.parameters()]
    fm_before = [p.detach().clone() for p in forward_model.parameters()]
    train_forward_dynamics(encoder, forward_model, _toy_episodes(), window=4, steps=3, batch_size=8, encoder_lr=0.0)
    assert all(torch.equal(a, b) for a, b in zip(enc_before, encoder.parameters(), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(fm_before, forward_model.parameters(), strict=True))


def test_train_forward_dynamics_cosine_decay_anneals_and_restores_the_optimizer():
    encoder, forward_model = _toy_modules()
    optimizer = torch.optim.Adam(
        [{"params": encoder.parameters(), "lr": 1e-3}, {"params": forward_model.parameters(), "lr": 4e-3}]
    )
    seen = []
    train_forward_dynamics(
        encoder,
        forward_model,
        _toy_episodes(),
        window=4,
        steps=10,
        batch_size=8,
        lr_decay="cosine",
        optimizer=optimizer,
        callback=lambda step, loss: seen.append([g["lr"] for g in optimizer.param_groups]),
    )
    expected = [0.5 * (1 + math.cos(math.pi * step / 10)) for step in range(10)]
    assert seen[0] == [1e-3, 4e-3]
    assert all(lrs == pytest.approx([1e-3 * f, 4e-3 * f]) for lrs, f in zip(seen, expected, strict=True))
    assert [g["lr"] for g in optimizer.param_groups] == [1e-3, 4e-3]  # as given
    with pytest.raises(ValueError, match="lr_decay"):
        train_forward_dynamics(encoder, forward_model, _toy_episodes(), window=4, steps=1, lr_decay="linear")


@pytest.mark.slow
def test_trained_context_embedding_identifies_the_context():
    torch.manual_seed(0)
    K = 64
    train_set = ContextSet.from_name(TASK, "double", num_contexts=16, seed=0)
    held_out = ContextSet.from_name(TASK, "double", num_contexts=8, seed=123)
    train = collect_random_episodes(TASK, train_set, episodes_per_context=2, seed=0)
    test = collect_random_episodes(TASK, held_out, episodes_per_context=1, seed=1)

    encoder = ContextEncoder(token_dim=10, context_dim=8, hidden=64, max_window=K)
    forward_model = ForwardModel(obs_dim=8, action_dim=2, context_dim=8)
    untrained = copy.deepcopy(encoder)  # same initial weights; token statistics from the same data
    untrained.update_statistics(context_tokens(train["observation"], train["action"], train["is_init"]))
    # a fixed number of steps (not a time budget): the result does not depend on the machine's load.
    # Batches of 32 (half the cost of 64): held-out R² 0.86 / 0.78 against 0.87 / 0.79 with 64
    train_forward_dynamics(encoder, forward_model, train, window=K, steps=3000, batch_size=32, lr=3e-3)

    before = identifiability_scores(untrained, TASK, train, {"interpolate": test}, window=K, stride=5)
    after = identifiability_scores(encoder, TASK, train, {"interpolate": test}, window=K, stride=5)
    r2_before = before["interpolate"]["episode"]
    r2_after = after["interpolate"]["episode"]
    message = f"held-out R² per episode (gravity, string_length): untrained {r2_before}, trained {r2_after}"
    print(message)
    # gravity is already fairly linear in an untrained encoder's ĉ on this task (~0.7): the margin is
    # on the mean over both factors, and each factor must be well identified after training
    assert r2_after.mean() > r2_before.mean() + 0.3, message
    assert (r2_after > 0.6).all(), message
    assert (after["interpolate"]["window"] > before["interpolate"]["window"]).all(), message
