"""Bad training input is refused with a message naming the value and what is allowed, before any env step or update.

Two tables: config values (``make_config`` / ``apply_overrides`` / ``config.json``), and broken run
directories given to ``torchrl-dali train --resume`` (truncated or foreign checkpoint files, an invalid
``config.json``, a change a resume may not make).
"""

import dataclasses
import json
import re
import shutil
import typing

import pytest
import torch

from torchrl_dali.agent import AgentConfig, make_agent
from torchrl_dali.cli import train as train_cli
from torchrl_dali.modules.presets import ModelSize
from torchrl_dali.training import Training
from torchrl_dali.training.config import TrainConfig, apply_overrides, make_config
from torchrl_dali.training.config_checks import AGENT_BOUNDS, MODEL_BOUNDS, TRAIN_BOUNDS

TASK = "walker-walk"

# (override, message fragment): every one would otherwise pass validation and fail later (or never).
BAD_VALUES = [
    ("agent.gamma=2", r"agent.gamma must be a number in (0, 1] (the discount factor), got 2.0"),
    ("agent.gamma=0", r"agent.gamma must be a number in (0, 1]"),
    (
        "agent.clip_model=-1",
        "agent.clip_model must be a number in (0, inf] (a gradient-norm clip, inf for none), got -1.0",
    ),
    ("agent.clip_behaviour=0", r"agent.clip_behaviour must be a number in (0, inf]"),
    ("agent.lr_world_model=-1", r"agent.lr_world_model must be a number in (0, 1] (a learning rate), got -1.0"),
    ("agent.lr_actor=1e39", r"agent.lr_actor must be a number in (0, 1] (a learning rate), got 1e+39"),
    ("agent.lr_context=nan", r"agent.lr_context must be a number in (0, 1] (a learning rate), got nan"),
    ("agent.eps_model=0", r"agent.eps_model must be a number in (0, 1] (Adam's epsilon), got 0.0"),
    ("agent.horizon=0", r"agent.horizon must be a positive integer, got 0"),
    ("agent.lmbda=1.5", r"agent.lmbda must be a number in [0, 1] (the lambda of the lambda-returns), got 1.5"),
    ("agent.unimix=1", r"agent.unimix must be a number in [0, 1), got 1.0"),
    ("agent.slow_critic_tau=0", r"agent.slow_critic_tau must be a number in (0, 1], got 0.0"),
    ("agent.free_bits=-0.5", r"agent.free_bits must be a finite number >= 0, got -0.5"),
    ("agent.lambda_dynamic=inf", r"agent.lambda_dynamic must be a finite number >= 0 (a loss weight), got inf"),
    ("agent.lambda_cross=-1", r"agent.lambda_cross must be None or a finite number >= 0 (the weight of L_cross)"),
    ("agent.entropy_bonus=-1e-4", r"agent.entropy_bonus must be a finite number >= 0, got -0.0001"),
    ("agent.forward_layers=0", r"agent.forward_layers must be a positive integer, got 0"),
    ("agent.context_dim=0", r"agent.context_dim must be a positive integer, got 0"),
    ("agent.history=-1", r"agent.history must be None or a non-negative integer, got -1"),
    ("agent.imagination_starts=0", r"agent.imagination_starts must be None or a positive integer, got 0"),
    ("agent.fd_targets=middle", r"unknown agent.fd_targets 'middle'; allowed values are None or ['all', 'end']"),
    ("agent.fd_context=mean", r"unknown agent.fd_context 'mean'; allowed values are None or ['window', 'held']"),
    ("agent.cross_targets=middle", r"unknown agent.cross_targets 'middle'; allowed values are None or ['end', 'all']"),
    (
        "agent.cross_context_norm=layer",
        r"unknown agent.cross_context_norm 'layer'; allowed values are None or ['none', 'batch']",
    ),
    ("agent.cross_context_weight=-1", r"agent.cross_context_weight must be None or a finite number >= 0"),
    ("agent.shallow_input=gru", r"unknown agent.shallow_input 'gru'; allowed values are ['posterior', 'recurrence']"),
    ("model.deter=0", r"model.deter must be a positive integer, got 0"),
    ("model.layers=0", r"model.layers must be a positive integer, got 0"),
    ("model.dyn_layers=0", r"model.dyn_layers must be a positive integer, got 0"),
    ("model.num_bins=1", r"model.num_bins must be an integer >= 2 (two-hot bins), got 1"),
    ("model.classes=0", r"model.classes must be a positive integer, got 0"),
    ("train_ratio=inf", r"train_ratio must be a finite number > 0, got inf"),
    ("train_ratio=0", r"train_ratio must be a finite number > 0, got 0.0"),
    ("seed=-1", r"seed must be an integer in [0, 2147483647], got -1"),
    ("context_seed=4294967296", r"context_seed must be an integer in [0, 2147483647], got 4294967296"),
    ("action_repeat=1001", r"action_repeat must be an integer in [1, 1000], got 1001"),
    ("log_every=-5", r"log_every must be a non-negative integer, got -5"),
    ("eval_contexts=0", r"eval_contexts must be a positive integer, got 0"),
    ("window=0", r"window must be a positive integer, got 0"),
]


@pytest.mark.parametrize(("override", "message"), BAD_VALUES, ids=[o for o, _ in BAD_VALUES])
def test_out_of_range_values_are_refused(override, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        make_config("dali-s-x", TASK, preset="test", overrides=[override])
    # on resume the overrides go to the saved config: the same check
    config = make_config("dali-s-x", TASK, preset="test")
    with pytest.raises(ValueError, match=re.escape(message)):
        apply_overrides(config, [override])


def test_the_recurrence_placement_is_refused_for_a_variant_without_shallow_integration():
    message = "agent.shallow_input='recurrence' moves the context of a shallow variant from the posterior to the "
    message += "recurrence; variant 'dali-d-x' has integration 'deep' (use agent.shallow_input='posterior')"
    with pytest.raises(ValueError, match=re.escape(message)):
        make_config("dali-d-x", TASK, preset="test", overrides=["agent.shallow_input=recurrence"])
    with pytest.raises(ValueError, match=re.escape("variant 'dreamer-dr' has integration 'none'")):
        make_config("dreamer-dr", TASK, preset="test", overrides=["agent.shallow_input=recurrence"])
    assert make_config("crssm-s", TASK, preset="test", overrides=["agent.shallow_input=recurrence"]).agent.shallow_input


#: (variant, override, message): a context-loss setting the variant has nothing for, which it would ignore.
UNUSED_CONTEXT_SETTINGS = [
    ("dreamer-dr", "agent.lambda_cross=1", "agent.lambda_cross=1.0 weighs L_cross; variant 'dreamer-dr' has source"),
    (
        "crssm-s",
        "agent.history=3",
        "agent.history=3 sets how many steps of window history precede the world-model steps; variant 'crssm-s' has "
        "source 'ground_truth' and no context encoder (leave agent.history unset, or use a DALI variant)",
    ),
    ("crssm-d", "agent.fd_targets=all", "agent.fd_targets='all' chooses where L_FD is taken; variant 'crssm-d'"),
    ("dreamer-dr", "agent.fd_context=held", "agent.fd_context='held' chooses which ĉ L_FD reads; variant 'dreamer-dr'"),
    (
        "dali-s",
        "agent.cross_targets=all",
        "agent.cross_targets='all' chooses where L_cross is taken; variant 'dali-s' has lambda_cross=0.0 "
        "(leave agent.cross_targets unset, or set agent.lambda_cross > 0)",
    ),
    (
        "dali-s",
        "agent.cross_context_norm=batch",
        "agent.cross_context_norm='batch' chooses how L_cross reads ĉ's scale; variant 'dali-s' has lambda_cross=0.0",
    ),
    ("dreamer-dr", "agent.cross_context_weight=0.1", "agent.cross_context_weight=0.1 weighs L_cross's ĉ-term; variant"),
]


@pytest.fixture(scope="module")
def env():
    from torchrl_dali.envs import make_env

    return make_env(TASK)


@pytest.mark.parametrize(("variant", "override", "message"), UNUSED_CONTEXT_SETTINGS)
def test_a_context_loss_setting_the_variant_would_ignore_is_refused(variant, override, message, env):
    with pytest.raises(ValueError, match=re.escape(message)):
        make_config(variant, TASK, preset="test", overrides=[override])
    with pytest.raises(ValueError, match=re.escape(message)):
        apply_overrides(make_config(variant, TASK, preset="test"), [override])
    key, value = override.removeprefix("agent.").split("=")
    value = {"lambda_cross": float, "cross_context_weight": float, "history": int}.get(key, str)(value)
    with pytest.raises(ValueError, match=re.escape(message.replace("agent.", ""))):
        make_agent(variant, env, size="tiny", window=4, **{key: value})


def test_the_context_loss_settings_a_variant_uses_are_accepted():
    assert make_config("crssm-s", TASK, preset="test", overrides=["agent.lambda_cross=0"]).agent.lambda_cross == 0
    assert make_config("dali-s", TASK, preset="test", overrides=["agent.fd_targets=end"]).agent.fd_targets == "end"
    both = ["agent.lambda_cross=1", "agent.cross_targets=all", "agent.history=2"]
    assert make_config("dali-s", TASK, preset="test", overrides=both).agent.cross_targets == "all"


def test_values_at_the_edges_of_the_ranges_are_accepted():
    edges = ["agent.gamma=1", "agent.lmbda=0", "agent.unimix=0", "agent.clip_model=inf", "agent.lr_world_model=1"]
    config = make_config("dali-s-x", TASK, preset="test", overrides=[*edges, "seed=2147483647", "model.num_bins=2"])
    assert config.agent.gamma == 1.0 and config.agent.clip_model == float("inf") and config.model.num_bins == 2


def test_every_numeric_field_has_a_bound():
    def numeric(cls):
        hints = typing.get_type_hints(cls)
        kinds = {name: set(typing.get_args(hint) or (hint,)) for name, hint in hints.items()}
        return {f.name for f in dataclasses.fields(cls) if {int, float, bool} & kinds[f.name]}

    assert numeric(TrainConfig) == set(TRAIN_BOUNDS)
    assert numeric(AgentConfig) == set(AGENT_BOUNDS)
    assert numeric(ModelSize) == set(MODEL_BOUNDS)


def test_a_saved_config_with_a_bad_value_is_refused():
    data = make_config("dali-s-x", TASK, preset="test").to_dict()
    data["agent"]["gamma"] = 2.0
    with pytest.raises(ValueError, match=re.escape("agent.gamma must be a number in (0, 1]")):
        TrainConfig.from_dict(data)
    data["agent"] = 5
    with pytest.raises(ValueError, match="agent must be a mapping of agent.<field> values, got 5"):
        TrainConfig.from_dict(data)
    with pytest.raises(ValueError, match="a run config must be a mapping of keys to values, got list"):
        TrainConfig.from_dict([1, 2])


def test_the_cli_refuses_a_bad_value_before_creating_anything(tmp_path, capsys):
    run_dir = tmp_path / "never"
    assert train_cli.main(["--preset", "test", "--set", "agent.gamma=2", "--run-dir", str(run_dir)]) == 2
    assert "error: agent.gamma must be a number in (0, 1] (the discount factor), got 2.0" in capsys.readouterr().err
    assert not run_dir.exists()


# ------------------------------------------------------------------------------ broken run directories
ARGS = ["--variant", "dreamer-dr", "--task", TASK, "--preset", "test", "--set", "total_steps=80"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A finished dreamer-dr run of 80 env steps with a checkpoint (test preset)."""
    path = tmp_path_factory.mktemp("trained") / "run"
    Training(make_config("dreamer-dr", TASK, preset="test", overrides=["total_steps=80"]), path).run()
    return path


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _chunk(run_dir):
    return next((run_dir / "checkpoints" / "replay").glob("chunk_*.pt"))


def _edit_config(run_dir, change):
    data = json.loads((run_dir / "config.json").read_text())
    change(data)
    (run_dir / "config.json").write_text(json.dumps(data))


def _set_gamma(data):
    data["agent"]["gamma"] = 2.0


def _foreign_state(run_dir):
    torch.save({"format_version": 1, "replay": {"count": 0, "chunks": []}}, run_dir / "checkpoints" / "state.pt")


# (what is broken, extra command-line arguments, message fragment)
BROKEN_RUNS = [
    ("truncated state.pt", lambda d: _truncate(d / "checkpoints" / "state.pt"), [], "state.pt: unreadable checkpoint"),
    (
        "random bytes",
        lambda d: (d / "checkpoints" / "state.pt").write_bytes(bytes(range(256)) * 8),
        [],
        "state.pt: unreadable checkpoint",
    ),
    ("truncated chunk", lambda d: _truncate(_chunk(d)), [], ".pt: unreadable replay chunk"),
    ("missing chunk", lambda d: _chunk(d).unlink(), [], ".pt: missing replay chunk file"),
    ("foreign state", _foreign_state, [], "state.pt: not a torchrl_dali training checkpoint (it lacks ['config'"),
    ("config not json", lambda d: (d / "config.json").write_text("{oops"), [], "config.json: unreadable config"),
    ("config bad value", lambda d: _edit_config(d, _set_gamma), [], "config.json: invalid run config: agent.gamma"),
    ("config not a mapping", lambda d: (d / "config.json").write_text("[]"), [], "config.json: invalid run config"),
    ("fixed key", lambda d: None, ["--set", "model.deter=64"], "differing keys (saved, given): {'model.deter'"),
    ("bad lr on resume", lambda d: None, ["--set", "agent.lr_world_model=-1"], "agent.lr_world_model must be"),
]


@pytest.mark.parametrize(("what", "break_it", "extra", "message"), BROKEN_RUNS, ids=[b[0] for b in BROKEN_RUNS])
def test_resume_of_a_broken_run_names_the_problem(
    trained, tmp_path, monkeypatch, capsys, what, break_it, extra, message
):
    run_dir = tmp_path / "run"
    shutil.copytree(trained, run_dir)
    break_it(run_dir)

    def no_work(self, *args, **kwargs):
        raise AssertionError("training started")

    monkeypatch.setattr(Training, "run", no_work)
    assert train_cli.main([*ARGS, "--run-dir", str(run_dir), "--resume", *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err, err
