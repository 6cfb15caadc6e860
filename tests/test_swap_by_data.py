"""studies/encoder_learning/swap_by_data.py: the swap ratio of a trained run on four kinds of data (post hoc)."""

import copy
import importlib.util
from pathlib import Path

import pytest
import torch

from torchrl_dali.evaluation.rollouts.runs import load_run
from torchrl_dali.testing import trained_run

ROOT = Path(__file__).parents[1]
spec = importlib.util.spec_from_file_location("swap_by_data", ROOT / "studies/encoder_learning/swap_by_data.py")
swap_by_data = importlib.util.module_from_spec(spec)
spec.loader.exec_module(swap_by_data)


@pytest.fixture(scope="module")
def run_and_data(tmp_path_factory):
    run = load_run(trained_run())  # the test preset's micro DALI-S (40-step episodes)
    data = swap_by_data.split_episodes(run, tmp_path_factory.mktemp("cache"), fit_contexts=4, heldout_episodes=1)
    return run, data


def test_the_unseen_contexts_are_new_draws_of_the_training_range(run_and_data):
    _, data = run_and_data
    fit, unseen = data["fit"]["context_value"][:, 0], data["unseen"]["context_value"][:, 0]
    assert fit.shape == unseen.shape == (4, 2)
    assert not any(torch.equal(u, f) for u in unseen for f in fit)


def test_a_constant_context_scores_exactly_one_on_every_split_and_the_trained_one_does_not(run_and_data):
    run, data = run_and_data
    trained = swap_by_data.swap_ratios(run, data)
    assert set(trained) == set(swap_by_data.SPLITS)
    assert any(abs(ratio - 1.0) > 1e-6 for ratio in trained.values())
    constant = copy.deepcopy(run)
    with torch.no_grad():
        constant.agent.context.encoder.output.weight.zero_()  # ĉ = the output bias, whatever the window
    for split, ratio in swap_by_data.swap_ratios(constant, data).items():
        assert ratio == pytest.approx(1.0, abs=1e-6), split


def test_the_monitor_tail_is_the_last_values_of_its_log(tmp_path):
    assert swap_by_data.monitor_tail(tmp_path) == []
    (tmp_path / "context").mkdir()
    rows = "\n".join(f"{100 * step},{1 + step / 10}" for step in range(5))
    (tmp_path / "context" / "swap_ratio.csv").write_text(f"step,value\n{rows}\n")
    assert swap_by_data.monitor_tail(tmp_path) == [1.2, 1.3, 1.4]
