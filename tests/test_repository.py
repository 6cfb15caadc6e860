"""The README's promises: two Quickstart commands, and CI runs the test one; no committed file is ignored."""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def quickstart_commands():
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Quickstart", 1)[1].split("\n## ", 1)[0]
    return [block.strip() for block in re.findall(r"```bash\n(.*?)```", section, flags=re.S)]


def test_quickstart_has_exactly_two_commands():
    commands = quickstart_commands()
    assert len(commands) == 2
    assert all("\n" not in command for command in commands)
    main_job, tests = commands
    assert main_job.startswith("pip install") and "python examples/" in main_job
    assert "pytest" in tests and '".[test]"' in tests


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    test_command = quickstart_commands()[1]
    assert test_command in ci
    # after it, CI only waits for the torch_compat step it started in the background (and shows its result)
    after = [line for line in ci[ci.index(test_command) + 1 :] if line.strip() and not line.startswith("#")]
    assert [line.split()[0] for line in after] == ["wait", "tail"], after


def test_main_job_script_exists():
    script = quickstart_commands()[0].split("python ", 1)[1].split()[0]
    assert (ROOT / script).is_file()


def test_main_job_is_the_whole_cpu_install_then_the_run():
    """One line: CPU torch in the range pyproject.toml allows (else ``pip install -e .`` would replace it with
    the CUDA build), the package, then a run the train command accepts."""
    import shlex

    tomllib = pytest.importorskip("tomllib")  # (Python 3.11+)

    steps = [shlex.split(step) for step in quickstart_commands()[0].split(" && ")]
    assert [step[:2] for step in steps] == [["pip", "install"], ["pip", "install"], ["python", "examples/train.py"]]
    torch_step, package_step, run = steps
    dependencies = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    torch_requirement = next(d for d in dependencies if d.startswith(("torch>", "torch=")))
    assert torch_step[2:] == [torch_requirement, "--index-url", "https://download.pytorch.org/whl/cpu"]
    assert package_step[2:] == ["-e", "."]
    from torchrl_dali.cli import train

    args = train.parse_args(run[2:])  # (argparse exits on an option the command does not have)
    assert args.preset == "cpu"


def test_no_committed_file_is_ignored():
    # a committed file that .gitignore matches (added with -f) means the next copy of its kind,
    # such as a study's run records under docs/results/**/runs/, is silently left out
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    ignored = subprocess.run(
        ["git", "ls-files", "--cached", "--ignored", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    assert ignored == [], f"{len(ignored)} committed files match .gitignore, e.g. {ignored[:3]}"
