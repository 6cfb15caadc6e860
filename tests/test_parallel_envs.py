"""Training with several envs: lockstep episodes, per-env seeds, replay slices, schedule, backends, resume."""

import pytest
import torch
from tensordict import TensorDict

from torchrl_dali.training.config import make_config
from torchrl_dali.training.loop import Training, env_seeds
from torchrl_dali.training.replay import make_replay_buffer

TASK = "walker-walk"


def _storage(run):
    return run.replay.storage[: len(run.replay)]


def test_several_envs_count_every_step_and_slices_never_cross_episodes_or_envs(tmp_path):
    cfg = make_config("dali-s-x", TASK, preset="test", overrides=["num_envs=2", "total_steps=240", "logger=csv"])
    assert cfg.frames_per_batch == 20 and cfg.prefill_steps == 80  # 10 steps per env and batch; 1 episode each
    run = Training(cfg, tmp_path)
    summary = run.run()
    # The schedule counts the steps of both envs: one update after the prefill, then 0.5 per env step.
    assert summary["env_steps"] == 240 and summary["updates"] == 1 + int((240 - 80) * 0.5)
    assert summary["episodes"] == 6 and run.counters.next_episode == 6
    rows = (tmp_path / "logs" / "scalars" / "train" / "episode_return.csv").read_text().splitlines()
    assert [int(r.split(",")[0]) for r in rows] == [80, 80, 160, 160, 240, 240]  # both envs end together

    storage = _storage(run)
    episode, step = storage["episode"].reshape(-1), storage["step_count"].reshape(-1)
    # Stored env by env, 10 steps at a time: the two envs' episodes interleave in the storage ...
    assert episode[:40].tolist() == [0] * 10 + [1] * 10 + [0] * 10 + [1] * 10
    glued = storage["next", "observation"][9] != storage["observation"][10]  # env 0's step 9, env 1's step 0
    assert glued.any() and not storage["next", "done"][9].any()  # ... with no done between them
    # The two envs are seeded apart: different initial states.
    assert not torch.equal(storage["observation"][0], storage["observation"][10])
    # Each episode is whole: 40 consecutive steps of one env.
    for e in range(6):
        assert sorted(step[episode == e].tolist()) == list(range(40))

    torch.manual_seed(0)
    H, padded = run.agent.history, 0
    for _ in range(30):
        sample = run.replay.sample()
        assert sample.shape == (cfg.batch_size, run.sample_length)
        real = sample["collector", "mask"]  # False: zero-padded history before an episode start
        padded += int((~real).sum())
        last = sample[:, -1:]
        assert ((sample["episode"] == last["episode"]) | ~real).all()  # one episode per slice
        steps = sample["step_count"].squeeze(-1)
        consecutive = steps[:, -1:] - torch.arange(run.sample_length - 1, -1, -1)  # of one env's episode
        assert torch.equal(steps[real], consecutive.expand_as(steps)[real]) and real[:, H:].all()
        both = real[:, :-1] & real[:, 1:]
        assert torch.equal(sample["next", "observation"][:, :-1][both], sample["observation"][:, 1:][both])
        gravity = sample["context", "gravity"]
        assert ((gravity == gravity[:, -1:]) | ~real[..., None]).all()  # one env's episode: one context
        assert torch.equal(sample["is_init"].squeeze(-1) & real, (steps == 0) & real)  # the stored starts only
    assert padded > 0  # slices also start within the first K - 1 steps of an episode


def test_a_done_based_sampler_would_cross_envs_on_the_same_storage():
    """Why the interleaved buffer samples by episode id: done flags alone glue two envs' chunks."""
    steps = torch.arange(5)
    chunks = []
    for t0 in (0, 5):  # two batches of 2 envs x 5 steps, stored env by env; episodes of 10 steps
        for env in (0, 1):
            obs = (100 * env + t0 + steps).float().unsqueeze(-1)
            chunks.append(
                TensorDict(
                    {
                        "observation": obs,
                        "episode": torch.full((5,), env),
                        "step_count": (t0 + steps).unsqueeze(-1),
                        "next": {"observation": obs + 1, "done": (t0 + steps == 9).unsqueeze(-1)},
                    },
                    [5],
                )
            )
    data = torch.cat(chunks)

    def crossing(interleaved):
        rb = make_replay_buffer(sample_length=4, batch_size=64, capacity=100, interleaved=interleaved)
        rb.extend(data)
        torch.manual_seed(0)
        sample = rb.sample()
        return (sample["observation"].diff(dim=1) != 1).any()

    assert crossing(interleaved=False)
    assert not crossing(interleaved=True)


def test_env_seeds_keep_env_zero_and_differ():
    cfg = make_config("dali-s", TASK, preset="test", overrides=["num_envs=3", "total_steps=240", "frames_per_batch=30"])
    seeds = env_seeds(cfg)
    assert seeds[0] == cfg.seed and len(set(seeds)) == 3
    other = make_config(
        "dali-s", TASK, preset="test", seed=1, overrides={"num_envs": 3, "total_steps": 240, "frames_per_batch": 30}
    )
    assert not set(seeds) & set(env_seeds(other))


def test_bad_num_envs_settings_are_rejected():
    with pytest.raises(ValueError, match="num_envs must be a positive integer, got 0"):
        make_config("dali-s", TASK, preset="test", overrides=["num_envs=0"])
    with pytest.raises(ValueError, match=r"total_steps=200 must be a multiple of num_envs=2 episodes of 40 steps"):
        make_config("dali-s", TASK, preset="test", overrides=["num_envs=2"])
    with pytest.raises(ValueError, match="frames_per_batch=20 must be a multiple of num_envs=3"):
        make_config("dali-s", TASK, preset="test", overrides=["num_envs=3", "total_steps=240"])
    with pytest.raises(ValueError, match=r"frames_per_batch=60 / num_envs=2 = 30 must divide the episode length"):
        make_config("dali-s", TASK, preset="test", overrides=["num_envs=2", "total_steps=240", "frames_per_batch=60"])
    with pytest.raises(ValueError, match=r"unknown env_backend 'threads'; allowed values are \['serial', 'parallel'\]"):
        make_config("dali-s", TASK, preset="test", overrides=["env_backend=threads"])
    # The prefill rounds up to whole rounds of num_envs episodes; the default batch is per env.
    cfg = make_config("dali-s", TASK, preset="test", overrides=["num_envs=2", "prefill_episodes=3", "total_steps=400"])
    assert cfg.prefill_steps == 4 * 40
    cfg = make_config("dali-s", TASK, overrides=["num_envs=4"])
    assert cfg.frames_per_batch == 400 and cfg.episode_length == 1000  # paper preset: action repeat 1


@pytest.mark.slow
def test_parallel_workers_collect_what_serial_envs_do_and_resume_across_backends(tmp_path):
    threads = torch.get_num_threads()
    _compare_parallel_and_serial_runs(tmp_path)
    assert torch.get_num_threads() == threads  # the parallel backend left the learner's threads alone


def _compare_parallel_and_serial_runs(tmp_path):
    overrides = ["num_envs=2", "total_steps=160", "checkpoint_every=80"]
    serial = Training(make_config("dali-s", TASK, preset="test", overrides=overrides), tmp_path / "serial")
    serial.run()
    # A parallel run (one worker process per env) stopped at step 80, then resumed on serial envs.
    cfg = make_config("dali-s", TASK, preset="test", overrides=[*overrides, "env_backend=parallel"])
    parallel = Training(cfg, tmp_path / "mixed")
    try:
        assert parallel.run(max_env_steps=80)["stopped"]
    finally:
        parallel.close()
    assert parallel.env.is_closed
    resumed = Training(make_config("dali-s", TASK, preset="test", overrides=overrides), tmp_path / "mixed", resume=True)
    resumed.run()
    a, b = _storage(serial), _storage(resumed)
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key
    assert resumed.counters.updates == serial.counters.updates
    for (name, p), q in zip(serial.modules.state_dict().items(), resumed.modules.state_dict().values()):
        assert torch.equal(p, q), name
