"""torchrl-dali sweep: locked runs, children that die with the driver, Ray address errors, nothing to run."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import pytest

from torchrl_dali.cli import sweep
from torchrl_dali.training.run_lock import RunLock

ARGS = ["--task", "walker-walk", "--variants", "dreamer-dr", "--seeds", "0", "1", "--preset", "test"]
# A stand-in for the training command: records its PID (and a grandchild's), stops on SIGTERM.
CHILD = """
import os, signal, subprocess, sys, time
run_dir = sys.argv[sys.argv.index("--run-dir") + 1]
grandchild = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(300)"])
signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))  # like train.py: stop (at a checkpoint), exit 0
with open(os.path.join(run_dir, "pids.tmp"), "w") as f:
    f.write(f"{os.getpid()} {grandchild.pid}")
os.replace(os.path.join(run_dir, "pids.tmp"), os.path.join(run_dir, "pids"))
time.sleep(300)
"""
DRIVER = """
import sys
from torchrl_dali.cli import sweep
sweep.TRAIN = ["-c", sys.argv[1]]
sys.exit(sweep.main(sys.argv[2:]))
"""


def _run_dir(sweep_dir, seed):
    return Path(sweep_dir) / f"walker-walk_dreamer-dr_featurized_double_s{seed}"


def _finish(run_dir):
    run_dir.mkdir(parents=True)
    (run_dir / "summary.json").write_text(json.dumps({"finished": True}))


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has exited
    except FileNotFoundError:
        return False


def _wait(condition, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.1)
    return condition()


def test_a_label_names_the_runs_of_one_variant_and_is_refused_for_several(tmp_path, capsys):
    labelled = sweep.runs(sweep.parse_args([*ARGS, "--sweep-dir", str(tmp_path), "--label", "dr-control"]))
    assert [d.name for d, _ in labelled] == [f"walker-walk_dr-control_featurized_double_s{s}" for s in (0, 1)]
    assert labelled[0][1][labelled[0][1].index("--variant") + 1] == "dreamer-dr"  # it still trains the variant
    argv = [*ARGS, "--variants", "dreamer-dr", "dali-s", "--label", "x", "--sweep-dir", str(tmp_path)]
    assert sweep.main(argv) == 2
    assert "--label names the runs of one variant, got --variants dreamer-dr dali-s" in capsys.readouterr().err


def test_locked_runs_are_reported_as_running_and_finished_ones_skipped(tmp_path, capsys):
    argv = [*ARGS, "--sweep-dir", str(tmp_path), "--dry-run"]
    with RunLock(_run_dir(tmp_path, 0)):
        assert sweep.main(argv) == 0
        out = capsys.readouterr().out
        assert f"running: {_run_dir(tmp_path, 0)} (PID {os.getpid()} on " in out
        assert "1 runs to launch" in out and "--seed 1" in out and "--seed 0" not in out
        _finish(_run_dir(tmp_path, 1))
        assert sweep.main(argv) == 0
        assert "nothing to run: 1 of 2 runs are finished, 1 running" in capsys.readouterr().out


def _refuse(name):
    """A stand-in for ``submitit`` / ``ray`` that fails the test if anything is submitted or connected.

    (The real packages are not imported here: importing submitit runs ``logging.config.dictConfig``,
    which closes every logging handler made before it; after the evaluation tests, closing them closed
    pytest's captured stderr and crashed the run.)
    """

    def refuse(*args, **kwargs):
        raise AssertionError(f"{name} was used")

    return types.SimpleNamespace(AutoExecutor=refuse, init=refuse, remote=refuse)


def test_a_finished_submitit_sweep_has_nothing_to_run(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sweep, "require", _refuse)
    for seed in (0, 1):
        _finish(_run_dir(tmp_path, seed))
    assert sweep.main([*ARGS, "--sweep-dir", str(tmp_path), "--launcher", "submitit"]) == 0
    out = capsys.readouterr().out
    assert "nothing to run: all 2 runs are finished" in out and "submitted" not in out


@pytest.mark.slow
@pytest.mark.timeout(240)
@pytest.mark.parametrize("stop", [signal.SIGKILL, signal.SIGTERM])
def test_the_local_drivers_children_stop_with_it(tmp_path, stop):
    """``kill -9`` of the driver: its child gets SIGTERM from the kernel; SIGTERM: the driver passes it on."""
    argv = [*ARGS[:4], "--seeds", "0", "--preset", "test", "--sweep-dir", str(tmp_path)]
    driver = subprocess.Popen(
        [sys.executable, "-c", DRIVER, CHILD, *argv], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    pids = _run_dir(tmp_path, 0) / "pids"
    try:
        _wait(lambda: pids.exists() or driver.poll() is not None, 150)
        assert pids.exists(), driver.communicate(timeout=5)[0] if driver.poll() is not None else "no child"
        child, grandchild = map(int, pids.read_text().split())
        assert _alive(child) and _alive(grandchild)
        os.kill(driver.pid, stop)
        out = driver.communicate(timeout=30)[0]
        assert _wait(lambda: not _alive(child), 20), "the child outlived the driver"
        # its own group goes too (SIGKILL: the child is gone; what it started is not the kernel's business)
        if stop == signal.SIGTERM:
            assert driver.returncode == 128 + signal.SIGTERM, out
            assert "SIGTERM: stopping 1 running run(s)" in out and f"stopped: {_run_dir(tmp_path, 0)}" in out
            assert _wait(lambda: not _alive(grandchild), 10), "the child's process group outlived the driver"
        else:
            assert driver.returncode == -signal.SIGKILL
    finally:
        for pid in map(int, pids.read_text().split()) if pids.exists() else []:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        if driver.poll() is None:
            driver.kill()


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_ray_address_auto_without_a_cluster_says_to_start_one(tmp_path):
    pytest.importorskip("ray")
    if any(_comm(pid) == "gcs_server" for pid in os.listdir("/proc") if pid.isdigit()):
        pytest.skip("a Ray cluster runs on this machine")
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env["RAY_TMPDIR"] = str(tmp_path / "ray")  # no address file of an earlier cluster
    done = subprocess.run(
        [sys.executable, "-m", "torchrl_dali.cli.sweep", *ARGS, "--sweep-dir", str(tmp_path / "sweep")]
        + ["--launcher", "ray", "--address", "auto"],
        capture_output=True,
        text=True,
        env=env,
        timeout=200,
    )
    assert done.returncode == 2, done.stderr
    assert "error: cannot connect to Ray at --address auto: Could not find any running Ray instance" in done.stderr
    assert "`ray start --head`" in done.stderr and "Traceback" not in done.stderr


def _comm(pid: str) -> str:
    try:
        return Path(f"/proc/{pid}/comm").read_text().strip()
    except OSError:
        return ""


def test_an_unreachable_ray_address_fails_at_once(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sweep, "require", _refuse)  # refused before ray.init
    with socket.socket() as probe:  # a loopback port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    argv = [*ARGS, "--sweep-dir", str(tmp_path), "--launcher", "ray", "--address", f"127.0.0.1:{port}"]
    assert sweep.main([*argv, "--connect-timeout", "5"]) == 2
    err = capsys.readouterr().err
    assert f"cannot reach a Ray cluster at --address 127.0.0.1:{port} (Connection refused, within 5 s)" in err
    assert sweep.main([*argv, "--connect-timeout", "0"]) == 2
    assert "--connect-timeout must be positive, got 0" in capsys.readouterr().err


@pytest.mark.timeout(60)
def test_a_ray_address_that_never_answers_times_out(tmp_path, capsys, monkeypatch):
    """Something listens but Ray never connects (ray.init would retry for minutes): bounded by --connect-timeout."""
    release = threading.Event()
    fake_ray = types.SimpleNamespace(init=lambda address=None: release.wait(60))
    monkeypatch.setattr(sweep, "require", lambda name: fake_ray)
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        address = f"127.0.0.1:{server.getsockname()[1]}"
        try:
            argv = [*ARGS, "--sweep-dir", str(tmp_path), "--launcher", "ray", "--address", address]
            assert sweep.main([*argv, "--connect-timeout", "0.5"]) == 2
        finally:
            release.set()
    err = capsys.readouterr().err
    assert f"no Ray cluster answered at --address {address} within 0.5 s (--connect-timeout)" in err
    assert "`ray start --head`" in err
