"""``torchrl-dali --help``, ``torchrl-dali <command> --help`` and argument errors answer without importing torch.

Importing torch and torchrl takes seconds (17-22 s for a ``--help`` under load before the commands imported
them lazily); the help and the argparse errors need neither. Each case runs in a fresh interpreter, which
then reports the heavy modules it holds.
"""

import os
import subprocess
import sys

import pytest

HEAVY = ("torch", "torchrl", "tensordict", "numpy", "dm_control", "mujoco")

PROBE = """
import sys
from torchrl_dali.cli import main
try:
    status = main({argv!r})
except SystemExit as stop:
    status = stop.code
print("HEAVY", sorted(m for m in {heavy!r} if m in sys.modules))
print("STATUS", status)
"""


def run_cli(argv: list[str]) -> tuple[list[str], int, str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path), COLUMNS="120")
    code = PROBE.format(argv=argv, heavy=HEAVY)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    lines = dict(line.split(" ", 1) for line in done.stdout.splitlines() if line.startswith(("HEAVY ", "STATUS ")))
    assert "HEAVY" in lines, done.stderr
    return eval(lines["HEAVY"]), int(lines["STATUS"]), done.stdout + done.stderr


def test_importing_the_package_and_the_cli_loads_no_torch():
    code = f"import sys, torchrl_dali, torchrl_dali.cli; print(sorted(m for m in {HEAVY!r} if m in sys.modules))"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert done.stdout.strip() == "[]"


@pytest.mark.parametrize(
    "argv, status, text",
    [
        (["--help"], 0, "torchrl-dali <command>"),
        (["train", "--help"], 0, "usage: torchrl-dali train"),
        (["evaluate", "--help"], 0, "usage: torchrl-dali evaluate"),
        (["analyse", "--help"], 0, "usage: torchrl-dali analyse"),
        (["analyse", "probe", "--help"], 0, "usage: torchrl-dali analyse probe"),
        (["analyse", "counterfactual", "--help"], 0, "usage: torchrl-dali analyse counterfactual"),
        (["sweep", "--help"], 0, "usage: torchrl-dali sweep"),
        (["study", "--help"], 0, "usage: "),
        (["train", "--threads", "two"], 2, "--threads: must be a positive number of threads"),
        (["train", "--preset", "huge"], 2, "--preset: invalid choice: 'huge'"),
        (["train", "--variant", "dali-q"], 2, "error: unknown variant 'dali-q'; allowed variants are"),
        (["train", "--task", "walker-run"], 2, "error: unknown task 'walker-run'; allowed tasks are"),
        (["train", "--contexts", "triple"], 2, "error: unknown contexts 'triple'; allowed values are"),
        (["evaluate", "--out", "x", "--episodes", "0"], 2, "--episodes: must be an integer >= 1, got '0'"),
        (["analyse", "counterfactual", "run", "--out", "x", "--sign", "up"], 2, "--sign: invalid choice: 'up'"),
    ],
    ids=lambda value: " ".join(value) if isinstance(value, list) else None,
)
def test_help_and_argument_errors_import_no_torch(argv, status, text):
    heavy, code, output = run_cli(argv)
    assert code == status, output
    assert text in output
    assert heavy == [], f"{' '.join(argv)} imported {heavy}"


def test_the_lazy_package_names_are_the_real_ones():
    import torchrl_dali
    from torchrl_dali.agent import make_agent
    from torchrl_dali.envs import ContextSet

    assert torchrl_dali.make_agent is make_agent and torchrl_dali.ContextSet is ContextSet
    assert set(torchrl_dali.__all__) <= set(dir(torchrl_dali))
    with pytest.raises(AttributeError, match="no attribute 'make_agnet'"):
        torchrl_dali.make_agnet  # noqa: B018


def test_the_light_names_are_the_librarys():
    from torchrl_dali import _constants
    from torchrl_dali.envs.contexts import CONTEXT_SET_NAMES, REGIMES, TASKS
    from torchrl_dali.envs.factory import MODALITIES
    from torchrl_dali.modules.variants import VARIANTS
    from torchrl_dali.training.config import PRESETS

    assert _constants.VARIANT_NAMES == tuple(VARIANTS) and _constants.TASK_NAMES == tuple(TASKS)
    assert _constants.MODALITIES == MODALITIES and _constants.CONTEXT_SET_NAMES == CONTEXT_SET_NAMES
    assert _constants.REGIMES is REGIMES and _constants.TRAIN_PRESETS == tuple(PRESETS)
