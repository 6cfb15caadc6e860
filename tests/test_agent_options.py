"""Agent options are checked in one place: ``make_agent`` and a run's config refuse the same options with the
same message (the config's names ``agent.<field>``), because both call ``check_agent_options``."""

import pytest

from torchrl_dali import agent as agent_module
from torchrl_dali.agent import AgentConfig, check_agent_options, make_agent
from torchrl_dali.envs import make_env
from torchrl_dali.training.config import make_config

TASK = "walker-walk"

BAD = [
    ("dali-d", {"shallow_input": "recurrence"}),
    ("dali-s", {"shallow_input": "gru"}),
    ("dali-s", {"posterior_context_gradient": True}),
    ("crssm-s", {"freeze_context": True}),
    ("dali-s-x", {"freeze_context": True, "posterior_context_gradient": True}),
    ("crssm-d", {"fd_targets": "all"}),
    ("dali-s", {"cross_targets": "all"}),
    ("dali-s-x", {"fd_targets": "middle"}),
    ("dali-s-x", {"cross_context_norm": "layer"}),
]


def _message(call) -> str:
    with pytest.raises(ValueError) as error:
        call()
    return str(error.value)


@pytest.mark.parametrize(("variant", "options"), BAD, ids=lambda value: str(value))
def test_make_agent_and_the_config_refuse_an_option_with_one_message(variant, options):
    env = make_env(TASK)
    from_agent = _message(lambda: make_agent(variant, env, size="tiny", window=4, **options))
    overrides = {f"agent.{key}": value for key, value in options.items()}
    from_config = _message(lambda: make_config(variant, TASK, preset="test", overrides=overrides))
    assert "agent." not in from_agent
    assert any(f"agent.{key}" in from_config for key in options)  # the config's message names agent.<field>
    assert from_config.replace("agent.", "") == from_agent


def test_both_paths_go_through_check_agent_options(monkeypatch):
    calls = []
    original = agent_module.check_agent_options

    def recording(variant, config, prefix=""):
        calls.append((getattr(variant, "name", variant), config.horizon, prefix))
        return original(variant, config, prefix)

    monkeypatch.setattr(agent_module, "check_agent_options", recording)
    make_config("dali-s", TASK, preset="test", overrides={"agent.horizon": 3})
    make_agent("dali-s", make_env(TASK), size="tiny", window=4, horizon=4)
    assert calls == [("dali-s", 3, "agent."), ("dali-s", 4, "")]


def test_good_options_pass_and_none_means_the_default():
    check_agent_options("dali-s-x", AgentConfig(cross_targets="all", fd_targets="end", cross_context_norm="batch"))
    check_agent_options("dreamer-dr", AgentConfig())
    with pytest.raises(ValueError, match=r"agent\.task must be None or a task name, got 3"):
        check_agent_options("crssm-s", AgentConfig(task=3), prefix="agent.")
