"""The once-per-process warning of a small CPU model on more torch threads than the process has CPUs free."""

import warnings

import pytest
import torch

from torchrl_dali import threads
from torchrl_dali.threads import ThreadOversubscriptionWarning, free_cpus, warn_if_oversubscribed

TINY = 175_459  # DALI-S-χ tiny on walker-walk


@pytest.fixture
def machine(monkeypatch):
    """A machine whose CPUs and load the test sets; torch on 2 threads; nothing warned yet."""
    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(threads, "_warned", False)
    monkeypatch.setattr(threads, "_chosen", False)
    torch.set_num_threads(2)

    def set_machine(usable: int, load: float, cores: int | None = None):
        monkeypatch.setattr(threads, "usable_cpus", lambda: usable)
        monkeypatch.setattr(threads, "load_average", lambda: load)
        monkeypatch.setattr(threads.os, "cpu_count", lambda: cores or usable)

    yield set_machine
    torch.set_num_threads(before)


def caught(call):
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        result = call()
    return result, [w for w in seen if issubclass(w.category, ThreadOversubscriptionWarning)]


def test_warns_once_when_the_threads_exceed_the_free_cpus(machine):
    machine(usable=2, load=1.9)  # two busy processes beside this one: 0.1 CPU free
    warned, seen = caught(lambda: warn_if_oversubscribed(TINY))
    assert warned and len(seen) == 1
    message = str(seen[0].message)
    assert "2 threads" in message and "0.1 CPUs free" in message and "torch.set_num_threads(1)" in message
    assert "load average 1.9" in message
    warned, seen = caught(lambda: warn_if_oversubscribed(TINY))  # once per process
    assert not warned and seen == []


@pytest.mark.parametrize(
    "usable, load, cores, parameters, device, omp",
    [
        (2, 0.3, None, TINY, "cpu", None),  # an idle 2-core machine: 1.7 CPUs free, rounded to 2
        (2, 1.9, None, 10_141_507, "cpu", None),  # the paper's size: threads help it
        (2, 1.9, None, TINY, "cuda:0", None),  # not on the CPU
        (2, 1.9, None, TINY, "cpu", "2"),  # OMP_NUM_THREADS: the user's choice
        (4, 8.0, 16, TINY, "cpu", None),  # 4 of 16 cores, their share of the load is 2: 2 free
    ],
)
def test_no_warning_otherwise(machine, monkeypatch, usable, load, cores, parameters, device, omp):
    machine(usable=usable, load=load, cores=cores)
    if omp:
        monkeypatch.setenv("OMP_NUM_THREADS", omp)
    warned, seen = caught(lambda: warn_if_oversubscribed(parameters, device=device))
    assert not warned and seen == []


def test_an_explicit_count_is_the_users_choice(machine):
    machine(usable=2, load=1.9)
    threads.set_threads(2)  # e.g. torchrl-dali train --threads 2
    assert caught(lambda: warn_if_oversubscribed(TINY)) == (False, [])


def test_one_thread_never_warns_and_the_free_cpus_are_counted_from_the_probes(machine):
    machine(usable=2, load=5.0)
    assert free_cpus() == 0.0  # never negative
    torch.set_num_threads(1)
    assert caught(lambda: warn_if_oversubscribed(TINY)) == (False, [])
    machine(usable=4, load=6.0, cores=8)
    assert free_cpus() == pytest.approx(1.0)  # 4 usable of 8 cores carry half the load of 6


def test_make_agent_warns_on_a_busy_machine_and_not_with_one_thread(machine):
    from torchrl_dali import make_agent

    machine(usable=2, load=2.0)
    env = _env()
    _, seen = caught(lambda: make_agent("dali-s-x", env, size="tiny"))
    assert len(seen) == 1 and seen[0].filename == __file__  # points at the caller of make_agent
    threads._warned = False
    torch.set_num_threads(1)
    _, seen = caught(lambda: make_agent("dali-s-x", env, size="tiny"))
    assert seen == []


def _env():
    from torchrl_dali.envs import make_env

    return make_env("walker-walk", contexts="double", seed=0)
