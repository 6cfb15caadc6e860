"""The encoder instrument: the context-swap test, ĉ's spread, trained vs initial weights."""

import copy
import json

import pytest
import torch
from tensordict import TensorDict

from torchrl_dali.evaluation.analysis.encoder_instrument import EncoderDataSpec, encoder_scores
from torchrl_dali.evaluation.analysis.probe import train_forward_dynamics
from torchrl_dali.modules.context_encoder import ContextEncoder
from torchrl_dali.modules.context_source import InferredContext
from torchrl_dali.modules.forward_model import ForwardModel
from torchrl_dali.objectives.context_diagnostics import (
    FDRows,
    context_spread,
    context_swap_test,
    forward_dynamics_rows,
)

K = 8


def hidden_gain_episodes(contexts: torch.Tensor, steps: int, seed: int) -> TensorDict:
    """``x_{t+1} = x_t + c · a_t`` (plus noise): no single observation shows the gain ``c``, a window does."""
    g = torch.Generator().manual_seed(seed)
    E = len(contexts)
    action = 2 * torch.rand(E, steps, 1, generator=g) - 1
    x = torch.zeros(E, steps + 1, 2)
    x[:, 0] = torch.randn(E, 2, generator=g)
    for t in range(steps):
        x[:, t + 1, 0] = 0.9 * x[:, t, 0] + contexts * action[:, t, 0] + 0.01 * torch.randn(E, generator=g)
        x[:, t + 1, 1] = 0.9 * x[:, t, 1] + 0.5 * action[:, t, 0] + 0.01 * torch.randn(E, generator=g)
    is_init = torch.zeros(E, steps, 1, dtype=torch.bool)
    is_init[:, 0] = True
    return TensorDict(
        {
            "observation": x[:, :-1],
            "action": action,
            "is_init": is_init,
            ("next", "observation"): x[:, 1:],
            "context_value": contexts[:, None, None].expand(E, steps, 1).clone(),
        },
        batch_size=[E, steps],
    )


def rows_of(episodes: TensorDict, context: torch.Tensor) -> FDRows:
    """L_FD's rows with a given per-step context ``[E, T, C]`` (row j: step j + 1)."""
    valid = torch.ones(episodes.shape[0], episodes.shape[1] - 1, dtype=torch.bool)
    nxt = episodes["next", "observation"]
    return FDRows(nxt[:, :-1], episodes["action"][:, 1:], nxt[:, 1:], context[:, 1:], valid)


def test_a_forward_model_given_the_true_context_passes_the_swap_test():
    torch.manual_seed(0)
    contexts = torch.linspace(0.2, 2.0, 12)
    episodes = hidden_gain_episodes(contexts, 60, seed=0)
    true_context = episodes["context_value"][:, :-1]  # [E, T-1, 1]: c itself as "ĉ"
    rows = rows_of(episodes[:, :-1].contiguous(), true_context)
    fm = ForwardModel(obs_dim=2, action_dim=1, context_dim=1, hidden=32)
    fm.update_statistics(rows.next_observation - rows.observation, observation=rows.observation)
    optim = torch.optim.Adam(fm.parameters(), lr=3e-3)
    target = fm.standardize_delta(rows.next_observation - rows.observation)
    for _ in range(500):
        loss = (fm(rows.observation, rows.action, rows.context) - target).pow(2).sum(-1).mean()
        optim.zero_grad()
        loss.backward()
        optim.step()
    swap = context_swap_test(fm, rows, contexts[:, None])
    assert swap["swap_ratio"] > 2.0, swap
    assert swap["own_mean"] < swap["other"] and swap["zero_ratio"] > 1.0
    # The same forward model handed a constant input everywhere cannot tell contexts apart.
    constant = FDRows(rows.observation, rows.action, rows.next_observation, torch.ones_like(rows.context), rows.valid)
    assert context_swap_test(fm, constant, contexts[:, None])["swap_ratio"] == pytest.approx(1.0, abs=1e-6)


def test_a_constant_context_encoder_scores_exactly_one():
    torch.manual_seed(0)
    encoder = ContextEncoder(token_dim=3, context_dim=4, hidden=16)
    with torch.no_grad():  # the output layer ignores its input: ĉ is the constant 0.3
        encoder.output.weight.zero_()
        encoder.output.bias.fill_(0.3)
    source = InferredContext(encoder, window=K)
    contexts = torch.linspace(0.2, 2.0, 6)
    episodes = hidden_gain_episodes(contexts, 30, seed=1)
    rows = forward_dynamics_rows(
        source, episodes["observation"], episodes["action"], episodes["is_init"], episodes["next", "observation"]
    )
    assert torch.all(rows.context == 0.3)
    fm = ForwardModel(obs_dim=2, action_dim=1, context_dim=4, hidden=16)
    assert context_swap_test(fm, rows, contexts[:, None])["swap_ratio"] == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ValueError, match="at least two distinct contexts"):
        context_swap_test(fm, rows, torch.ones(6, 1))


def test_rows_pair_each_next_observation_with_the_window_ending_there():
    torch.manual_seed(0)
    source = InferredContext(ContextEncoder(token_dim=3, hidden=8), window=4)
    episodes = hidden_gain_episodes(torch.tensor([0.5, 1.5]), 10, seed=2)
    obs, act, nxt = episodes["observation"], episodes["action"], episodes["next", "observation"]
    rows = forward_dynamics_rows(source, obs, act, episodes["is_init"], nxt)
    windows = source.sequence_windows(obs, act, episodes["is_init"], nxt)  # window ending at o_{j+1}
    torch.testing.assert_close(rows.context, source(windows)[:, :-1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(rows.observation, obs[:, 1:])
    torch.testing.assert_close(rows.action, act[:, 1:])
    torch.testing.assert_close(rows.next_observation, nxt[:, 1:])
    # Row j's window ends at step j + 1: it is full (no zero padding) from j = K - 2 on.
    assert rows.valid[0].tolist() == [False, False] + [True] * 7


def test_spread_tells_a_context_feature_from_a_state_feature():
    g = torch.Generator().manual_seed(0)
    valid = torch.ones(8, 50, dtype=torch.bool)
    context_like = torch.randn(8, 1, 3, generator=g).expand(8, 50, 3) + 0.05 * torch.randn(8, 50, 3, generator=g)
    state_like = torch.randn(8, 50, 3, generator=g)
    spread = lambda c: context_spread(FDRows(c, c, c, c, valid))["between_within"]  # noqa: E731
    assert spread(context_like) > 5 and spread(state_like) < 0.5


def _split(contexts, seed):
    return hidden_gain_episodes(torch.tensor(contexts), 80, seed=seed)


def test_a_trained_encoder_beats_its_initial_weights_on_a_context_no_single_observation_shows():
    torch.manual_seed(0)
    data = {
        "fit": _split([0.2 + 1.8 * i / 23 for i in range(24)], 0),
        "interpolate": _split([0.3, 0.55, 0.8, 1.05, 1.3, 1.55, 1.8, 0.42, 0.93, 1.68], 1),
        "extrapolate": _split([0.25, 0.65, 1.15, 1.45, 1.95, 0.5, 1.0, 1.75], 2),
    }
    encoder = ContextEncoder(token_dim=3, context_dim=4, hidden=16)
    forward_model = ForwardModel(obs_dim=2, action_dim=1, context_dim=4, hidden=64)
    initial_encoder, initial_forward = copy.deepcopy(encoder), copy.deepcopy(forward_model)
    train_forward_dynamics(encoder, forward_model, data["fit"], window=K, steps=400, batch_size=64, lr=3e-3, seed=0)
    for initial, trained in ((initial_encoder, encoder), (initial_forward, forward_model)):
        initial.load_state_dict({**initial.state_dict(), **dict(trained.named_buffers())})  # same statistics
    scores = {}
    for name, enc, fm in (("trained", encoder, forward_model), ("initial", initial_encoder, initial_forward)):
        rows = encoder_scores(InferredContext(enc, window=K), fm, data, None, names=["gain"])
        scores[name] = {(r["split"], r["metric"], r["factor"]): r["value"] for r in rows}
    key = ("interpolate", "r2_episode", "gain")
    assert scores["trained"][key] > scores["initial"][key] + 0.2, (scores["trained"][key], scores["initial"][key])
    assert scores["trained"][key] > 0.7
    assert scores["trained"][("interpolate", "swap_ratio", "")] > 1.5
    with pytest.raises(ValueError, match="needs a task or the factor names"):
        encoder_scores(InferredContext(encoder, window=K), forward_model, data, None)


def test_the_dataset_spec_refuses_bad_values_and_keys_what_it_collects():
    with pytest.raises(ValueError, match="fit_contexts must be at least 4"):
        EncoderDataSpec(fit_contexts=2)
    with pytest.raises(ValueError, match="max_steps must be a positive integer, got 0"):
        EncoderDataSpec(max_steps=0)
    with pytest.raises(ValueError, match="unknown task"):
        EncoderDataSpec(task="cartpole-swingup")
    assert EncoderDataSpec(seed=1).key() != EncoderDataSpec(seed=0).key()
    assert EncoderDataSpec().key() == EncoderDataSpec().key()


@pytest.mark.slow
def test_analyse_encoder_on_a_frozen_run_equals_its_initial_weights_and_a_trained_one_does_not(tmp_path):
    from torchrl_dali.cli import main
    from torchrl_dali.training.config import make_config
    from torchrl_dali.training.loop import Training

    runs = {}
    for name, extra in (("frozen", ["agent.freeze_context=true"]), ("trained", [])):
        cfg = make_config("dali-s", "ball_in_cup-catch", preset="test", overrides=["total_steps=160", *extra])
        Training(cfg, tmp_path / name).run()
        runs[name] = tmp_path / name
    args = ["--fit-contexts", "4", "--episodes", "1", "--cache", str(tmp_path / "cache")]
    figures = {}
    for name, path in runs.items():
        assert main(["analyse", "encoder", str(path), "--out", str(tmp_path / f"out_{name}"), *args]) == 0
        figures[name] = json.loads((tmp_path / f"out_{name}" / "encoder.json").read_text())
    assert len(list((tmp_path / "cache").iterdir())) == 1  # built once, read the second time
    # --episode-steps: another dataset (the runs' 40-step episodes cut to 20), named by its spec.
    assert main(["analyse", "encoder", str(runs["trained"]), "--out", str(tmp_path / "short"), *args,
                 "--episode-steps", "20"]) == 0  # fmt: skip
    short = EncoderDataSpec("ball_in_cup-catch", max_steps=20, fit_contexts=4, heldout_episodes=1)
    assert json.loads((tmp_path / "short" / "encoder.json").read_text())["dataset"] == short.key()
    assert figures["trained"]["dataset"] != short.key() and len(list((tmp_path / "cache").iterdir())) == 2

    def flat(figure):
        return [value for split in ("interpolate", "extrapolate") for value in figure[split].values()]

    # A frozen run's context group is its initial one: every figure equal (up to float summation order).
    assert flat(figures["frozen"]["trained"]) == pytest.approx(flat(figures["frozen"]["initial"]), abs=1e-9)
    trained, initial = flat(figures["trained"]["trained"]), flat(figures["trained"]["initial"])
    assert max(abs(a - b) for a, b in zip(trained, initial, strict=True)) > 1e-4
    assert set(figures["trained"]["trained"]) == {"interpolate", "extrapolate"}


def test_analyse_encoder_refuses_a_variant_without_an_encoder(tmp_path, capsys):
    from torchrl_dali.cli import main
    from torchrl_dali.training.config import make_config
    from torchrl_dali.training.loop import Training

    cfg = make_config("dreamer-dr", "ball_in_cup-catch", preset="test", overrides=["total_steps=80"])
    Training(cfg, tmp_path / "dr").run()
    assert main(["analyse", "encoder", str(tmp_path / "dr"), "--out", str(tmp_path / "out")]) == 2
    assert "variant 'dreamer-dr' has none: run it on a DALI variant" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
