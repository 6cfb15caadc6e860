"""Context identifiability (the paper's central claim), small and fast.

Random-policy ball_in_cup episodes under training contexts that vary both
gravity and string length; a (small) context encoder + forward model trained
with L_FD alone; a linear ridge probe from the 8-d ``ĉ`` to the normalised
ground truth, fit on the training contexts, scored on held-out interpolation
contexts. Trained ``ĉ`` must beat the same probe on the untrained encoder by
a wide margin. The full-size run is ``benchmarks/bench_identifiability.py``.
"""

import copy

import pytest
import torch

from torchrl_dali.data.windows import context_tokens
from torchrl_dali.envs import ContextSet
from torchrl_dali.evaluation.probe import (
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
    # a fixed number of steps (not a time budget): the result does not depend on the machine's load
    train_forward_dynamics(encoder, forward_model, train, window=K, steps=3000, batch_size=64, lr=3e-3)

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
