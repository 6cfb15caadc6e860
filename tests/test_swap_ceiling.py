"""The swap ratio's control (studies/encoder_learning/swap_ceiling.py) on a tiny instrument dataset."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from torchrl_dali.objectives.context_diagnostics import context_swap_test

ROOT = Path(__file__).parents[1]
spec = importlib.util.spec_from_file_location("swap_ceiling", ROOT / "studies/encoder_learning/swap_ceiling.py")
swap_ceiling = importlib.util.module_from_spec(spec)
spec.loader.exec_module(swap_ceiling)

TINY = ["--max-steps", "40", "--fit-contexts", "4", "--seeds", "0", "--updates", "150", "--batch", "64"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ceiling")
    swap_ceiling.main([*TINY, "--out", str(out), "--cache-dir", str(out / "cache")])
    record = json.loads((out / "ceiling.json").read_text())
    data = swap_ceiling.encoder_dataset(
        swap_ceiling.EncoderDataSpec(max_steps=40, fit_contexts=4), cache_dir=out / "cache"
    )
    return record, data


def test_a_forward_model_given_nothing_scores_exactly_one_and_every_arm_is_recorded(run):
    record, _ = run
    arms = {row["arm"] for row in record["rows"]}
    assert arms == {"true context", "gravity only", "string_length only", "none"}
    assert {row["split"] for row in record["rows"]} == {"interpolate", "extrapolate"}
    for row in record["rows"]:
        if row["arm"] == "none":
            assert row["swap_ratio"] == pytest.approx(1.0, abs=1e-6)


def test_the_rows_carry_only_the_kept_factors_and_the_trained_model_reads_them(run):
    _, data = run
    rows, raw = swap_ceiling.true_context_rows(data["fit"], "ball_in_cup-catch", ("gravity",))
    assert rows.context[..., 1].abs().max() == 0 and rows.context[..., 0].abs().max() > 0
    assert torch.equal(rows.context[:, 0], rows.context[:, -1])  # constant along each episode
    fit, raw = swap_ceiling.true_context_rows(data["fit"], "ball_in_cup-catch", ("gravity", "string_length"))
    fm = swap_ceiling.train(fit, updates=300, batch=128, lr=1e-3, clip=1000.0, hidden=32, seed=0)
    assert context_swap_test(fm, fit, raw)["swap_ratio"] > 1.05  # on its own training contexts it uses them


def test_the_noise_leaves_a_linear_probe_the_asked_r2(run):
    from torchrl_dali.envs.contexts import normalize_context
    from torchrl_dali.linear_probe import r2_score, ridge_probe

    _, data = run
    noise = swap_ceiling.noise_for_r2(data, "ball_in_cup-catch", 0.5)
    truth = normalize_context("ball_in_cup-catch", data["fit"]["context_value"][:, 0].float()).repeat(500, 1)
    noisy = truth + noise * torch.randn(truth.shape, generator=torch.Generator().manual_seed(0))
    for f in range(truth.shape[-1]):  # each factor from its own noisy value
        x, y = noisy[:, f : f + 1].double(), truth[:, f : f + 1].double()
        assert float(r2_score(ridge_probe(x, y, l2=1e-6)(x), y)) == pytest.approx(0.5, abs=0.03)


@pytest.fixture(scope="module")
def replay_run():
    from torchrl_dali.testing import trained_run

    return trained_run("dali-s", "ball_in_cup-catch", total_steps=200)  # five 40-step episodes


def test_replay_episodes_are_the_runs_episodes_in_order_each_under_one_context(replay_run):
    from torchrl_dali.training.checkpoint import CheckpointManager

    episodes = swap_ceiling.replay_episodes(replay_run, "ball_in_cup-catch")
    assert episodes.batch_size == torch.Size([5, 40])
    manager = CheckpointManager(replay_run / "checkpoints")
    steps = torch.cat(list(manager.replay_chunks(manager.load())))
    assert torch.equal(episodes["next", "observation"].reshape(200, -1), steps["next", "observation"])
    context = episodes["context_value"]
    assert torch.equal(context, context[:, :1].expand_as(context))  # constant along each episode
    assert len({tuple(c.tolist()) for c in context[:, 0]}) == 5  # and a new draw per episode


def test_the_held_out_contexts_are_never_fit_on(replay_run):
    episodes = swap_ceiling.replay_episodes(replay_run, "ball_in_cup-catch")
    split = swap_ceiling.split_by_context(episodes, every=2)
    fit, test = ({tuple(c.tolist()) for c in split[k]["context_value"][:, 0]} for k in ("fit", "policy"))
    assert len(test) == 2 and len(fit) == 3 and not fit & test
    with pytest.raises(ValueError, match="5 distinct contexts leave no fit or no test episode with every=6"):
        swap_ceiling.split_by_context(episodes, every=6)


def test_the_replay_control_scores_the_held_out_policy_episodes(replay_run, tmp_path):
    args = ["--replay", str(replay_run), "--hold-every", "2", "--seeds", "0", "--updates", "20"]
    swap_ceiling.main([*args, "--out", str(tmp_path)])
    record = json.loads((tmp_path / "ceiling.json").read_text())
    (run,) = record["runs"].values()
    assert run["episodes"] == {"fit": 3, "policy": 2}
    assert {row["split"] for row in run["rows"]} == {"policy"}
    none = [row for row in run["rows"] if row["arm"] == "none"]
    assert len(none) == 1 and none[0]["swap_ratio"] == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(SystemExit, match="--replay takes none of"):
        swap_ceiling.main(["--replay", str(replay_run), "--noise-r2", "0.5", "--out", str(tmp_path)])


def test_a_bad_noise_r2_stops_before_any_episode_is_collected(tmp_path):
    with pytest.raises(SystemExit, match=r"--noise-r2 values must lie in \(0, 1\), got 1.5"):
        swap_ceiling.main([*TINY, "--noise-r2", "0.5", "1.5", "--out", str(tmp_path), "--cache-dir", f"{tmp_path}/c"])
    assert not (tmp_path / "c").exists()  # no dataset was built
