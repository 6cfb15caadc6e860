"""The batched episode runner: the former rows exactly, rows independent of the batch, resumable, pixels."""

import sys
from pathlib import Path

import pytest
import torch

from torchrl_dali.agent import make_agent
from torchrl_dali.envs import ContextSet, make_env
from torchrl_dali.envs.episodes import EpisodeJob, run_batched_episodes

sys.path.insert(0, str(Path(__file__).parent))
from reference_episodes import reference_episodes  # noqa: E402  (tests/reference_episodes.py: the former loop)

WALKER = "walker-walk"
BALL = "ball_in_cup-catch"


def _jobs(task, contexts, episodes, indices=None):
    indices = indices or list(range(len(contexts)))
    return [EpisodeJob(i, dict(c), e) for i, c in zip(indices, contexts, strict=True) for e in range(episodes)]


def _reference(policy, task, jobs, **kwargs):
    rows = {}
    for job in jobs:
        ((_, value),) = reference_episodes(
            policy, task=task, context=job.context, context_index=job.context_index, episodes=[job.episode], **kwargs
        )
        rows[job] = value
    return rows


def _agent(variant, task, modality="featurized"):
    torch.manual_seed(0)
    agent = make_agent(variant, make_env(task, modality=modality), size="tiny", window=4)
    agent.policy.eval()
    return agent


def test_random_policy_gives_the_former_rows_exactly():
    contexts = ContextSet(WALKER, [{}, {"gravity": 2.45, "actuator_strength": 1.6}])
    jobs = _jobs(WALKER, contexts, 2, indices=[3, 11])
    batched = dict(run_batched_episodes("random", jobs, task=WALKER, max_episode_steps=12, num_envs=3, seed=5))
    assert batched == _reference("random", WALKER, jobs, max_episode_steps=12, seed=5)
    assert len(set(batched.values())) == 4  # every episode its own initial state and actions


def test_full_episode_with_an_uneven_action_repeat():
    # 1000 control steps over action repeat 3: the last agent step repeats once (as DMControlWrapper breaks)
    jobs = _jobs(WALKER, ContextSet(WALKER, [{"gravity": 4.9}]), 1)
    batched = dict(run_batched_episodes("random", jobs, task=WALKER, action_repeat=3, num_envs=2))
    assert batched == _reference("random", WALKER, jobs, action_repeat=3)


@pytest.mark.parametrize("variant", ["dali-s", "crssm-d"])
def test_agent_gives_the_former_rows_exactly_with_one_env_and_one_row(variant):
    agent = _agent(variant, WALKER)
    contexts = ContextSet(WALKER, [{}, {"gravity": 17.64}])
    jobs = _jobs(WALKER, contexts, 2)
    kwargs = dict(max_episode_steps=15, seed=1, primer=agent.primer())
    batched = dict(run_batched_episodes(agent.policy, jobs, task=WALKER, num_envs=1, min_rows=1, **kwargs))
    assert batched == _reference(agent.policy, WALKER, jobs, **kwargs)


def test_rows_do_not_depend_on_the_batch():
    agent = _agent("dali-d", WALKER)
    contexts = ContextSet(WALKER, [{}, {"gravity": 2.45}, {"actuator_strength": 0.3}])
    jobs = _jobs(WALKER, contexts, 3)
    kwargs = dict(task=WALKER, max_episode_steps=15, seed=2, primer=agent.primer())
    alone = dict(run_batched_episodes(agent.policy, jobs, num_envs=1, **kwargs))
    assert len(set(alone.values())) == len(jobs)
    for num_envs in (4, 9):
        assert dict(run_batched_episodes(agent.policy, jobs, num_envs=num_envs, **kwargs)) == alone
    # other batch mates, another order (a resumed evaluation): the same rows
    tail = jobs[::-2]
    assert dict(run_batched_episodes(agent.policy, tail, num_envs=3, **kwargs)) == {j: alone[j] for j in tail}
    # the former batch-1 loop: the same streams; only the policy's last bits may differ (at least 8 rows per call)
    reference = _reference(agent.policy, WALKER, jobs, max_episode_steps=15, seed=2, primer=agent.primer())
    assert max(abs(alone[j] - reference[j]) for j in jobs) <= 1e-4 * max(abs(v) for v in reference.values())


def test_the_policy_acts_on_at_least_eight_rows():
    # CPU matrix products round 1, 2-3 and >= 4 rows differently: padding keeps a row's bits independent of N
    agent = _agent("dreamer-dr", WALKER)
    rows = []
    agent.policy.register_forward_pre_hook(lambda module, args: rows.append(args[0].batch_size[0]))
    jobs = _jobs(WALKER, ContextSet(WALKER, [{}]), 10)
    kwargs = dict(task=WALKER, max_episode_steps=3, primer=agent.primer())
    list(run_batched_episodes(agent.policy, jobs[:2], num_envs=1, **kwargs))
    assert set(rows) == {8}
    rows.clear()
    list(run_batched_episodes(agent.policy, jobs, num_envs=9, **kwargs))
    assert set(rows) == {9}


@pytest.mark.slow
def test_pixels():
    agent = _agent("dali-s", BALL, modality="pixels")
    contexts = ContextSet(BALL, [{"gravity": 4.9}, {"gravity": 19.6}])
    jobs = _jobs(BALL, contexts, 1)
    kwargs = dict(modality="pixels", max_episode_steps=4, seed=3, primer=agent.primer())
    exact = dict(run_batched_episodes(agent.policy, jobs, task=BALL, num_envs=1, min_rows=1, **kwargs))
    assert exact == _reference(agent.policy, BALL, jobs, **kwargs)
    batch = dict(run_batched_episodes(agent.policy, jobs, task=BALL, num_envs=2, **kwargs))
    assert batch == dict(run_batched_episodes(agent.policy, jobs, task=BALL, num_envs=1, **kwargs))


def test_bad_arguments_are_refused_before_any_env():
    jobs = _jobs(WALKER, ContextSet(WALKER, [{}]), 2)
    with pytest.raises(ValueError, match="num_envs must be a positive integer, got 0"):
        list(run_batched_episodes("random", jobs, task=WALKER, num_envs=0))
    with pytest.raises(ValueError, match=r"job is given twice"):
        list(run_batched_episodes("random", jobs + jobs[:1], task=WALKER))
    other = EpisodeJob(0, {"gravity": 3.0}, 1)
    with pytest.raises(ValueError, match=r"context index 0 is given two contexts: .*'gravity': 9\.81.* and .*: 3\.0"):
        list(run_batched_episodes("random", jobs[:1] + [other], task=WALKER))
    with pytest.raises(ValueError, match="unknown policy 'uniform'"):
        list(run_batched_episodes("uniform", jobs, task=WALKER))


def test_interrupted_grid_evaluation_resumes_without_duplicates(tmp_path, monkeypatch):
    pytest.importorskip("pandas")
    from torchrl_dali.evaluation.rollouts.grid_evaluation import evaluate_runs
    from torchrl_dali.evaluation.statistics.scores import ResultsLog

    grid = ContextSet(WALKER, [{}, {"gravity": 0.98}, {"actuator_strength": 2.0}])
    kwargs = dict(task=WALKER, contexts=grid, episodes=3, max_episode_steps=8, envs=4)
    whole = evaluate_runs([], tmp_path / "whole", **kwargs).table
    append, calls = ResultsLog.append, []

    def dies_at_the_fifth_row(self, rows):
        calls.append(len(rows))
        if len(calls) == 5:
            raise KeyboardInterrupt  # killed in the middle of a batch
        return append(self, rows)

    monkeypatch.setattr(ResultsLog, "append", dies_at_the_fifth_row)
    with pytest.raises(KeyboardInterrupt):
        evaluate_runs([], tmp_path / "resumed", **kwargs)
    monkeypatch.setattr(ResultsLog, "append", append)
    resumed = evaluate_runs([], tmp_path / "resumed", envs=2, **{k: v for k, v in kwargs.items() if k != "envs"})
    assert resumed.ran == 9 - 4
    key = ["variant", "context_index", "episode"]
    assert not resumed.table.duplicated(key).any() and len(resumed.table) == 9
    returns = whole.sort_values(key)["return"].tolist()
    assert len(set(returns)) == 9 and returns == resumed.table.sort_values(key)["return"].tolist()
