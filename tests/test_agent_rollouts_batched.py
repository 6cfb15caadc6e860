"""collect_agent_rollouts through the batched runner: the former one-env loop's tensors, independent of the batch."""

import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from torchrl_dali.agent import make_agent
from torchrl_dali.envs import ContextSet, make_env
from torchrl_dali.envs.episodes import EpisodeJob, run_batched_trajectories
from torchrl_dali.evaluation.rollouts.agent_rollouts import collect_agent_rollouts
from torchrl_dali.training import make_config

sys.path.insert(0, str(Path(__file__).parent))
from reference_episodes import reference_rollouts  # noqa: E402  (tests/reference_episodes.py: the former loop)

TASK = "ball_in_cup-catch"
STEPS = 12


def _run(variant):
    torch.manual_seed(0)
    config = make_config(variant, TASK, preset="test")
    agent = make_agent(variant, make_env(TASK), size="tiny", window=4)
    agent.policy.eval()
    return SimpleNamespace(config=config, agent=agent)


CONTEXTS = ContextSet(TASK, [{}, {"gravity": 2.45}, {"string_length": 0.5, "gravity": 17.0}])


@pytest.mark.parametrize("variant", ["dali-s", "crssm-s", "dreamer-dr"])
def test_one_env_and_one_row_give_the_former_loop_exactly(variant):
    run = _run(variant)
    new = collect_agent_rollouts(run, CONTEXTS, episodes=2, max_episode_steps=STEPS, seed=3, num_envs=1, min_rows=1)
    old = reference_rollouts(run, CONTEXTS, episodes=2, max_episode_steps=STEPS, seed=3)
    assert new.belief.shape[:2] == (6, STEPS)  # 3 contexts x 2 episodes, in the given order
    pairs = {"belief": new.belief, "is_init": new.is_init, "observation": new.observation}
    pairs["returns"] = new.returns
    if "context" in old:
        pairs["context"] = new.context_embedding
    if "tokens" in old:
        pairs["tokens"] = new.tokens
    else:
        assert new.tokens is None
    for name, value in pairs.items():
        assert torch.equal(value, old[name].reshape(value.shape)), name
    assert new.is_init[:, 0].all() and not new.is_init[:, 1:].any()
    assert new.context_index == [0, 0, 1, 1, 2, 2] and new.regime[0] == "interpolate"


def test_rollouts_do_not_depend_on_the_batch():
    run = _run("dali-s")
    alone = collect_agent_rollouts(run, CONTEXTS, episodes=2, max_episode_steps=STEPS, num_envs=1)
    batched = collect_agent_rollouts(run, CONTEXTS, episodes=2, max_episode_steps=STEPS, num_envs=4)
    for name in ("belief", "context_embedding", "tokens", "observation", "returns"):
        assert torch.equal(getattr(alone, name), getattr(batched, name)), name
    # the 6 episodes are distinct (seeded per context and episode), and ĉ follows the policy's own window
    assert len({round(float(b.sum()), 4) for b in batched.belief}) == 6
    assert torch.allclose(batched.reencode(4), batched.context_embedding, atol=1e-5)


def test_trajectories_need_keys_and_name_them():
    with pytest.raises(ValueError, match="keys must name at least one entry"):
        next(run_batched_trajectories("random", [EpisodeJob(0, {}, 0)], [], task=TASK, max_episode_steps=3))
    ((job, value, steps),) = run_batched_trajectories(
        "random", [EpisodeJob(0, {}, 0)], ["observation", "is_init"], task=TASK, max_episode_steps=3
    )
    assert steps.batch_size == (3,) and steps["observation"].shape == (3, 8)
    assert steps["is_init"].squeeze(-1).tolist() == [True, False, False]
    # or named entries, each a key or a function of the batch (keep only what is needed)
    ((_, again, named),) = run_batched_trajectories(
        "random", [EpisodeJob(0, {}, 0)], {"x": lambda td: td["observation"][:, 0]}, task=TASK, max_episode_steps=3
    )
    assert again == value and list(named.keys()) == ["x"]
    assert torch.equal(named["x"], steps["observation"][:, 0])
    with pytest.raises(KeyError, match=r"no 'belief' entry to keep; it has \[.*'is_init', 'observation'\]"):
        next(run_batched_trajectories("random", [EpisodeJob(0, {}, 0)], ["belief"], task=TASK, max_episode_steps=3))
    with pytest.raises(ValueError, match="context_indices has 1 entries for 3 contexts"):
        collect_agent_rollouts(_run("dali-s"), CONTEXTS, context_indices=[0])
