import os

import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
# One torch thread, in this process and in the commands the tests start: results (and run time on a shared
# 2-core machine) must not depend on the machine's core count (see torchrl_dali/threads.py).
os.environ["OMP_NUM_THREADS"] = "1"
torch.set_num_threads(1)

_SLOW: set[str] = set()  # node ids of the tests marked slow
_reporter = None  # pytest's terminal reporter


def pytest_sessionstart(session):
    global _reporter
    _reporter = session.config.pluginmanager.get_plugin("terminalreporter")


def pytest_collection_modifyitems(config, items):
    _SLOW.update(item.nodeid for item in items if item.get_closest_marker("slow"))


@pytest.hookimpl(tryfirst=True)  # before the terminal reporter's, which then writes the file name again
def pytest_runtest_logstart(nodeid, location):
    """Names each slow test as it starts: without ``-v``, a long compile or training stretch prints nothing."""
    if _reporter is not None and nodeid in _SLOW and _reporter.verbosity == 0:
        _reporter.ensure_newline()
        _reporter.write_line(f"running slow test {nodeid}")
        _reporter.currentfspath = None


def pytest_runtest_setup(item):
    # @pytest.mark.cuda tests (and pytest.param(..., marks=pytest.mark.cuda) cases) need a GPU.
    if item.get_closest_marker("cuda") is not None:
        import torch

        if not torch.cuda.is_available():
            pytest.skip("CUDA is not available (torch.cuda.is_available() is False)")


@pytest.fixture
def float64_rms_norm(monkeypatch):
    """TorchRL's DreamerV3 RMSNorm in the input's dtype (it computes in float32 even for float64 modules).

    For float32 inputs it is the same function; float64 comparisons of two evaluation orders can then be tight.
    """
    import torch.nn.functional as F
    import torchrl.modules.models.model_based as model_based

    def rms_norm(value, weight, eps):
        return F.rms_norm(value, (weight.shape[0],), weight.to(value.dtype), eps)

    monkeypatch.setattr(model_based, "_dreamer_v3_rms_norm", rms_norm)
